"""Small helpers the benchmarks share: device names, timing calls and merging JSON result rows."""

from __future__ import annotations

import json
import pathlib
import platform
import time

import warp as wp


def device_name(device: wp.context.Device | str) -> str:
    """Human-readable name of a Warp device: the GPU's name, or the CPU model from /proc/cpuinfo."""
    device = wp.get_device(device)
    if device.is_cuda:
        return device.name
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "cpu"


def device_key(row: dict) -> tuple:
    """What tells two benchmark machines apart in a results file: the row's ``device`` ("cpu", "cuda:0" or a
    GPU name) and its ``device_name`` (the CPU or GPU model), so that rows of an H200 do not replace those of
    an H100, nor one CPU model's another's."""
    return row.get("device"), row.get("device_name")


def replaced_by(row: dict, keys: set[tuple], fields: tuple[str, ...] = ()) -> bool:
    """Whether an earlier ``row`` goes, given the keys of the new rows: ``device_key`` plus ``fields``. It
    goes for the same device and model, or the same device where the row names no model (rows made before
    the model was recorded cannot be told apart), with the same ``fields``."""
    device, name = device_key(row)
    rest = tuple(row.get(f) for f in fields)
    return any(k[0] == device and name in (None, k[1]) and tuple(k[2:]) == rest for k in keys)


def merge_rows(path: str | pathlib.Path, rows: list[dict]) -> None:
    """Write ``rows`` into the JSON list at ``path``, replacing earlier rows of the same device (see
    ``replaced_by``)."""
    path = pathlib.Path(path)
    old = json.loads(path.read_text()) if path.is_file() else []
    devices = {device_key(r) for r in rows}
    merged = [r for r in old if not replaced_by(r, devices)] + rows
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(merged, indent=2) + "\n")


def time_calls(fn, device: wp.context.Device | str, n: int) -> list[float]:
    """Milliseconds of each of n calls of ``fn``, whose launches go to ``device``: CUDA events on its stream
    (``wp.record_event`` would take the current device's), else wall time with the device synchronised."""
    device = wp.get_device(device)
    out = []
    if device.is_cuda:
        start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
        stream = wp.get_stream(device)
        for _ in range(n):
            stream.record_event(start)
            fn()
            stream.record_event(end)
            wp.synchronize_event(end)
            out.append(wp.get_event_elapsed_time(start, end))
    else:
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            wp.synchronize_device(device)
            out.append(1e3 * (time.perf_counter() - t0))
    return out
