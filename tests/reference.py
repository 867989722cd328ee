"""Float64 reference implementations that do not use Warp, shared by the tests."""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector


def pixel_rays(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (H*W, 3) through the pixel centres (camera frame, row-major) and their z."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))  # OpenCV: pixel (u, v) has its centre at (u, v)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / n, (1.0 / n[:, 0])


def raycast_reference(
    meshes: list[trimesh.Trimesh], poses: list[np.ndarray], K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Render depth (H, W; 0 = no hit) and label (H, W; -1 = none, else mesh index) with trimesh's
    pure-NumPy triangle intersector (no Embree, no Warp), in float64.

    Depth is the z coordinate of the first hit in the camera frame, as a depth sensor reports it.
    """
    dirs, dz = pixel_rays(K, width, height)
    best_t = np.full(len(dirs), np.inf)
    label = np.full(len(dirs), -1, dtype=np.int64)
    for index, (mesh, pose) in enumerate(zip(meshes, poses, strict=True)):
        m = mesh.copy()
        m.apply_transform(np.asarray(pose, dtype=np.float64))
        locs, ray_idx, _ = RayMeshIntersector(m).intersects_location(
            np.zeros_like(dirs), dirs, multiple_hits=True
        )
        if len(ray_idx) == 0:
            continue
        t = np.einsum("ij,ij->i", locs, dirs[ray_idx])
        keep = t > 1e-9
        t, ray_idx = t[keep], ray_idx[keep]
        mesh_t = np.full(len(dirs), np.inf)
        np.minimum.at(mesh_t, ray_idx, t)
        closer = mesh_t < best_t
        best_t[closer] = mesh_t[closer]
        label[closer] = index
    depth = np.where(np.isfinite(best_t), best_t * dz, 0.0)
    return depth.reshape(height, width), label.reshape(height, width)


def raycast_pixels_reference(
    mesh: trimesh.Trimesh, pose: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray
) -> np.ndarray:
    """Depth (n,; 0 = no hit) of one mesh at camera-from-mesh ``pose`` through the centres of the pixels
    (u[k], v[k]) only, in float64 with trimesh's pure-NumPy triangle intersector (``raycast_reference``'s
    conventions: OpenCV K, depth is the camera-frame z of the first hit)."""
    u = np.asarray(u, dtype=np.float64).ravel()
    v = np.asarray(v, dtype=np.float64).ravel()
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    n = np.linalg.norm(d, axis=1)
    dirs = d / n[:, None]
    best_t = np.full(len(dirs), np.inf)
    if len(dirs):
        m = mesh.copy()
        m.apply_transform(np.asarray(pose, dtype=np.float64))
        locs, ray_idx, _ = RayMeshIntersector(m).intersects_location(
            np.zeros_like(dirs), dirs, multiple_hits=True
        )
        if len(ray_idx):
            t = np.einsum("ij,ij->i", locs, dirs[ray_idx])
            keep = t > 1e-9
            np.minimum.at(best_t, ray_idx[keep], t[keep])
    return np.where(np.isfinite(best_t), best_t / n, 0.0)
