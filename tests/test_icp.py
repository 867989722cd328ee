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


def _noisy_cloud_with_outliers(part, rng, n_in, n_out, sigma):
    """Part-frame cloud: n_in surface samples moved N(0, sigma) along their face normal, then n_out outliers
    3-5 cm off the surface, all above the part's +z side (clutter on one side, so that outliers kept in the
    solve would drag the pose)."""
    seed = int(rng.integers(2**31))
    pts, face = trimesh.sample.sample_surface(part.mesh, n_in, seed=seed)
    inliers = pts + part.mesh.face_normals[face] * rng.normal(0.0, sigma, (n_in, 1))
    outliers = np.zeros((0, 3))
    while len(outliers) < n_out:
        cand, face = trimesh.sample.sample_surface(part.mesh, 4 * n_out, seed=int(rng.integers(2**31)))
        normal = part.mesh.face_normals[face]
        cand = cand + normal * rng.uniform(0.03, 0.05, (len(cand), 1))
        _, d, _ = trimesh.proximity.closest_point(part.mesh, cand)
        keep = (normal[:, 2] > 0.5) & (d > 0.03) & (d < 0.05)
        outliers = np.concatenate([outliers, cand[keep]])
    return np.concatenate([inliers, outliers[:n_out]])


def _check_stats(fitness, rmse, part, pose, cloud, inlier_dist):
    """ICP's fitness and inlier RMSE equal those of trimesh's float64 distances from the cloud to the posed
    mesh, up to the points within 1e-5 m of ``inlier_dist`` (float32 may put them either side); returns the
    reference (fitness, rmse)."""
    posed = part.mesh.copy()
    posed.apply_transform(pose)
    _, d, _ = trimesh.proximity.closest_point(posed, cloud)
    lo, hi = d < inlier_dist - 1e-5, d < inlier_dist + 1e-5
    assert lo.mean() - 1e-9 <= fitness <= hi.mean() + 1e-9, (fitness, lo.mean(), hi.mean())
    # Every inlier distance is under inlier_dist, so adding the borderline points can only raise the RMSE.
    rms_lo, rms_hi = np.sqrt(np.mean(d[lo] ** 2)), np.sqrt(np.mean(d[hi] ** 2))
    assert rms_lo * (1 - 1e-3) <= rmse <= rms_hi * (1 + 1e-3), (rmse, rms_lo, rms_hi)
    inl = d < inlier_dist
    return inl.mean(), np.sqrt(np.mean(d[inl] ** 2))


def test_icp_rejects_outliers(device, rng):
    """With 20 % outliers 3-5 cm off the surface and 1 mm noise, ICP recovers the pose to < 2 mm, its
    fitness is the inlier fraction and its RMSE the noise level, as trimesh's float64 distances give."""
    # Both plier halves: flat parts that pin every degree of freedom (on a hammer handle, whose end caps get
    # few samples, the outliers' early pull can slide the part along its axis for good).
    parts = tool_model("longnose_pliers").parts[:2]
    meshes = [build_warp_mesh(p.mesh, device) for p in parts]
    n_in, n_out, sigma = 400, 100, 0.001
    gts, clouds, inits = [], [], []
    for k in range(4):
        part = parts[k % 2]
        gt = _pose(rng, rng.uniform(0, np.pi), [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.7])
        local = _noisy_cloud_with_outliers(part, rng, n_in, n_out, sigma)
        gts.append(gt)
        clouds.append(local @ gt[:3, :3].T + gt[:3, 3])
        inits.append(gt @ _pose(rng, np.deg2rad(rng.uniform(2, 4)), rng.normal(size=3) * 0.004 / np.sqrt(3)))
    mesh_of = np.arange(4) % 2
    # 40 iterations: after the outliers' pull of the first ones, 25 may leave a problem 1-2 mm short.
    res = icp(meshes, clouds, mesh_of, np.arange(4), np.stack(inits), device, iterations=40)
    # A second, one-step run from the converged poses with an inlier distance inside the noise: here part of
    # the pairs (within final_max_dist) are not inliers, so fitness and RMSE must count inliers only.
    tight = sigma
    args = (meshes, clouds, mesh_of, np.arange(4))
    res2 = icp(*args, res.poses, device, iterations=1, max_dist=0.015, inlier_dist=tight)
    for k in range(4):
        part = parts[k % 2]
        pts = part.points
        err = np.linalg.norm(
            pts @ (res.poses[k][:3, :3] - gts[k][:3, :3]).T + res.poses[k][:3, 3] - gts[k][:3, 3], axis=1
        )
        assert err.mean() < 2e-3, (k, err.mean())  # ~0.5 mm; 15-25 mm if outliers stay in
        fit, rmse = _check_stats(res.fitness[k], res.rmse[k], part, res.poses[k], clouds[k], 0.01)
        assert abs(fit - n_in / (n_in + n_out)) < 0.01, (k, fit)
        assert 0.75 * sigma < rmse < 1.25 * sigma, (k, rmse)
        fit, _ = _check_stats(res2.fitness[k], res2.rmse[k], part, res2.poses[k], clouds[k], tight)
        assert fit < 0.7, (k, fit)  # |N(0, sigma)| < sigma for ~68 % of the inliers
