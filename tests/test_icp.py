"""Batched point-to-plane ICP (wbp.icp): closest points against trimesh, recovery of known perturbations."""

import numpy as np
import trimesh

from wbp.icp import closest_points, icp
from wbp.model import axis_angle_matrix
from wbp.render import build_warp_mesh
from wbp.synth import tool_model


def _pose(rng, angle, t):
    T = np.eye(4)
    T[:3, :3] = axis_angle_matrix(rng.normal(size=3), angle)
    T[:3, 3] = t
    return T


def test_closest_points_match_trimesh(device, rng):
    """The kernel's closest points and distances on a posed mesh equal trimesh's float64 ones within 1e-5."""
    part = tool_model("hammer").parts[1]
    mesh = build_warp_mesh(part.mesh, device)
    pose = _pose(rng, rng.uniform(0, np.pi), [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.7])
    # Points 1-10 mm outside the surface along the face normal: their closest point is unique (inside a
    # solid, points near the medial axis have near-ties that float32 and float64 may break differently).
    samples, face = trimesh.sample.sample_surface(part.mesh, 200, seed=int(rng.integers(2**31)))
    local = samples + part.mesh.face_normals[face] * rng.uniform(0.001, 0.01, (200, 1))
    pts = local @ pose[:3, :3].T + pose[:3, 3]
    c, n, d = closest_points(mesh, pose[None], pts, device)
    posed = part.mesh.copy()
    posed.apply_transform(pose)
    ref, ref_d, tri = trimesh.proximity.closest_point(posed, pts)
    np.testing.assert_allclose(d[0], ref_d, atol=1e-5)
    # Equal distances with different points are ties (concave edges); all but those must agree exactly.
    same = np.abs(c[0] - ref).max(axis=1) < 1e-5
    assert same.mean() >= 0.97, same.mean()
    np.testing.assert_allclose(c[0][same], ref[same], atol=1e-5)
    # Normals: unit face normals of the faces found (up to the choice among equidistant faces).
    np.testing.assert_allclose(np.linalg.norm(n[0], axis=1), 1.0, atol=1e-5)
    agree = np.abs(np.sum(n[0] * posed.face_normals[tri], axis=1)) > 0.999
    assert agree.mean() > 0.9


def test_icp_recovers_small_perturbations(device, rng):
    """ICP from 5-10 deg / ~1 cm perturbations recovers the pose of a part's own surface samples to < 1 mm."""
    model = tool_model("longnose_pliers")
    parts = [tool_model("hammer").parts[1], model.parts[0]]
    meshes = [build_warp_mesh(p.mesh, device) for p in parts]
    gts, clouds, inits, mesh_of = [], [], [], []
    for k in range(4):
        part = parts[k % 2]
        gt = _pose(rng, rng.uniform(0, np.pi), [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.7])
        start = 0.0
        while start < 0.002:  # a rotation and a shift that nearly cancel are not a perturbation
            delta = _pose(rng, np.deg2rad(rng.uniform(5, 10)), rng.normal(size=3) * 0.01 / np.sqrt(3))
            moved = part.points @ (gt @ delta)[:3, :3].T + (gt @ delta)[:3, 3]
            start = np.linalg.norm(moved - (part.points @ gt[:3, :3].T + gt[:3, 3]), axis=1).mean()
        gts.append(gt)
        clouds.append(part.points @ gt[:3, :3].T + gt[:3, 3])
        inits.append(gt @ delta)  # about the part frame, so the displacement stays ~1 cm
        mesh_of.append(k % 2)
    res = icp(meshes, clouds, np.array(mesh_of), np.arange(4), np.stack(inits), device, iterations=30)
    for k in range(4):
        pts = parts[k % 2].points
        err = np.linalg.norm(
            pts @ (res.poses[k][:3, :3] - gts[k][:3, :3]).T + res.poses[k][:3, 3] - gts[k][:3, 3], axis=1
        )
        assert err.mean() < 1e-3, (k, err.mean())
        assert res.fitness[k] > 0.99
