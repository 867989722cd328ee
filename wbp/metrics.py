"""Pose-error metrics of the paper: ADD, ADD-S and pass rates, per part and per object (metres)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .model import ObjectModel


def _transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]


__all__ = ["add", "add_s", "object_errors", "pass_rate", "pass_rate_curve"]


def add(points: np.ndarray, pose_gt: np.ndarray, pose_est: np.ndarray) -> float:
    """ADD: mean distance between corresponding model points under the ground-truth and estimated poses.

    Args:
        points: Model points, shape (n, 3), in the part frame.
        pose_gt: Ground-truth pose (4x4).
        pose_est: Estimated pose (4x4).
    """
    return float(np.linalg.norm(_transform(points, pose_gt) - _transform(points, pose_est), axis=1).mean())


def add_s(points: np.ndarray, pose_gt: np.ndarray, pose_est: np.ndarray) -> float:
    """ADD-S: mean distance from each estimated model point to the nearest ground-truth model point."""
    gt = _transform(points, pose_gt)
    dist, _ = cKDTree(gt).query(_transform(points, pose_est), k=1)
    return float(np.mean(dist))


def object_errors(
    model: ObjectModel, gt: dict[str, np.ndarray], est: dict[str, np.ndarray]
) -> dict[str, dict[str, float]]:
    """ADD and ADD-S of every part and of the whole object (over all of its parts' points pooled).

    Every part carries the same number of surface points (``load_object``'s ``n_points``), so each part
    weighs alike in the object's figures whatever its area: the object's ADD is the mean of its parts' ADDs
    (a small blade counts as much as its handle; an area-weighted pool would let the larger part dominate).

    Returns:
        ``{"parts": {part: {"add": m, "add_s": m}}, "object": {"add": m, "add_s": m}}`` in metres.
    """
    parts = {}
    gt_all, est_all = [], []
    for part in model.parts:
        if part.name not in gt or part.name not in est:
            raise KeyError(
                f"part {part.name!r} of {model.name!r} missing from the ground truth or the estimate"
            )
        parts[part.name] = {
            "add": add(part.points, gt[part.name], est[part.name]),
            "add_s": add_s(part.points, gt[part.name], est[part.name]),
        }
        gt_all.append(_transform(part.points, gt[part.name]))
        est_all.append(_transform(part.points, est[part.name]))
    g, e = np.concatenate(gt_all), np.concatenate(est_all)
    dist, _ = cKDTree(g).query(e, k=1)
    whole = {"add": float(np.linalg.norm(g - e, axis=1).mean()), "add_s": float(dist.mean())}
    return {"parts": parts, "object": whole}


def pass_rate(errors: np.ndarray, threshold: float = 0.04) -> float:
    """Fraction of errors (metres) under ``threshold`` (the paper's 4 cm)."""
    errors = np.asarray(errors, dtype=np.float64)
    return float(np.mean(errors < threshold)) if errors.size else float("nan")


def pass_rate_curve(
    errors: np.ndarray, max_threshold: float = 0.10, n: int = 101
) -> tuple[np.ndarray, np.ndarray]:
    """Pass rate at thresholds evenly spaced over [0, max_threshold] metres: (thresholds, rates)."""
    thresholds = np.linspace(0.0, max_threshold, n)
    errors = np.asarray(errors, dtype=np.float64)
    rates = np.array([np.mean(errors < t) if errors.size else np.nan for t in thresholds])
    return thresholds, rates
