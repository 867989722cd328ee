"""The unary kernel against float64 references (trimesh ray casting): the full image, exact and capped, and
the capped kernel's own ray lattice."""

import dataclasses
import functools

import numpy as np
import pytest
import trimesh
import warp as wp
from reference import raycast_pixels_reference, raycast_reference

from wbp.assets import TOOLS, tool_urdf
from wbp.geometry import bounding_box, bounding_sphere, matrix_to_pq, pixel_intrinsics, pq_to_matrix
from wbp.io import load_object
from wbp.kernels.unary import ray_strides
from wbp.model import axis_angle_matrix
from wbp.types import Config
from wbp.unary import compute_unary, launch_unary


def random_primitive(rng: np.random.Generator) -> trimesh.Trimesh:
    """A closed box, cylinder or capsule of 3-10 cm, randomly shaped."""
    kind = rng.integers(3)
    if kind == 0:
        return trimesh.creation.box(extents=rng.uniform(0.03, 0.10, size=3))
    radius = rng.uniform(0.015, 0.04)
    height = rng.uniform(0.03, 0.10)
    if kind == 1:
        return trimesh.creation.cylinder(radius=radius, height=height, sections=16)
    return trimesh.creation.capsule(height=max(height - 2 * radius, 0.005), radius=radius, count=[10, 10])


def warp_mesh(mesh: trimesh.Trimesh, device: str) -> wp.Mesh:
    """The Warp mesh (BVH) of a trimesh mesh."""
    return wp.Mesh(
        points=wp.array(mesh.vertices.astype(np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(mesh.faces.astype(np.int32).ravel(), dtype=int, device=device),
    )


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix drawn uniformly from SO(3)."""
    q = rng.normal(size=4)
    return trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))[:3, :3]


def pose_ahead(rng: np.random.Generator, K: np.ndarray, width: int, height: int, z_range) -> np.ndarray:
    """A random camera-from-part pose projecting into the middle half of the image, z in z_range."""
    z = rng.uniform(*z_range)
    u = rng.uniform(0.25, 0.75) * width
    v = rng.uniform(0.25, 0.75) * height
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]
    return pose


def perturb(rng: np.random.Generator, pose: np.ndarray, sigma_t: float, sigma_r: float) -> np.ndarray:
    """The pose moved by Gaussian translation noise sigma_t [m] and rotation noise sigma_r [rad]."""
    out = pose.copy()
    w = rng.normal(size=3) * sigma_r
    out[:3, :3] = pose[:3, :3] @ axis_angle_matrix(w, np.linalg.norm(w))
    out[:3, 3] += rng.normal(size=3) * sigma_t
    return out


def box_blur(image: np.ndarray, radius: int) -> np.ndarray:
    """Mean over the (2 radius + 1)^2 window of every pixel (edge-padded), a cheap smoothing filter."""
    size = 2 * radius + 1
    out = np.pad(image, radius, mode="edge")
    for axis in (0, 1):
        c = np.cumsum(np.insert(out, 0, 0.0, axis=axis), axis=axis)
        out = (
            np.take(c, range(size, c.shape[axis]), axis=axis)
            - np.take(c, range(c.shape[axis] - size), axis=axis)
        ) / size
    return out


def observation(rng, meshes, poses, K, width, height, smooth=False):
    """Depth (rendered at slightly moved poses, mm noise, 10% missing) and soft heatmaps of those poses.

    Heatmaps have i.i.d. per-pixel values (the hardest case for a subsampled unary) or, with ``smooth``,
    blurred masks with a smooth random gain, as a segmentation network produces.
    """
    moved = [perturb(rng, p, 0.003, 0.03) for p in poses]
    depth, label = raycast_reference(meshes, moved, K, width, height)
    hit = depth > 0
    depth = np.where(hit, depth + rng.normal(scale=0.002, size=depth.shape), 0.0)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    heat = np.empty((len(meshes), height, width), dtype=np.float32)
    for s in range(len(meshes)):
        on = label == s
        if smooth:
            gain = box_blur(rng.uniform(0.4, 1.0, on.shape), 6)
            heat[s] = np.clip(box_blur(on * gain, 2) + 0.05 * box_blur(rng.random(on.shape), 6), 0.0, 1.0)
        else:
            heat[s] = np.where(on, rng.uniform(0.3, 1.0, on.shape), rng.uniform(0.0, 0.35, on.shape) ** 2)
    return depth.astype(np.float32), heat


def reference_unary(meshes, poses, heatmaps, depth, K, config):
    """Float64 unary from full-resolution renders: (log_unary (n_parts, n), stats (n_parts, n, 4))."""
    n_parts, n = poses.shape[:2]
    height, width = depth.shape
    z_obs = depth.astype(np.float64)
    stats = np.zeros((n_parts, n, 4))
    log_unary = np.zeros((n_parts, n))
    for s in range(n_parts):
        heat = heatmaps[s].astype(np.float64)
        heat_total = heat.sum()
        for i in range(n):
            z_render, label = raycast_reference([meshes[s]], [poses[s, i]], K, width, height)
            mask = label == 0
            if config.use_depth and config.occlusion_margin > 0:  # observed surface in front: hidden
                mask &= ~((z_obs > 0) & (z_obs < z_render - config.occlusion_margin))
            both = mask & (heatmaps[s] > np.float32(config.heat_threshold)) & (depth > 0)
            area, inter = mask.sum(), heat[mask].sum()
            err = np.abs(z_render - z_obs)[both].sum() if config.use_depth else 0.0
            overlap = both.sum() if config.use_depth else 0.0
            stats[s, i] = area, inter, err, overlap
            eps = config.iou_eps if heat_total < config.iou_eps else 0.0
            union = area + heat_total - inter + eps
            iou = (inter + eps) / union if union > 0 else 0.0
            log_unary[s, i] = config.rgb_weight * np.log(max(iou, config.iou_floor))
            if config.use_depth:
                mean_err = err / overlap if overlap > 0 else config.depth_max_error
                log_unary[s, i] -= config.depth_weight * mean_err / config.depth_sigma
    return log_unary, stats


def iou_of(stats: np.ndarray, heatmaps: np.ndarray) -> np.ndarray:
    """Soft IoU of each particle from its (|M|, |M∩Z|, ...) sums and the heatmap totals."""
    total = heatmaps.reshape(len(heatmaps), -1).sum(axis=1, dtype=np.float64)[:, None]
    union = stats[..., 0] + total - stats[..., 1]
    return np.where(union > 0, stats[..., 1] / np.where(union > 0, union, 1.0), 0.0)


def intrinsics(width: int, height: int, f: float) -> np.ndarray:
    """Pinhole K with focal length f [px] and a principal point slightly off the image centre."""
    return np.array([[f, 0.0, width / 2 + 0.37], [0.0, f * 1.02, height / 2 - 0.21], [0.0, 0.0, 1.0]])


# The kernel's padding of bounding spheres and boxes and its near plane (kernels/unary.py).
PAD_REL, PAD_ABS, NEAR = 1.0e-4, 1.0e-6, 1.0e-3
BOUNDARY_TOL = 1.0e-3
"""A float that the kernel rounds to a pixel or stride within this of an integer may round differently in
float32: such poses are redrawn (``capped_lattice``'s ``ambiguous``)."""


def near_integer(x: float, lo: float = -np.inf, hi: float = np.inf) -> bool:
    """Whether x lies within BOUNDARY_TOL of an integer in (lo, hi) (float32 may round it either way)."""
    n = np.round(x)
    return bool(lo < n < hi and abs(x - n) < BOUNDARY_TOL)


def capped_lattice(mesh: trimesh.Trimesh, pose: np.ndarray, K: np.ndarray, width: int, height: int, S: int):
    """The cells the capped unary kernel casts for one particle, recomputed in float64 from the documented
    rule (kernels/unary.py, "Pixel box" and "Ray cap"): the padded sphere and corner pixel boxes, the
    box's image area A and k = ceil(sqrt(A) / S), the strides (kx, ky) and one ray per cell through the
    centre pixel of the part of the cell inside the box.

    Returns:
        dict with u, v (ray pixels), w (cell weights, pixels), kx, ky, area (A, 0 when uncapped), box
        (u0, v0, box_w, box_h) and ambiguous (a rounding that float32 may take the other way).
    """
    points = np.asarray(
        mesh.vertices, dtype=np.float32
    )  # compute_unary bounds the Warp mesh's float32 points
    centre, radius = bounding_sphere(points)
    lo, hi = bounding_box(points).astype(np.float32).astype(np.float64)
    centre = centre.astype(np.float32).astype(np.float64)
    radius = float(np.float32(radius)) * (1.0 + PAD_REL) + PAD_ABS
    pad = PAD_REL * 0.5 * np.linalg.norm(hi - lo) + PAD_ABS
    lo, hi = lo - pad, hi + pad
    fx, fy, cx, cy = pixel_intrinsics(K)
    R, t = pose[:3, :3], pose[:3, 3]
    ambiguous = False

    def clip_box(umin, umax, vmin, vmax):
        nonlocal ambiguous
        umin, umax = np.clip([umin, umax], -1.0, width + 1.0)
        vmin, vmax = np.clip([vmin, vmax], -1.0, height + 1.0)
        for x, n in ((umin, width), (umax, width), (vmin, height), (vmax, height)):
            ambiguous |= near_integer(x, 0, n)
        return (
            max(int(np.floor(umin)), 0),
            max(int(np.floor(vmin)), 0),
            min(int(np.ceil(umax)), width),
            min(int(np.ceil(vmax)), height),
        )

    x, y, z = R @ centre + t
    if z + radius <= NEAR:
        ball = (0, 0, 0, 0)
    elif z - radius <= NEAR:
        ball = (0, 0, width, height)
    else:
        d2 = z * z - radius * radius
        sx, sy = np.sqrt(x * x + d2), np.sqrt(y * y + d2)
        ball = clip_box(
            fx * (x * z - radius * sx) / d2 + cx,
            fx * (x * z + radius * sx) / d2 + cx,
            fy * (y * z - radius * sy) / d2 + cy,
            fy * (y * z + radius * sy) / d2 + cy,
        )
    bits = np.array([[(c >> j) & 1 for j in range(3)] for c in range(8)], dtype=bool)
    corners = np.where(bits, hi, lo) @ R.T + t
    if corners[:, 2].min() <= NEAR:
        box = (0, 0, width, height)
    else:
        uv = corners[:, :2] / corners[:, 2:]
        box = clip_box(
            fx * uv[:, 0].min() + cx,
            fx * uv[:, 0].max() + cx,
            fy * uv[:, 1].min() + cy,
            fy * uv[:, 1].max() + cy,
        )
    u0, v0 = max(ball[0], box[0]), max(ball[1], box[1])
    box_w = max(min(ball[2], box[2]) - u0, 0)
    box_h = max(min(ball[3], box[3]) - v0, 0)

    area, kx, ky = 0.0, 1, 1
    if S > 0 and (box_w > S or box_h > S):
        c = R @ (0.5 * (lo + hi)) + t
        h = 0.5 * (hi - lo)
        view = c / np.linalg.norm(c)
        shadow = 4.0 * (h[1] * h[2] * abs(R[:, 0] @ view) + h[0] * h[2] * abs(R[:, 1] @ view))
        shadow += 4.0 * h[0] * h[1] * abs(R[:, 2] @ view)
        area = fx * fy * shadow * np.linalg.norm(c) / c[2] ** 3

        def ceil_of(x):
            nonlocal ambiguous
            ambiguous |= near_integer(x)
            return int(np.ceil(x))

        def stride(extent, n):
            return max(1, -(-extent // n))

        k = max(ceil_of(min(np.sqrt(area / S**2), max(box_w, box_h))), 1)
        kx, ky = min(k, stride(box_w, S)), min(k, stride(box_h, S))
        if kx < ky:
            ky = max(ky, ceil_of(min(area / (S**2 * kx), box_h)))
        elif ky < kx:
            kx = max(kx, ceil_of(min(area / (S**2 * ky), box_w)))
        kx, ky = max(kx, stride(box_w, 4 * S)), max(ky, stride(box_h, 4 * S))
    us = u0 + kx * np.arange(-(-box_w // kx))
    vs = v0 + ky * np.arange(-(-box_h // ky))
    cell_w = np.minimum(kx, u0 + box_w - us)
    cell_h = np.minimum(ky, v0 + box_h - vs)
    u, v = np.meshgrid(us + cell_w // 2, vs + cell_h // 2)
    w = np.outer(cell_h, cell_w)
    return dict(
        u=u.ravel(), v=v.ravel(), w=w.ravel(), kx=kx, ky=ky, area=area, box=(u0, v0, box_w, box_h),
        ambiguous=ambiguous,
    )  # fmt: skip


def capped_reference(meshes, poses, heatmaps, depth, K, config):
    """Float64 unary of the capped kernel: the sums over ``capped_lattice``'s cells, each ray cast with
    trimesh, weighted by its cell's pixels. Returns (log_unary (n_parts, n), stats (n_parts, n, 4), lattices
    (n_parts, n) of ``capped_lattice`` dicts with ``hit`` (the rays that hit the part) added)."""
    n_parts, n = poses.shape[:2]
    height, width = depth.shape
    stats = np.zeros((n_parts, n, 4))
    lattices = np.empty((n_parts, n), dtype=object)
    threshold = np.float32(config.heat_threshold)
    for s in range(n_parts):
        for i in range(n):
            cells = capped_lattice(meshes[s], poses[s, i], K, width, height, config.max_rays)
            u, v, w = cells["u"], cells["v"], cells["w"]
            z = raycast_pixels_reference(meshes[s], poses[s, i], K, u, v)
            z_obs = depth[v, u].astype(np.float64)
            hit = z > 0
            if config.use_depth and config.occlusion_margin > 0:
                hit &= ~((z_obs > 0) & (z_obs < z - config.occlusion_margin))
            heat = heatmaps[s][v, u]
            both = hit & (heat > threshold) & (z_obs > 0) if config.use_depth else np.zeros_like(hit)
            stats[s, i] = (
                w[hit].sum(),
                (w * heat.astype(np.float64))[hit].sum(),
                (w * np.abs(z - z_obs))[both].sum(),
                w[both].sum(),
            )
            lattices[s, i] = cells | dict(hit=hit)
    heat_total = heatmaps.reshape(n_parts, -1).sum(axis=1, dtype=np.float64)
    return log_unary_of(stats, heat_total, config), stats, lattices


def log_unary_of(stats: np.ndarray, heat_total: np.ndarray, config: Config) -> np.ndarray:
    """The log unary (n_parts, n) of per-particle sums (n_parts, n, 4) and heatmap totals (n_parts,), float64
    (kernels/unary.py's formula)."""
    area, inter, err, overlap = np.moveaxis(stats, -1, 0)
    eps = np.where(heat_total < config.iou_eps, config.iou_eps, 0.0)[:, None]
    union = area + heat_total[:, None] - inter + eps
    iou = np.where(union > 0, (inter + eps) / np.where(union > 0, union, 1.0), 0.0)
    log_unary = config.rgb_weight * np.log(np.maximum(iou, config.iou_floor))
    if config.use_depth:
        mean_err = np.where(overlap > 0, err / np.where(overlap > 0, overlap, 1.0), config.depth_max_error)
        log_unary -= config.depth_weight * mean_err / config.depth_sigma
    return log_unary


@pytest.mark.parametrize(("max_rays", "use_depth"), [(0, True), (200, True), (0, False)])
def test_exact_matches_reference(device, rng, max_rays, use_depth):
    """Uncapped (S = 0, or S >= the box) sums and log unary match the full-image float64 reference."""
    width, height = 96, 72
    K = intrinsics(width, height, 110.0)
    meshes = [random_primitive(rng) for _ in range(3)]
    truth = [pose_ahead(rng, K, width, height, (0.3, 0.8)) for _ in meshes]
    depth, heat = observation(rng, meshes, truth, K, width, height)
    poses = np.stack([[truth[s]] + [perturb(rng, truth[s], 0.01, 0.2) for _ in range(3)] for s in range(3)])
    # Occlusion off: on smooth surfaces its depth comparison can flip a pixel between float32 and float64
    # (test_occlusion_and_smoothing_match_reference checks it against a sharp occluder).
    config = Config(
        max_rays=max_rays, use_depth=use_depth, rgb_weight=0.7, depth_weight=1.3, occlusion_margin=0
    )
    log_unary, stats = compute_unary([warp_mesh(m, device) for m in meshes], poses, heat, depth, K, config)
    ref_log, ref_stats = reference_unary(meshes, poses, heat, depth, K, config)
    assert ref_stats[..., 0].min() > 10 and (not use_depth or ref_stats[..., 3].sum() > 50)
    assert_sums_match(stats, ref_stats, log_unary, ref_log)


def assert_sums_match(stats, ref_stats, log_unary, ref_log):
    """Per-particle sums and log unary equal the reference, except that at most one particle may differ by
    one grazing ray (a ray through a triangle edge that Warp and trimesh decide differently): |M| by 1 px."""
    close = np.isclose(stats, ref_stats, rtol=1e-4, atol=1e-6).all(axis=-1)
    close &= np.isclose(log_unary, ref_log, rtol=1e-4, atol=1e-5)
    bad = np.argwhere(~close)
    assert len(bad) <= 1, f"{len(bad)} particles differ: {bad.tolist()}"
    for s, i in bad:
        assert abs(stats[s, i, 0] - ref_stats[s, i, 0]) <= 1.0, (stats[s, i], ref_stats[s, i])
        assert abs(stats[s, i, 1] - ref_stats[s, i, 1]) <= 1.0, (stats[s, i], ref_stats[s, i])


def test_capped_iou_close_to_exact(device, rng):
    """With S = 32, IoU stays within 0.02 of the exact reference, also for parts close to the camera; |M|
    within 10 % + 40 px (the lattice of cell-centre rays misses or adds a few cells along the silhouette: a
    part of ~100 px in a box just over 32 px, cells of 2 x 2 px, was 25 % off; 41 seeds measured, the worst
    at 0.82 of a 5 % + 40 px bound)."""
    width, height = 320, 240
    K = intrinsics(width, height, 280.0)
    meshes = [random_primitive(rng) for _ in range(2)]
    truth = [pose_ahead(rng, K, width, height, (0.15, 0.6)) for _ in meshes]
    depth, heat = observation(rng, meshes, truth, K, width, height, smooth=True)
    near = [pose_ahead(rng, K, width, height, (0.1, 0.16)) for _ in meshes]
    poses = np.stack([[truth[s], perturb(rng, truth[s], 0.005, 0.1), near[s]] for s in range(2)])
    config = Config(max_rays=32)
    log_unary, stats = compute_unary([warp_mesh(m, device) for m in meshes], poses, heat, depth, K, config)
    _, ref_stats = reference_unary(meshes, poses, heat, depth, K, config)
    # The near poses cover far more than 32 x 32 pixels, so the cap is really in force.
    assert ref_stats[:, 2, 0].min() > 32 * 32 and ref_stats[:, 2, 0].max() > 4 * 32 * 32
    np.testing.assert_allclose(iou_of(stats, heat), iou_of(ref_stats, heat), atol=0.02)
    np.testing.assert_allclose(stats[..., 0], ref_stats[..., 0], rtol=0.1, atol=40)
    wide = ref_stats[..., 3] > 1000  # mean depth errors over many pixels
    ref_mean = ref_stats[..., 2][wide] / ref_stats[..., 3][wide]
    np.testing.assert_allclose(stats[..., 2][wide] / stats[..., 3][wide], ref_mean, rtol=0.3, atol=2e-3)


def float32_poses(poses: np.ndarray) -> np.ndarray:
    """The 4x4 poses after the round trip through float32 pose vectors (what the kernel reads)."""
    return pq_to_matrix(matrix_to_pq(poses).astype(np.float32).astype(np.float64))


@pytest.mark.parametrize("use_depth", [True, False])
def test_capped_matches_lattice_reference(device, rng, use_depth):
    """S = 12: the capped sums (|M|, |M∩Z|, depth error, overlap) and log unary equal a float64 reference
    casting the documented lattice (one ray per cell through the centre pixel of the cell's part inside the
    box, weighted by its pixels), for primitives and the clamp bar, near ones included; at most one particle
    may differ, by one grazing ray (one cell of |M| and |M∩Z|). That lattice keeps the cap: the cells tile
    the box, at most (4 S)² of them, and the rays on the projected box, A / (kx ky) (A clipped to the pixel
    box), are at most S² and, where the scan stride does not set them, at least min(A, S²) / 4."""
    width, height, S, n = 160, 120, 12, 6
    K = intrinsics(width, height, 150.0)
    meshes = [random_primitive(rng), random_primitive(rng), dict(tool_part_meshes())["clamp_bar"]]
    z_far = [(0.25, 0.5), (0.25, 0.5), (0.35, 0.6)]

    def unambiguous(s, draw):
        """A pose from draw() (float32-rounded) whose box and strides are clear of float32 rounding."""
        pose = float32_poses(draw())
        while capped_lattice(meshes[s], pose, K, width, height, S)["ambiguous"]:
            pose = float32_poses(draw())
        return pose

    ahead = functools.partial(pose_ahead, rng, K, width, height)
    truth = [unambiguous(s, functools.partial(ahead, z_far[s])) for s in range(len(meshes))]
    depth, heat = observation(rng, meshes, truth, K, width, height)
    # Per part: the truth, two perturbations and three nearer poses (boxes of up to the whole image).
    poses = np.stack(
        [
            [truth[s]]
            + [unambiguous(s, functools.partial(perturb, rng, truth[s], 0.005, 0.1)) for _ in range(2)]
            + [
                unambiguous(s, functools.partial(ahead, (0.4 * z_far[s][0], z_far[s][0])))
                for _ in range(n - 3)
            ]
            for s in range(len(meshes))
        ]
    )
    config = Config(max_rays=S, use_depth=use_depth, occlusion_margin=0.0, rgb_weight=0.7, depth_weight=1.3)
    log_unary, stats = compute_unary([warp_mesh(m, device) for m in meshes], poses, heat, depth, K, config)
    ref_log, ref_stats, lattices = capped_reference(meshes, poses, heat, depth, K, config)

    capped = 0
    for cells in lattices.ravel():
        kx, ky, area, (_, _, box_w, box_h) = cells["kx"], cells["ky"], cells["area"], cells["box"]
        assert cells["w"].sum() == box_w * box_h and len(cells["w"]) <= (4 * S) ** 2
        if area == 0.0:  # uncapped: every pixel of a box within S x S
            assert kx == ky == 1 and max(box_w, box_h) <= S
            continue
        capped += kx * ky > 1
        covered = min(area, box_w * box_h)  # A can exceed a box cut by the image or the sphere's box
        assert covered / (kx * ky) <= S**2, (area, box_w, box_h, kx, ky)
        if (kx, ky) != (-(-box_w // (4 * S)), -(-box_h // (4 * S))):
            assert covered / (kx * ky) >= min(covered, S**2) / 4, (area, box_w, box_h, kx, ky)
    assert capped >= lattices.size // 2  # the cap is in force (kx ky > 1) on at least half the particles
    assert ref_stats[..., 0].min() > 0 and (not use_depth or (ref_stats[..., 3] > 0).sum() >= 3)

    weight = np.array([[c["kx"] * c["ky"] for c in row] for row in lattices])
    close = np.isclose(stats, ref_stats, rtol=1e-4, atol=1e-5).all(axis=-1)
    close &= np.isclose(log_unary, ref_log, rtol=1e-4, atol=1e-5)
    bad = np.argwhere(~close)
    assert len(bad) <= 1, f"{len(bad)} particles differ: {bad.tolist()}"
    for s, i in bad:
        assert np.all(np.abs(stats[s, i, :2] - ref_stats[s, i, :2]) <= weight[s, i]), (
            stats[s, i],
            ref_stats[s, i],
        )


def test_no_rays_empty_heat_missing_depth(device, rng):
    """Behind the camera / outside the image: zero sums, floored IoU, max depth error; empty heatmap and
    missing depth give IoU 0 and no overlap while the mask still matches the reference."""
    width, height = 64, 48
    K = intrinsics(width, height, 80.0)
    meshes = [random_primitive(rng) for _ in range(2)]
    seen = pose_ahead(rng, K, width, height, (0.3, 0.5))
    behind, outside, straddle = seen.copy(), seen.copy(), seen.copy()
    behind[:3, 3] = [0.0, 0.0, -0.4]
    outside[:3, 3] = [2.0, 0.1, 0.5]
    straddle[:3, 3] = [0.0, 0.0, 0.01]  # sphere crosses z = 0 (camera inside the part: back faces hit)
    poses = np.stack([[seen, behind, outside, straddle]] * 2)
    depth, heat = observation(rng, meshes, [seen, seen], K, width, height)
    heat[1] = 0.0  # part 1: nothing detected
    depth[:] = 0.0  # no depth anywhere
    config = Config(max_rays=0, iou_floor=1e-3, depth_max_error=0.04, depth_sigma=0.02)
    log_unary, stats = compute_unary([warp_mesh(m, device) for m in meshes], poses, heat, depth, K, config)
    ref_log, ref_stats = reference_unary(meshes, poses, heat, depth, K, config)
    floor_log = np.log(1e-3) - 0.04 / 0.02
    np.testing.assert_array_equal(stats[:, 1:3], 0.0)
    np.testing.assert_allclose(log_unary[:, 1:3], floor_log, rtol=1e-6)
    assert ref_stats[:, 0, 0].min() > 10
    np.testing.assert_array_equal(stats[..., 2:], 0.0)
    np.testing.assert_allclose(stats, ref_stats, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(log_unary[1], floor_log, rtol=1e-6)
    np.testing.assert_allclose(log_unary, ref_log, rtol=1e-4)


def test_occlusion_and_smoothing_match_reference(device, rng):
    """With an occluder in the observed depth, occlusion_margin and iou_eps match the float64 reference; a
    particle hidden behind the occluder scores IoU (0 + eps) / (0 + eps) = 1 for an undetected part (empty
    heatmap) and the floor for a detected one."""
    width, height = 80, 60
    K = intrinsics(width, height, 90.0)
    meshes = [random_primitive(rng) for _ in range(2)]
    truth = [pose_ahead(rng, K, width, height, (0.5, 0.7)) for _ in meshes]
    depth, heat = observation(rng, meshes, truth, K, width, height)
    heat[1] = 0.0  # part 1: nothing detected (hidden, say)
    wall = np.zeros_like(depth)
    wall[:, : width // 2] = 0.3  # a surface 0.3 m away over the left half hides what lies behind it
    depth = np.where(wall > 0, wall, depth).astype(np.float32)
    hidden = truth[1].copy()
    hidden[:3, 3] = np.linalg.inv(K) @ np.array([width / 4, height / 2, 1.0]) * 0.8
    poses = np.stack([[truth[0], perturb(rng, truth[0], 0.01, 0.2), hidden], [truth[1], hidden, hidden]])
    config = Config(max_rays=0, occlusion_margin=0.02, iou_eps=3.0, rgb_weight=0.7, depth_weight=1.3)
    log_unary, stats = compute_unary([warp_mesh(m, device) for m in meshes], poses, heat, depth, K, config)
    ref_log, ref_stats = reference_unary(meshes, poses, heat, depth, K, config)
    no_occlusion = dataclasses.replace(config, occlusion_margin=0.0)
    plain, _ = reference_unary(meshes, poses, heat, depth, K, no_occlusion)
    np.testing.assert_allclose(stats, ref_stats, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(log_unary, ref_log, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(stats[1, 1:, 0], 0.0)  # entirely behind the wall: nothing visible
    expected = -1.3 * config.depth_max_error / config.depth_sigma  # log IoU = log 1, max depth error
    np.testing.assert_allclose(log_unary[1, 1:], expected, rtol=1e-6)
    # Part 0 has heat: eps does not apply, and hiding it scores the floor.
    assert stats[0, 2, 0] == 0.0
    np.testing.assert_allclose(log_unary[0, 2], 0.7 * np.log(config.iou_floor) + expected, rtol=1e-6)
    assert np.all(plain[1, 1:] < expected - 1.0)  # without occlusion the same particles score far lower


def small_problem(rng, device, n, z_range):
    """Two random primitives in a 96x72 view at depths z_range, their observation and n particles each near
    the truth: (K, Warp meshes, depth, heat, poses (2, n, 4, 4))."""
    width, height = 96, 72
    K = intrinsics(width, height, 110.0)
    meshes = [random_primitive(rng) for _ in range(2)]
    truth = [pose_ahead(rng, K, width, height, z_range) for _ in meshes]
    depth, heat = observation(rng, meshes, truth, K, width, height)
    poses = np.stack([[perturb(rng, t, 0.01, 0.2) for _ in range(n)] for t in truth])
    return K, [warp_mesh(m, device) for m in meshes], depth, heat, poses


def test_block_dim_invariant_and_deterministic(device, rng):
    """Any lane count gives the same sums (up to float32 summation order); a relaunch is bitwise equal."""
    K, wmeshes, depth, heat, poses = small_problem(rng, device, 5, (0.3, 0.6))
    config = Config(max_rays=16)
    saved = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True  # lets CPU run several lanes per block
    try:
        runs = {b: compute_unary(wmeshes, poses, heat, depth, K, config, block_dim=b) for b in (1, 4, 32)}
        again = compute_unary(wmeshes, poses, heat, depth, K, config, block_dim=32)
    finally:
        wp.config.enable_cpu_blocks = saved
    for b in (4, 32):
        np.testing.assert_array_equal(runs[b][1][..., [0, 3]], runs[1][1][..., [0, 3]])
        np.testing.assert_allclose(runs[b][1], runs[1][1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(runs[b][0], runs[1][0], rtol=1e-5)
    np.testing.assert_array_equal(again[0], runs[32][0])
    np.testing.assert_array_equal(again[1], runs[32][1])
    assert runs[1][1][..., 0].min() > 0


@pytest.mark.parametrize("jitter", [False, True])
def test_cpu_threads_match_one_launch(rng, jitter):
    """On the CPU a launch split over 1, 2 or 3 host threads (particle slices) gives bitwise the sums and
    log unary of one launch, jittered cells included (each slice hashes its global particle index)."""
    K, wmeshes, depth, heat, poses = small_problem(rng, "cpu", 100, (0.2, 0.4))
    config = Config(max_rays=8, ray_jitter=jitter)
    runs = [compute_unary(wmeshes, poses, heat, depth, K, config, seed=7, threads=t) for t in (1, 2, 3)]
    for log_unary, stats in runs[1:]:
        np.testing.assert_array_equal(log_unary, runs[0][0])
        np.testing.assert_array_equal(stats, runs[0][1])
    assert np.mean(runs[0][1][..., 0] > 0) > 0.8  # the particles see their parts (a thin one may slip cells)


def test_bounding_sphere_and_box_contain_points(rng):
    """bounding_sphere's radius reaches the farthest point from its centre (the box centre); bounding_box
    is the (min, max) corner pair of the points."""
    points = rng.normal(size=(200, 3)) * [0.01, 0.05, 0.02] + 0.3
    centre, radius = bounding_sphere(points)
    np.testing.assert_allclose(centre, 0.5 * (points.min(0) + points.max(0)))
    np.testing.assert_allclose(radius, np.linalg.norm(points - centre, axis=1).max())
    np.testing.assert_array_equal(bounding_box(points), np.stack([points.min(0), points.max(0)]))


@functools.cache
def tool_part_meshes() -> tuple[tuple[str, trimesh.Trimesh], ...]:
    """(name, mesh) of every part of every shipped tool, loaded once per test session."""
    return tuple((p.name, p.mesh) for tool in TOOLS for p in load_object(tool_urdf(tool)).parts)


def projected_extent(mesh: trimesh.Trimesh, pose: np.ndarray, K: np.ndarray) -> float:
    """Largest side [px] of the image box of the mesh's vertices at pose (all in front of the camera)."""
    p = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
    uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]]
    return float((uv.max(0) - uv.min(0)).max())


def test_capped_clamp_bar_iou_close_to_exact(device, rng):
    """On the 30 cm x 6 mm clamp bar (the case a sphere-sized box gets wrong) at random poses 0.4-0.8 m
    ahead, 320x240, S = 32: over four bars and five particles each, the IoU is a mean 0.01 from the exact
    reference and |M| a mean 3 % (no particle 0.1 off in IoU, 15 % in |M|).

    The cap casts one ray per cell centre, so a bar lying diagonally is sampled on a lattice whose phase
    against the bar's edges sets the error: mostly < 0.005 in IoU, now and then 0.02-0.04, and up to 7 % in
    |M| (measured over 50 draws of a single-bar version), hence the bounds on the mean over many particles
    (at most 0.002 and 0.5 % over 13 draws of this test)."""
    bar = dict(tool_part_meshes())["clamp_bar"]
    width, height, max_rays = 320, 240, 32
    K = intrinsics(width, height, 300.0)  # the 640x480, f = 600 px camera at half resolution
    config = Config(max_rays=max_rays, use_depth=False)
    depth = np.zeros((height, width), np.float32)
    iou_err, area_err = [], []
    for _ in range(4):
        # A capped case: the bar not seen end-on, and over 300 pixels (edge-on it can cover fewer).
        truth = pose_ahead(rng, K, width, height, (0.4, 0.8))
        _, label = raycast_reference([bar], [truth], K, width, height)
        while projected_extent(bar, truth, K) < 3 * max_rays or (label == 0).sum() <= 300:
            truth = pose_ahead(rng, K, width, height, (0.4, 0.8))
            _, label = raycast_reference([bar], [truth], K, width, height)
        # A mask-like heatmap (IoU ~ 0.7 at the truth) makes IoU errors follow the |M| error closely.
        gain = box_blur(rng.uniform(0.6, 1.0, label.shape), 6)
        heat = np.clip(box_blur((label == 0) * gain, 1), 0.0, 1.0).astype(np.float32)[None]
        poses = np.stack(
            [
                [truth]
                + [perturb(rng, truth, 0.002, 0.03) for _ in range(2)]
                + [perturb(rng, truth, 0.005, 0.1)]
                + [pose_ahead(rng, K, width, height, (0.4, 0.8))]
            ]
        )
        _, stats = compute_unary([warp_mesh(bar, device)], poses, heat, depth, K, config)
        _, ref_stats = reference_unary([bar], poses, heat, depth, K, config)
        assert ref_stats[0, 0, 0] > 300 and iou_of(ref_stats, heat)[0, 0] > 0.4
        iou_err.append(np.abs(iou_of(stats, heat) - iou_of(ref_stats, heat)).ravel())
        seen = ref_stats[..., 0] > 0
        assert (stats[..., 0][~seen] == 0).all()
        area_err.append(np.abs(stats[..., 0] / np.where(seen, ref_stats[..., 0], 1.0) - 1.0)[seen])
    iou_err, area_err = np.concatenate(iou_err), np.concatenate(area_err)
    assert iou_err.mean() < 0.01 and iou_err.max() < 0.1, iou_err
    assert area_err.mean() < 0.03 and area_err.max() < 0.15, area_err


def test_jittered_cells_are_unbiased(device, rng):
    """With ``ray_jitter`` the capped |M| and |M∩Z| of the clamp bar, averaged over device seeds, converge to
    the exact sums (within 4 standard errors of the mean over 48 seeds), seed after seed they vary, and the
    centre-pixel cap gives one fixed value; one-pixel cells (S = 0) are the same with and without it."""
    bar = dict(tool_part_meshes())["clamp_bar"]
    width, height, max_rays, n_seeds = 320, 240, 32, 48
    K = intrinsics(width, height, 300.0)
    truth = pose_ahead(rng, K, width, height, (0.3, 0.5))
    while projected_extent(bar, truth, K) < 4 * max_rays:
        truth = pose_ahead(rng, K, width, height, (0.3, 0.5))
    _, label = raycast_reference([bar], [truth], K, width, height)
    heat = np.clip(box_blur((label == 0) * rng.uniform(0.5, 1.0, label.shape), 2), 0.0, 1.0)[None]
    heat = heat.astype(np.float32)
    depth = np.zeros((height, width), np.float32)
    poses = np.stack([[truth, perturb(rng, truth, 0.003, 0.05)]])
    wmesh = [warp_mesh(bar, device)]
    jitter = Config(max_rays=max_rays, use_depth=False, ray_jitter=True)
    _, ref = reference_unary([bar], poses, heat, depth, K, jitter)
    runs = np.stack(
        [compute_unary(wmesh, poses, heat, depth, K, jitter, seed=k)[1][0] for k in range(n_seeds)]
    )
    mean, se = runs.mean(axis=0), runs.std(axis=0, ddof=1) / np.sqrt(n_seeds)
    assert (se[:, :2] > 0).all()  # the draws differ from seed to seed
    np.testing.assert_array_less(np.abs(mean[:, :2] - ref[0, :, :2]), 4.0 * se[:, :2] + 1e-3 * ref[0, :, :2])
    centre = Config(max_rays=max_rays, use_depth=False)
    fixed = [compute_unary(wmesh, poses, heat, depth, K, centre, seed=k)[1] for k in range(3)]
    assert all(np.array_equal(f, fixed[0]) for f in fixed)
    exact = [compute_unary(wmesh, poses, heat, depth, K, dataclasses.replace(c, max_rays=0), seed=5)[1]
             for c in (centre, jitter)]  # fmt: skip
    np.testing.assert_array_equal(exact[0], exact[1])


def test_tight_box_is_conservative(device, rng):
    """Exact mode (S = 0): the tight pixel box and the per-ray box test drop no hit; sums and log unary equal
    those of a whole-image run (no box, no culling) for random poses of all 18 tool parts, near ones (box
    corners behind the near plane) and ones partly outside the image included."""
    parts = tool_part_meshes()
    assert len(parts) == 18
    width, height = 64, 48
    K = intrinsics(width, height, 60.0)
    n = 6
    bits = np.array([[(c >> j) & 1 for j in range(3)] for c in range(8)], dtype=bool)
    boxes = np.stack([bounding_box(m.vertices) for _, m in parts])
    corners = np.where(bits[None], boxes[:, None, 1], boxes[:, None, 0])  # (n_parts, 8, 3)
    poses = np.empty((len(parts), n, 4, 4))
    for s in range(len(parts)):
        for i in range(n):
            rot = random_rotation(rng)
            if i == 0:  # box corners up to 2 cm behind the camera: the sphere rule takes over
                z, u, v = -(corners[s] @ rot[2]).min() - rng.uniform(0.0, 0.02), rng.random(), rng.random()
            elif i == 1:  # on the left or right image border
                z, u, v = rng.uniform(0.2, 0.5), rng.choice([0.0, 1.0]) + rng.uniform(-0.1, 0.1), rng.random()
            else:
                z, u, v = rng.uniform(0.15, 0.8), rng.uniform(-0.2, 1.2), rng.uniform(-0.2, 1.2)
            poses[s, i] = np.eye(4)
            poses[s, i, :3, :3] = rot
            u, v = u * width, v * height
            poses[s, i, :3, 3] = [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]
    corner_z = np.einsum("pij,pcj->pic", poses[:, :, 2, :3], corners) + poses[:, :, 2, 3, None]
    heat = rng.random((len(parts), height, width)).astype(np.float32)
    depth = np.where(rng.random((height, width)) < 0.1, 0.0, rng.uniform(0.1, 0.9, (height, width)))
    meshes = [warp_mesh(m, device) for _, m in parts]
    config = Config(max_rays=0, rgb_weight=0.7, depth_weight=1.3)
    log_unary, stats = compute_unary(meshes, poses, heat, depth, K, config)
    # Whole image: a sphere and a box around the camera make every pixel a candidate and cull no ray.
    huge = np.broadcast_to([[-1e3] * 3, [1e3] * 3], (len(parts), 2, 3))
    everywhere = dict(centers=np.zeros((len(parts), 3)), radii=np.full(len(parts), 1e3), bboxes=huge)
    full_log, full_stats = compute_unary(meshes, poses, heat, depth, K, config, **everywhere)
    seen = full_stats[..., 0] > 0
    assert (corner_z[:, 0].min(axis=-1) <= 0.0).all() and seen[:, 0].sum() >= len(parts) // 2
    assert seen.sum() > len(parts) * n // 2
    np.testing.assert_array_equal(stats[..., [0, 3]], full_stats[..., [0, 3]])
    np.testing.assert_allclose(stats, full_stats, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(log_unary, full_log, rtol=1e-4)


def test_launch_rejects_mismatched_shapes(device):
    """launch_unary refuses outputs or per-part inputs whose shapes disagree with the poses."""
    mesh = warp_mesh(trimesh.creation.box(extents=[0.05, 0.05, 0.05]), device)
    one = dict(
        mesh_ids=wp.array([mesh.id], dtype=wp.uint64, device=device),
        part_center=wp.zeros(1, dtype=wp.vec3, device=device),
        part_radius=wp.full(1, 0.05, dtype=float, device=device),
        part_bbox=wp.array(np.full((1, 2, 3), [[-0.03], [0.03]], np.float32), dtype=wp.vec3, device=device),
        poses=wp.zeros((1, 3), dtype=wp.transform, device=device),
        heatmaps=wp.zeros((1, 8, 10), dtype=float, device=device),
        heat_total=wp.zeros(1, dtype=float, device=device),
        depth=wp.zeros((8, 10), dtype=float, device=device),
        seed=wp.zeros(1, dtype=int, device=device),
        fx=10.0,
        fy=10.0,
        cx=5.0,
        cy=4.0,
        config=Config(),
        log_unary_out=wp.zeros((1, 3), dtype=float, device=device),
        stats_out=wp.zeros((1, 3), dtype=wp.vec4, device=device),
    )
    bad = [
        ("part_bbox", wp.zeros((1, 3), dtype=wp.vec3, device=device)),
        ("part_bbox", wp.zeros((2, 2), dtype=wp.vec3, device=device)),
        ("log_unary_out", wp.zeros((1, 2), dtype=float, device=device)),
        ("heatmaps", wp.zeros((2, 8, 10), dtype=float, device=device)),
        ("depth", wp.zeros((8, 9), dtype=float, device=device)),
        ("seed", wp.zeros(2, dtype=int, device=device)),
    ]
    for name, value in bad:
        with pytest.raises(ValueError):
            launch_unary(**(one | {name: value}), device=device)


@wp.kernel
def _ray_strides_of(
    box: wp.array(dtype=wp.vec2i), area: wp.array(dtype=float), max_rays: int, out: wp.array(dtype=wp.vec2i)
):
    i = wp.tid()
    out[i] = ray_strides(box[i][0], box[i][1], area[i], max_rays)


def test_ray_strides_of_a_thin_box_go_to_its_long_side(device):
    """A box thin along x (20 x 600 px, S = 32): its stride along x is cut to 1, so the one along y grows to
    ceil(A / (S^2 kx)) = 12 and the cells keep about S^2 rays; a box thin along y is the transpose (no other
    test has a part thin along the image's x, where a lost branch cast 3x the rays unseen)."""
    boxes = [(20, 600), (600, 20), (40, 900), (900, 40), (300, 250)]
    box = wp.array([wp.vec2i(w, h) for w, h in boxes], dtype=wp.vec2i, device=device)
    area = wp.array([float(w * h) for w, h in boxes], dtype=float, device=device)
    out = wp.zeros(len(boxes), dtype=wp.vec2i, device=device)
    wp.launch(_ray_strides_of, dim=len(boxes), inputs=[box, area, 32], outputs=[out], device=device)
    k = out.numpy()
    assert tuple(k[0]) == (1, 12) and tuple(k[1]) == (12, 1)
    np.testing.assert_array_equal(k[2], k[3][::-1])
    for (w, h), (kx, ky) in zip(boxes, k, strict=True):
        assert kx * ky >= w * h / 32**2


def test_depth_overlap_needs_heat_strictly_above_the_threshold(device):
    """Heat exactly at heat_threshold (a quantised or 0/1 heatmap) is not above it: a box's pixels at heat
    0.5 with threshold 0.5 overlap nowhere and add no depth error; at 0.5 + 1 ulp every hit pixel with depth
    overlaps (random heat never lands on the threshold)."""
    width, height = 40, 30
    K = np.array([[60.0, 0.0, 20.0], [0.0, 60.0, 15.0], [0.0, 0.0, 1.0]])
    mesh = warp_mesh(trimesh.creation.box(extents=(0.08, 0.08, 0.08)), device)
    pose = np.eye(4)
    pose[2, 3] = 0.5
    depth = np.full((height, width), 0.45, dtype=np.float32)
    cfg = Config(max_rays=0, heat_threshold=0.5, occlusion_margin=0.0, depth_max_error=0.04)
    heat = np.full((1, height, width), 0.5, dtype=np.float32)
    _, st = compute_unary([mesh], pose[None, None], heat, depth, K, cfg, device=device)
    assert st[0, 0, 0] > 50 and st[0, 0, 3] == 0.0 and st[0, 0, 2] == 0.0
    heat[:] = np.nextafter(np.float32(0.5), np.float32(1.0))
    _, st = compute_unary([mesh], pose[None, None], heat, depth, K, cfg, device=device)
    assert st[0, 0, 3] == st[0, 0, 0]
