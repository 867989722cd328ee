"""ADD / ADD-S / pass-rate metrics on hand-computed cases."""

import numpy as np
import trimesh

from wbp import metrics
from wbp.model import axis_angle_matrix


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


def test_adds_symmetric_cylinder():
    """Rotating a cylinder about its axis: ADD-S is ~0 (dense surface samples) while ADD is large."""
    mesh = trimesh.creation.cylinder(radius=0.02, height=0.15, sections=128)
    points, _ = trimesh.sample.sample_surface_even(mesh, 20000, seed=1)
    gt = np.eye(4)
    est = np.eye(4)
    est[:3, :3] = axis_angle_matrix([0, 0, 1], np.pi / 2)
    assert metrics.add(points, gt, est) > 0.015
    assert metrics.add_s(points, gt, est) < 0.002


def test_pass_rate_and_curve():
    """Pass rate counts errors strictly under the threshold; the curve is monotone from 0 to 1."""
    errors = np.array([0.01, 0.039, 0.04, 0.2])
    assert metrics.pass_rate(errors, 0.04) == 0.5
    t, r = metrics.pass_rate_curve(errors, 0.1, 11)
    assert r[0] == 0.0 and np.all(np.diff(r) >= 0) and r[-1] == 0.75
    assert np.isclose(t[-1], 0.1)
