"""Estimates out and back: ``OUT/estimate.json`` of ``wbp localize`` (README, "Scene folders"); output paths
checked before the work whose result they hold."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

from ..types import ConfigError, SceneError


def output_file(path: str | os.PathLike, what: str, suffix: str | None = None) -> Path:
    """``path`` as a file to write ``what`` to, its folder created and the file opened for writing once (a
    file it creates is removed again): checked before the work whose result it holds, which a path that
    cannot be written would otherwise waste.

    Args:
        path: The file.
        what: What it will hold, for the errors ("the trace").
        suffix: The extension it must have (".rrd": the Rerun viewer opens a trace by its extension).

    Raises:
        ConfigError: ``path`` is empty or lacks ``suffix``.
        OSError: ``path`` is a folder, its folder cannot be made, or it cannot be written; the error holds
            the path (``wbp`` prints it as one line).
    """
    if not str(path):
        raise ConfigError(f"no file given to write {what} to")
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(21, f"is a folder, not a file to write {what} to", str(p))
    if suffix is not None and p.suffix.lower() != suffix:
        raise ConfigError(f"{p}: {what} is written as a {suffix} file; give a name ending in {suffix}")
    p.parent.mkdir(parents=True, exist_ok=True)
    existed = p.exists()
    with open(p, "ab"):  # appends nothing: an existing file stays as it is until written
        pass
    if not existed:
        p.unlink()
    return p


def check_trace_options(every, max_points) -> None:
    """Check a trace's ``every`` (record every k-th iteration) and ``max_points`` (particles per part and
    iteration): integers >= 1.

    Raises:
        ConfigError: Either is not.
    """
    for name, value in (("trace_every", every), ("trace_points", max_points)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all: into a hidden sibling of this process, then renamed
    over it, so that a reader (another run, a resume) never sees half a file, and a failed write leaves the
    old file and no temporary one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def estimate_field(estimate, name: str, default=None):
    """A field of an estimate, whichever form it has: a ``wbp.solver.Estimate`` or the dict of
    ``read_estimate`` (an estimate.json read back)."""
    if isinstance(estimate, dict):
        return estimate.get(name, default)
    return getattr(estimate, name, default)


def write_estimate(path: str | os.PathLike, estimates: dict) -> None:
    """Write ``{"<object>": {"parts": {"<part>": 4x4}, "joints": {"<joint>": value}, "score": float,
    "joint_residuals": {"<joint>": [metres, radians]}}}``.

    Args:
        path: The JSON file to write (its folder is created).
        estimates: ``wbp.solver.Estimate`` by object name, or ``read_estimate``'s dicts.
    """
    if not isinstance(estimates, dict):
        raise TypeError(
            f"estimates must be a dict by object name, got {type(estimates).__name__} (a localize "
            "result's are its .estimates)"
        )
    data = {}
    for name, e in estimates.items():
        get = functools.partial(estimate_field, e)
        data[name] = {
            "parts": {
                part: _json_numbers(np.asarray(T, dtype=np.float64)) for part, T in get("parts").items()
            },
            "joints": {joint: _json_numbers(np.float64(q)) for joint, q in get("joints").items()},
            "score": _json_numbers(np.float64(get("score", np.nan))),
            "joint_residuals": {
                j: _json_numbers(np.asarray(r, np.float64)) for j, r in get("joint_residuals", {}).items()
            },
        }
    write_text_atomic(output_file(path, "the estimate"), json.dumps(data, indent=1, allow_nan=False))


def _json_numbers(a: np.ndarray):
    """``a`` as nested lists of floats with every non-finite value as None (JSON null; strict JSON has no
    NaN or Infinity, which Python's json would write as bare tokens other readers refuse)."""
    return np.where(np.isfinite(a), a, None).tolist() if a.ndim else (float(a) if np.isfinite(a) else None)


def _from_json(v, path: Path, what: str) -> np.ndarray:
    """A number or nested lists of numbers from estimate.json, None read back as NaN."""
    try:
        return np.asarray(np.where(np.equal(v, None), np.nan, v), dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{path}: {what} is not a number or an array of numbers: {v!r}") from None


def read_estimate(path: str | os.PathLike) -> dict[str, dict]:
    """Read an estimate.json back.

    Returns:
        ``{"<object>": {"parts": {part: 4x4 ndarray}, "joints": {joint: value}, "score": float,
        "joint_residuals": {joint: (metres, radians)}}}`` (residuals empty for a file written without them).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not all(
        isinstance(e, dict) and isinstance(e.get("parts"), dict) and isinstance(e.get("joints"), dict)
        for e in data.values()
    ):
        raise SceneError(f'{path}: expected {{object: {{"parts": {{...}}, "joints": {{...}}, "score": x}}}}')
    out = {}
    for name, e in data.items():
        parts = {p: _from_json(T, path, f"object {name!r} part {p!r}") for p, T in e["parts"].items()}
        bad = [p for p, T in parts.items() if T.shape != (4, 4)]
        if bad:
            raise SceneError(f"{path}: object {name!r}: part poses {bad} are not 4x4")
        joints = {
            j: float(_from_json(q, path, f"object {name!r} joint {j!r}")) for j, q in e["joints"].items()
        }
        score = float(_from_json(e.get("score"), path, f"object {name!r} score"))
        residuals = {}
        for j, r in (e.get("joint_residuals") or {}).items():
            r = _from_json(r, path, f"object {name!r} joint residual {j!r}")
            if r.shape != (2,):
                raise SceneError(f"{path}: object {name!r}: joint residual {j!r} is not [metres, radians]")
            residuals[j] = (float(r[0]), float(r[1]))
        out[name] = {"parts": parts, "joints": joints, "score": score, "joint_residuals": residuals}
    return out
