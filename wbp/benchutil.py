"""Small helpers the benchmarks share: device names and merging JSON result rows."""

from __future__ import annotations

import json
import pathlib
import platform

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


def merge_rows(path: str | pathlib.Path, rows: list[dict]) -> None:
    """Write ``rows`` into the JSON list at ``path``, replacing earlier rows of the same ``device``."""
    path = pathlib.Path(path)
    old = json.loads(path.read_text()) if path.is_file() else []
    devices = {r["device"] for r in rows}
    merged = [r for r in old if r.get("device") not in devices] + rows
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(merged, indent=2) + "\n")
