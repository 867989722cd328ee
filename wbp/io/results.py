"""Estimates out and back: ``OUT/estimate.json`` of ``wbp localize`` (DESIGN.md, "Scene directory")."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..types import SceneError


def write_estimate(path: str | os.PathLike, estimates: dict) -> None:
    """Write ``{"<object>": {"parts": {"<part>": 4x4}, "joints": {"<joint>": value}, "score": float}}``.

    Args:
        path: The JSON file to write (its folder is created).
        estimates: ``wbp.solver.Estimate`` by object name.
    """
    data = {
        name: {
            "parts": {part: np.asarray(T, dtype=np.float64).tolist() for part, T in e.parts.items()},
            "joints": {joint: float(q) for joint, q in e.joints.items()},
            "score": float(e.score) if math.isfinite(e.score) else None,
        }
        for name, e in estimates.items()
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def read_estimate(path: str | os.PathLike) -> dict[str, dict]:
    """Read an estimate.json back.

    Returns:
        ``{"<object>": {"parts": {part: 4x4 ndarray}, "joints": {joint: value}, "score": float}}``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: not valid JSON ({e})") from None
    out = {}
    for name, e in data.items():
        parts = {p: np.asarray(T, dtype=np.float64) for p, T in e["parts"].items()}
        bad = [p for p, T in parts.items() if T.shape != (4, 4)]
        if bad:
            raise SceneError(f"{path}: object {name!r}: part poses {bad} are not 4x4")
        score = e.get("score")
        score = float("nan") if score is None else float(score)
        out[name] = {"parts": parts, "joints": dict(e["joints"]), "score": score}
    return out
