"""Batched point-to-plane ICP of part meshes against observed point clouds, in Warp.

Used by the evaluation's ICP baselines (DRN+ICP, MP+RGB+ICP). Many problems run together: problem k
aligns mesh ``mesh_of[k]`` starting at ``init_poses[k]`` (camera-from-part) to cloud ``cloud_of[k]``.
Every iteration does one launch for all (problem, point) pairs, finding the closest point on the posed
mesh with ``wp.mesh_query_point_no_sign`` (face and barycentrics, then ``wp.mesh_eval_position`` and
``wp.mesh_eval_face_normal``) and rejecting pairs farther than the current maximum distance; a second launch
accumulates each problem's 6x6 point-to-plane normal equations, which the host solves with NumPy (6x6 per
problem is too small to be worth a device solve) before uploading the updated poses.

Why Warp rather than Open3D: the meshes already live on the device as ``wp.Mesh`` BVHs for the renderer,
so closest-point queries stay on the GPU path next to the solver, and wbp takes on no extra dependency
(Open3D has no wheels for every Python / CUDA combination wbp supports).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import warp as wp

from .geometry import matrix_to_pq
from .kernels import icp as kernels
from .model import axis_angle_matrix


@dataclasses.dataclass
class ICPResult:
    """Refined poses and their fitness, one per problem."""

    poses: np.ndarray
    """Refined camera-from-part poses, shape (n_problems, 4, 4)."""
    fitness: np.ndarray
    """Fraction of the cloud's points within ``inlier_dist`` of the posed mesh, shape (n_problems,)."""
    rmse: np.ndarray
    """RMSE [m] of the inlier distances, shape (n_problems,); inf with no inlier."""


def _upload_poses(poses: np.ndarray, out: wp.array) -> None:
    out.assign(matrix_to_pq(np.asarray(poses, dtype=np.float64)).astype(np.float32))


class _Batch:
    """Device buffers of one batch of problems."""

    def __init__(self, meshes, clouds, mesh_of, cloud_of, device):
        self.device = device
        sizes = np.array([len(c) for c in clouds], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
        pts = np.concatenate([np.asarray(c, np.float32).reshape(-1, 3) for c in clouds] + [np.zeros((1, 3))])
        n = len(mesh_of)
        self.n = n
        self.count_host = sizes[cloud_of].astype(np.int32)
        self.max_count = max(1, int(self.count_host.max()) if n else 1)
        self.mesh_ids = wp.array(
            np.array([meshes[m].id for m in mesh_of], dtype=np.uint64), dtype=wp.uint64, device=device
        )
        self.points = wp.array(pts.astype(np.float32), dtype=wp.vec3, device=device)
        self.start = wp.array(offsets[cloud_of].astype(np.int32), dtype=wp.int32, device=device)
        self.count = wp.array(self.count_host, dtype=wp.int32, device=device)
        self.poses = wp.zeros(n, dtype=wp.transform, device=device)
        shape = (n, self.max_count)
        self.closest = wp.zeros(shape, dtype=wp.vec3, device=device)
        self.normal = wp.zeros(shape, dtype=wp.vec3, device=device)
        self.dist = wp.zeros(shape, dtype=wp.float32, device=device)
        self.A = wp.zeros(n, dtype=kernels.mat66, device=device)
        self.b = wp.zeros(n, dtype=kernels.vec6, device=device)
        self.stats = wp.zeros((n, 3), dtype=wp.float32, device=device)

    def query(self, max_dist: float) -> None:
        wp.launch(
            kernels.closest_points,
            dim=(self.n, self.max_count),
            inputs=[self.mesh_ids, self.poses, self.points, self.start, self.count, float(max_dist)],
            outputs=[self.closest, self.normal, self.dist],
            device=self.device,
        )

    def accumulate(self, inlier_dist: float) -> None:
        wp.launch(
            kernels.normal_equations,
            dim=self.n,
            inputs=[
                self.poses,
                self.points,
                self.start,
                self.count,
                self.closest,
                self.normal,
                self.dist,
                float(inlier_dist),
            ],
            outputs=[self.A, self.b, self.stats],
            device=self.device,
        )


def closest_points(
    mesh: wp.Mesh, poses: np.ndarray, points: np.ndarray, device: str, max_dist: float = 1.0e3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points on a posed mesh (the ICP kernel's query), for each pose and point.

    Args:
        mesh: The part mesh (``wbp.render.build_warp_mesh``), in its own frame.
        poses: Camera-from-part poses, shape (n_poses, 4, 4).
        points: Query points in the camera frame, shape (n_points, 3).
        device: Warp device.
        max_dist: Points with no surface within this distance [m] get distance -1.

    Returns:
        ``(closest, normal, dist)``: closest points and unit face normals in the camera frame, shapes
        (n_poses, n_points, 3), and distances [m], shape (n_poses, n_points).
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    batch = _Batch([mesh], [points], np.zeros(len(poses), int), np.zeros(len(poses), int), device)
    _upload_poses(poses, batch.poses)
    batch.query(max_dist)
    return batch.closest.numpy(), batch.normal.numpy(), batch.dist.numpy()


def icp(
    meshes: Sequence[wp.Mesh],
    clouds: Sequence[np.ndarray],
    mesh_of: np.ndarray,
    cloud_of: np.ndarray,
    init_poses: np.ndarray,
    device: str,
    iterations: int = 25,
    max_dist: float = 0.05,
    final_max_dist: float = 0.015,
    inlier_dist: float = 0.01,
    damping: float = 1.0e-6,
) -> ICPResult:
    """Point-to-plane ICP of many (mesh, cloud, initial pose) problems at once.

    The rejection distance shrinks geometrically from ``max_dist`` to ``final_max_dist`` over the
    iterations, so far-off proposals can still pull in and converged ones ignore outliers.

    Args:
        meshes: Warp meshes of the parts (part frame); keep them alive during the call.
        clouds: Observed point clouds in the camera frame, each shape (n_i, 3) with n_i >= 1.
        mesh_of: Mesh index of each problem, shape (n_problems,).
        cloud_of: Cloud index of each problem, shape (n_problems,).
        init_poses: Initial camera-from-part poses, shape (n_problems, 4, 4).
        device: Warp device.
        iterations: Gauss-Newton iterations.
        max_dist: First rejection distance [m]: pairs farther apart are left out.
        final_max_dist: Last rejection distance [m].
        inlier_dist: Distance [m] under which a point counts as an inlier for the fitness.
        damping: Levenberg damping added to the diagonal of each normal matrix (relative to its trace).

    Returns:
        Refined poses, fitness (inlier fraction) and inlier RMSE per problem.
    """
    mesh_of = np.asarray(mesh_of, dtype=np.int64)
    cloud_of = np.asarray(cloud_of, dtype=np.int64)
    poses = np.array(init_poses, dtype=np.float64).reshape(-1, 4, 4)
    n = len(poses)
    if not (len(mesh_of) == len(cloud_of) == n):
        raise ValueError(f"mesh_of, cloud_of and init_poses disagree: {len(mesh_of)}, {len(cloud_of)}, {n}")
    if n == 0:
        return ICPResult(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0))
    if any(len(c) == 0 for c in clouds):
        raise ValueError("every cloud needs at least one point")
    batch = _Batch(meshes, clouds, mesh_of, cloud_of, device)
    ratio = (final_max_dist / max_dist) ** (1.0 / max(1, iterations - 1))
    eye6 = np.eye(6)
    for it in range(iterations):
        _upload_poses(poses, batch.poses)
        batch.query(max_dist * ratio**it)
        batch.accumulate(inlier_dist)
        A = batch.A.numpy().astype(np.float64)
        b = batch.b.numpy().astype(np.float64)
        used = batch.stats.numpy()[:, 0]
        for k in range(n):
            if used[k] < 6:
                continue
            lam = damping * max(np.trace(A[k]), 1e-12)
            try:
                x = np.linalg.solve(A[k] + lam * eye6, b[k])
            except np.linalg.LinAlgError:
                continue
            angle = float(np.linalg.norm(x[:3]))
            R = axis_angle_matrix(x[:3] / angle, angle) if angle > 1e-12 else np.eye(3)
            poses[k, :3, :3] = R @ poses[k, :3, :3]
            poses[k, :3, 3] += x[3:]
        # Re-orthonormalise against float drift.
        u, _, vt = np.linalg.svd(poses[:, :3, :3])
        poses[:, :3, :3] = u @ vt
    _upload_poses(poses, batch.poses)
    batch.query(final_max_dist)
    batch.accumulate(inlier_dist)
    stats = batch.stats.numpy().astype(np.float64)
    fitness = stats[:, 1] / np.maximum(batch.count_host, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rmse = np.where(stats[:, 1] > 0, np.sqrt(stats[:, 2] / np.maximum(stats[:, 1], 1)), np.inf)
    return ICPResult(poses=poses, fitness=fitness, rmse=rmse)
