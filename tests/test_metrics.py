"""ADD / ADD-S / pass-rate metrics against brute-force float64 references and hand-computed cases."""

import numpy as np
import pytest
import trimesh

from wbp import metrics
from wbp.model import ObjectModel, Part, axis_angle_matrix


def _random_pose(rng, max_angle=np.pi, scale=0.1):
    T = np.eye(4)
    T[:3, :3] = axis_angle_matrix(rng.normal(size=3), rng.uniform(0, max_angle))
    T[:3, 3] = rng.normal(size=3) * scale
    return T


def _apply(T, points):
    """R p + t for every point, written out per coordinate (independent of wbp.metrics' matrix product)."""
    out = np.empty_like(points, dtype=np.float64)
    for i in range(3):
        out[:, i] = sum(T[i, j] * points[:, j] for j in range(3)) + T[i, 3]
    return out


def _brute_add(points, gt, est):
    a, b = _apply(gt, points), _apply(est, points)
    return float(np.mean(np.sqrt(np.sum((a - b) ** 2, axis=1))))


def _brute_add_s(points_gt, points_est):
    """Mean over the estimated points of the distance to the nearest ground-truth point (all pairs)."""
    d = np.sqrt(np.sum((points_est[:, None, :] - points_gt[None, :, :]) ** 2, axis=2))
    return float(np.mean(d.min(axis=1)))


def test_add_pure_translation_is_distance(rng):
    """A pure translation by d moves every point by d, so ADD = d (and ADD-S <= d)."""
    points = rng.normal(size=(300, 3)) * 0.05
    gt = np.eye(4)
    gt[:3, :3] = axis_angle_matrix(rng.normal(size=3), rng.uniform(0, np.pi))
    d = rng.uniform(0.001, 0.1)
    offset = rng.normal(size=3)
    est = gt.copy()
    est[:3, 3] += d * offset / np.linalg.norm(offset)
    assert np.isclose(metrics.add(points, gt, est), d, rtol=1e-12)
    assert metrics.add_s(points, gt, est) <= d + 1e-12


def test_add_and_adds_match_brute_force(rng):
    """ADD and ADD-S equal an all-pairs float64 computation on random rotation + translation pairs."""
    # An anisotropic cloud, so that no rotation maps it onto itself and ADD-S stays clearly above zero.
    points = rng.normal(size=(250, 3)) * np.array([0.08, 0.03, 0.01])
    for _ in range(5):
        gt = _random_pose(rng)
        est = gt @ _random_pose(rng, max_angle=0.5, scale=0.02)
        ref_add = _brute_add(points, gt, est)
        ref_add_s = _brute_add_s(_apply(gt, points), _apply(est, points))
        assert ref_add_s > 1e-3 and ref_add_s < ref_add
        np.testing.assert_allclose(metrics.add(points, gt, est), ref_add, rtol=1e-12)
        np.testing.assert_allclose(metrics.add_s(points, gt, est), ref_add_s, rtol=1e-12)


def test_adds_symmetric_cylinder():
    """Rotating a cylinder about its axis: ADD-S is ~0 (dense surface samples) while ADD is large."""
    mesh = trimesh.creation.cylinder(radius=0.02, height=0.15, sections=128)
    points, _ = trimesh.sample.sample_surface_even(mesh, 20000, seed=1)
    gt = np.eye(4)
    est = np.eye(4)
    est[:3, :3] = axis_angle_matrix([0, 0, 1], np.pi / 2)
    assert metrics.add(points, gt, est) > 0.015
    assert metrics.add_s(points, gt, est) < 0.002


def _part(name, points):
    box = trimesh.creation.box(extents=np.ptp(points, axis=0))
    return Part(
        name=name,
        mesh=box,
        points=points,
        center=points.mean(axis=0),
        radius=float(np.linalg.norm(points - points.mean(axis=0), axis=1).max()),
        bbox=np.stack([points.min(axis=0), points.max(axis=0)]),
    )


def test_object_errors_match_brute_force(rng):
    """Per-part ADD / ADD-S and the object's (parts' points pooled) equal all-pairs float64 references."""
    names = ["handle", "blade", "tip"]
    clouds = [rng.normal(size=(120, 3)) * rng.uniform(0.005, 0.06, size=3) for _ in names]
    model = ObjectModel(
        name="tool", parts=[_part(n, p) for n, p in zip(names, clouds, strict=True)], joints=[]
    )
    gt = {n: _random_pose(rng) for n in names}
    est = {n: gt[n] @ _random_pose(rng, max_angle=0.4, scale=0.02) for n in names}
    out = metrics.object_errors(model, gt, est)
    assert set(out["parts"]) == set(names)
    for n, p in zip(names, clouds, strict=True):
        np.testing.assert_allclose(out["parts"][n]["add"], _brute_add(p, gt[n], est[n]), rtol=1e-12)
        ref_s = _brute_add_s(_apply(gt[n], p), _apply(est[n], p))
        np.testing.assert_allclose(out["parts"][n]["add_s"], ref_s, rtol=1e-12)
    # Equal point counts: the object's ADD is the mean of its parts' ADDs.
    ref_add = np.mean([_brute_add(p, gt[n], est[n]) for n, p in zip(names, clouds, strict=True)])
    np.testing.assert_allclose(out["object"]["add"], ref_add, rtol=1e-12)
    g = np.concatenate([_apply(gt[n], p) for n, p in zip(names, clouds, strict=True)])
    e = np.concatenate([_apply(est[n], p) for n, p in zip(names, clouds, strict=True)])
    np.testing.assert_allclose(out["object"]["add_s"], _brute_add_s(g, e), rtol=1e-12)
    with pytest.raises(KeyError):
        metrics.object_errors(model, gt, {n: est[n] for n in names[:2]})


def test_object_adds_pools_parts(rng):
    """Two parts with the same points and swapped poses: each part's ADD-S is large, the object's is 0."""
    points = rng.normal(size=(200, 3)) * np.array([0.05, 0.02, 0.01])
    model = ObjectModel(name="pair", parts=[_part("a", points), _part("b", points.copy())], joints=[])
    gt = {"a": _random_pose(rng), "b": _random_pose(rng)}
    gt["b"][:3, 3] = gt["a"][:3, 3] + 0.3  # far apart, so a part's points never lie near the other's
    out = metrics.object_errors(model, gt, {"a": gt["b"], "b": gt["a"]})
    assert out["parts"]["a"]["add_s"] > 0.1 and out["parts"]["b"]["add_s"] > 0.1
    assert out["object"]["add_s"] < 1e-12
    np.testing.assert_allclose(out["object"]["add"], out["parts"]["a"]["add"], rtol=1e-12)


def test_pass_rate_and_curve(rng):
    """Pass rates count errors strictly under the threshold, on the curve's grid as at the paper's 4 cm."""
    errors = np.array([0.01, 0.039, 0.04, 0.2])
    assert metrics.pass_rate(errors, 0.04) == 0.5
    t, r = metrics.pass_rate_curve(errors, 0.1, 11)
    assert r[0] == 0.0 and np.all(np.diff(r) >= 0) and r[-1] == 0.75
    np.testing.assert_allclose(t, np.arange(11) * 0.01, atol=1e-15)
    # An error exactly at 4 cm does not pass at 4 cm, on the curve as in pass_rate.
    k = int(np.argmin(np.abs(t - 0.04)))
    errors = np.array([0.01, 0.039, t[k], t[k], 0.2])
    _, r = metrics.pass_rate_curve(errors, 0.1, 11)
    assert r[k] == 0.4 == metrics.pass_rate(errors, t[k]) and r[k + 1] == 0.8
    # Random errors, some exactly on grid thresholds, against a counting loop.
    t, _ = metrics.pass_rate_curve(np.zeros(1), 0.1, 101)
    errors = np.concatenate([rng.uniform(0, 0.12, 40), t[rng.integers(0, 101, 20)]])
    t, r = metrics.pass_rate_curve(errors, 0.1, 101)
    ref = [sum(1 for e in errors if e < x) / len(errors) for x in t]
    np.testing.assert_array_equal(r, ref)
    assert np.isnan(metrics.pass_rate([], 0.04))
