"""Rigid-transform helpers in float64 NumPy: 4x4 matrices <-> (position, xyzw quaternion) vectors.

A pose vector ``pq`` has 7 entries ``(px, py, pz, qx, qy, qz, qw)``, the layout of ``wp.transform``, so
``wp.array(pq.astype(np.float32), dtype=wp.transform)`` uploads poses for the kernels. Every function is
vectorised over leading dimensions. Also the point-set helpers the loader, the unary and the proposals share:
bounding box and sphere, principal axis, the back-projection of a depth image through the pixel centres, and
the intrinsics in the kernels' pixel coordinates (``pixel_intrinsics``).

Pixel conventions: a K (``Frame.K``, camera.json) is OpenCV's, as ROS ``camera_info``, BOP and OpenCV
calibration give it: pixel (u, v) has its centre at (u, v). The kernels work in pixel-area coordinates, where
pixel (u, v) covers [u, u + 1) x [v, v + 1) and has its centre at (u + 0.5, v + 0.5) (so a projected point
falls in pixel floor(x)); their principal point is OpenCV's plus half a pixel.
"""

from __future__ import annotations

import numpy as np


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternions of rotation matrices (Shepperd's method), with w >= 0.

    Shepperd's method picks, per matrix, the largest of 4*w^2, 4*x^2, 4*y^2, 4*z^2 and divides by it, so it
    stays accurate near 180 degree rotations where the trace-only formula loses all precision. A matrix that
    is not quite orthonormal gives the quaternion of a nearby rotation.

    Args:
        r: Rotation matrices, shape (..., 3, 3).

    Returns:
        Quaternions, shape (..., 4), xyzw, unit length, w >= 0.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotation matrices of shape (..., 3, 3), got {r.shape}")
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # Row i is 4 * q_i * q (xyzw order): every row is proportional to q, and row i has 4 * q_i^2 on its
    # own component, so the row with the largest such entry is the best conditioned one.
    rows = np.stack(
        [
            np.stack([1.0 + r00 - r11 - r22, r01 + r10, r02 + r20, r21 - r12], axis=-1),
            np.stack([r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21, r02 - r20], axis=-1),
            np.stack([r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22, r10 - r01], axis=-1),
            np.stack([r21 - r12, r02 - r20, r10 - r01, 1.0 + r00 + r11 + r22], axis=-1),
        ],
        axis=-2,
    )
    diag = np.stack([rows[..., 0, 0], rows[..., 1, 1], rows[..., 2, 2], rows[..., 3, 3]], axis=-1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(rows, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of xyzw quaternions (normalised first: any non-zero one; a zero one gives NaN).

    Args:
        q: Quaternions, shape (..., 4), xyzw.

    Returns:
        Rotation matrices, shape (..., 3, 3).
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"expected quaternions of shape (..., 4), got {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)], axis=-1),
            np.stack([2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)], axis=-1),
            np.stack([2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_pq(m: np.ndarray) -> np.ndarray:
    """Pose vectors ``(p, q)`` of rigid 4x4 transforms: translation and xyzw quaternion (w >= 0).

    Args:
        m: Homogeneous transforms, shape (..., 4, 4); the bottom row is ignored.

    Returns:
        Pose vectors, shape (..., 7): px, py, pz, qx, qy, qz, qw.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"expected transforms of shape (..., 4, 4), got {m.shape}")
    return np.concatenate([m[..., :3, 3], matrix_to_quat(m[..., :3, :3])], axis=-1)


def pq_to_matrix(pq: np.ndarray) -> np.ndarray:
    """Rigid 4x4 transforms of pose vectors ``(p, q)`` (the quaternion is normalised first).

    Args:
        pq: Pose vectors, shape (..., 7): px, py, pz, qx, qy, qz, qw.

    Returns:
        Homogeneous transforms, shape (..., 4, 4).
    """
    pq = np.asarray(pq, dtype=np.float64)
    if pq.shape[-1] != 7:
        raise ValueError(f"expected pose vectors of shape (..., 7), got {pq.shape}")
    m = np.zeros((*pq.shape[:-1], 4, 4))
    m[..., :3, :3] = quat_to_matrix(pq[..., 3:])
    m[..., :3, 3] = pq[..., :3]
    m[..., 3, 3] = 1.0
    return m


def bounding_box(points: np.ndarray) -> np.ndarray:
    """Axis-aligned bounding box of a point set: the min and max corners, shape (2, 3), float64."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.stack([points.min(axis=0), points.max(axis=0)])


def bounding_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """A sphere containing every point, centred on the bounding-box centre (not the minimal sphere).

    Args:
        points: Points, shape (n, 3), n >= 1.

    Returns:
        The centre, shape (3,), float64, and the radius (the farthest point's distance from it).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = bounding_box(points)
    centre = 0.5 * (lo + hi)
    return centre, float(np.linalg.norm(points - centre, axis=1).max())


def principal_axis(
    points: np.ndarray, weights: np.ndarray | None = None, min_ratio: float = 1.5
) -> tuple[np.ndarray, np.ndarray | None]:
    """Weighted centroid and longest principal axis of a point set.

    Args:
        points: Points, shape (n, 3).
        weights: Non-negative weight of each point, shape (n,); None weighs them alike.
        min_ratio: The axis is returned only where the spread (standard deviation) along it is at least this
            many times the spread along the next principal axis: a round or square cloud has no long axis.

    Returns:
        The centroid, shape (3,), float64 (zeros for no points), and the unit axis (its sign arbitrary),
        shape (3,), or None where there are fewer than 3 points, no weight or no long axis.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    total = w.sum()
    if len(points) < 3 or total <= 0:
        return (points.mean(axis=0) if len(points) else np.zeros(3)), None
    centroid = (points * w[:, None]).sum(axis=0) / total
    d = points - centroid
    cov = (d * w[:, None]).T @ d / total
    evals, evecs = np.linalg.eigh(cov)
    if evals[2] <= 0 or evals[2] < min_ratio**2 * max(evals[1], 0.0):
        return centroid, None
    return centroid, evecs[:, 2]


def pixel_intrinsics(K: np.ndarray) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of an OpenCV K with the principal point in pixel-area coordinates (the kernels'):
    cx + 0.5, cy + 0.5 (module docstring)."""
    K = np.asarray(K, dtype=np.float64)
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2] + 0.5), float(K[1, 2] + 0.5)


def back_project(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame point of every pixel centre at its depth, (H, W, 3) float64 (missing depth: z = 0);
    K is OpenCV's (pixel (u, v) has its centre at (u, v))."""
    depth = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0)
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)
