"""Launch helpers of the NBP unary (render-and-compare per particle); the kernel is in ``wbp.kernels.unary``.

``launch_unary`` is what the solver calls every iteration: device arrays in, preallocated outputs, no
allocation and no host round trip. ``compute_unary`` is a NumPy-in / NumPy-out convenience for tests and
benchmarks that allocates everything itself.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from wbp.geometry import bounding_box, bounding_sphere, matrix_to_pq, pixel_intrinsics
from wbp.kernels.unary import make_unary_kernel
from wbp.parallel import cpu_ranges, cpu_threads, run_parallel
from wbp.types import Config

DEFAULT_BLOCK_DIM_CUDA = 128
"""Lanes per particle on CUDA (S = 32 casts about 1024 rays on the part's box, 8 per lane)."""


CPU_SLICES_PER_THREAD = 4
"""Particle slices per host thread on the CPU: particles differ in cost (rays cast; an unscored object-flip
column casts none), so a thread that finishes its slice early takes the next one."""


def default_block_dim(device: wp.context.Device | str | None) -> int:
    """Block size used when none is given: ``DEFAULT_BLOCK_DIM_CUDA`` on CUDA, 1 on CPU.

    Warp's CPU backend runs one lane per block unless ``wp.config.enable_cpu_blocks`` is set, and one lane
    per particle is also the fastest CPU layout measured (benchmarks/bench_unary.py).
    """
    return DEFAULT_BLOCK_DIM_CUDA if wp.get_device(device).is_cuda else 1


def launch_unary(
    mesh_ids: wp.array,
    part_center: wp.array,
    part_radius: wp.array,
    part_bbox: wp.array,
    poses: wp.array,
    heatmaps: wp.array,
    heat_total: wp.array,
    depth: wp.array,
    seed: wp.array,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    config: Config,
    log_unary_out: wp.array,
    stats_out: wp.array,
    *,
    device: wp.context.Device | str | None = None,
    block_dim: int | None = None,
    threads: int | None = None,
) -> None:
    """Launch the unary of every particle of every part (no allocation).

    On the CPU the particles are split into ``threads`` slices launched from as many host threads at once
    (``wbp.parallel``; the same numbers as one launch); on CUDA it is one launch.

    Args:
        mesh_ids: ``wp.Mesh.id`` of each part's mesh (part frame, metres), shape (n_parts,), uint64.
        part_center: Bounding-sphere centre of each part in its frame [m], shape (n_parts,), vec3.
        part_radius: Bounding-sphere radius of each part [m], shape (n_parts,), float.
        part_bbox: Axis-aligned bounding box of each part in its frame [m], row p = (min, max) corners,
            shape (n_parts, 2), vec3.
        poses: Camera-from-part particle poses, shape (n_parts, n_cap), transform.
        heatmaps: Part heatmaps in [0, 1], shape (n_parts, H, W), float.
        heat_total: Sum |Z| of each heatmap, shape (n_parts,), float.
        depth: Observed depth [m], 0 = missing, shape (H, W), float (read only when ``config.use_depth``).
        seed: Device-side seed, shape (1,), int: with ``config.ray_jitter`` it draws the ray pixel of each
            cell (read on the device, so a captured graph draws fresh pixels when the solver bumps it).
        fx: Focal length along x [px].
        fy: Focal length along y [px].
        cx: Principal point x [px] in pixel-area coordinates (pixel (u, v) has its centre at (u + 0.5,
            v + 0.5): an OpenCV cx + 0.5, ``wbp.geometry.pixel_intrinsics``).
        cy: Principal point y [px], likewise.
        config: Supplies max_rays, heat_threshold, depth_max_error, depth_sigma, rgb_weight, depth_weight,
            iou_floor, iou_eps, occlusion_margin, ray_jitter and use_depth.
        log_unary_out: Log unary of each particle, shape (n_parts, n_cap), float.
        stats_out: Per particle (|M|, |M∩Z|, depth error sum [m px], overlap count) in pixel units, shape
            (n_parts, n_cap), vec4; the depth sums are 0 without ``use_depth``.
        device: Warp device of every array; defaults to that of ``poses``.
        block_dim: Lanes per particle; defaults to ``default_block_dim(device)``.
        threads: CPU only: host threads (particle slices of at least 8); defaults to
            ``wbp.parallel.cpu_threads()``.

    Raises:
        ValueError: The array shapes disagree.
    """
    device = poses.device if device is None else wp.get_device(device)
    if block_dim is None:
        block_dim = default_block_dim(device)
    n_parts, n_cap = poses.shape
    # Shape checks read only array metadata: no sync, safe inside a CUDA graph capture.
    per_part = (mesh_ids, part_center, part_radius, part_bbox, heat_total, heatmaps)
    if any(a.shape[0] != n_parts for a in per_part):
        raise ValueError(f"per-part inputs must have {n_parts} entries (poses {poses.shape})")
    if part_bbox.ndim != 2 or part_bbox.shape[1] != 2:
        raise ValueError(f"part_bbox must have shape (n_parts, 2), got {part_bbox.shape}")
    if config.use_depth and tuple(depth.shape) != tuple(heatmaps.shape[1:]):
        raise ValueError(f"depth {depth.shape} and heatmaps {heatmaps.shape} image sizes differ")
    if seed.shape != (1,):
        raise ValueError(f"seed must have shape (1,), got {seed.shape}")
    if log_unary_out.shape != poses.shape or stats_out.shape != poses.shape:
        raise ValueError(f"outputs must have the shape of poses {poses.shape}")
    # One lane per particle needs no block reduction; without tiles a CPU launch may be split over threads.
    kernel = make_unary_kernel(bool(config.use_depth), tiled=block_dim > 1)
    head = [mesh_ids, part_center, part_radius, part_bbox]
    image = [heatmaps, heat_total, depth, seed]
    params = [
        float(fx),
        float(fy),
        float(cx),
        float(cy),
        int(config.max_rays),
        float(config.heat_threshold),
        float(config.depth_max_error),
        float(config.depth_sigma),
        float(config.rgb_weight),
        float(config.depth_weight),
        float(config.iou_floor),
        float(config.iou_eps),
        float(config.occlusion_margin) if config.use_depth else 0.0,
        int(bool(config.ray_jitter)),
    ]
    ranges = [(0, n_cap)]
    if block_dim == 1:
        ranges = cpu_ranges(device, n_cap, threads, kernel, block_dim, per_thread=CPU_SLICES_PER_THREAD)

    def launch(i0: int, i1: int) -> None:
        whole = (i0, i1) == (0, n_cap)
        wp.launch_tiled(
            kernel,
            dim=(n_parts, i1 - i0),
            inputs=[*head, poses if whole else poses[:, i0:i1], *image, i0, *params],
            outputs=[log_unary_out, stats_out] if whole else [log_unary_out[:, i0:i1], stats_out[:, i0:i1]],
            block_dim=block_dim,
            device=device,
        )

    run_parallel(launch, ranges, workers=(threads or cpu_threads()) if len(ranges) > 1 else 1)


def compute_unary(
    meshes: list[wp.Mesh],
    poses: np.ndarray,
    heatmaps: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    config: Config,
    *,
    centers: np.ndarray | None = None,
    radii: np.ndarray | None = None,
    bboxes: np.ndarray | None = None,
    seed: int = 0,
    device: wp.context.Device | str | None = None,
    block_dim: int | None = None,
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unary of every particle from NumPy inputs (allocates; for tests and benchmarks, not the solver loop).

    Args:
        meshes: One Warp mesh per part (part frame, metres), all on ``device``.
        poses: Camera-from-part poses, shape (n_parts, n_cap, 4, 4), or pose vectors (n_parts, n_cap, 7)
            laid out as ``wp.transform`` (position, xyzw quaternion).
        heatmaps: Part heatmaps in [0, 1], shape (n_parts, H, W).
        depth: Observed depth [m], 0 = missing, shape (H, W).
        K: Pinhole intrinsics, shape (3, 3).
        config: Unary settings (see ``launch_unary``).
        centers: Bounding-sphere centres (n_parts, 3); computed from the mesh vertices when None.
        radii: Bounding-sphere radii (n_parts,); computed with ``centers`` when None.
        bboxes: Part-frame axis-aligned boxes (n_parts, 2, 3), rows (min, max); computed from the mesh
            vertices when None.
        seed: Seed of the cell jitter (``config.ray_jitter``; ``cell_rays`` in benchmarks/bench_iteration.py
            gives the pixels it picks).
        device: Warp device; defaults to that of the first mesh.
        block_dim: Lanes per particle; defaults to ``default_block_dim(device)``.
        threads: CPU host threads (see ``launch_unary``).

    Returns:
        (log_unary, stats): shapes (n_parts, n_cap) and (n_parts, n_cap, 4), float32; stats columns are |M|,
        |M∩Z|, depth error sum and overlap count.
    """
    device = meshes[0].device if device is None else wp.get_device(device)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[-2:] == (4, 4):
        poses = matrix_to_pq(poses)
    if poses.ndim != 3 or poses.shape[0] != len(meshes) or poses.shape[2] != 7:
        raise ValueError(f"expected poses of shape ({len(meshes)}, n, 4, 4) or ({len(meshes)}, n, 7)")
    heatmaps = np.asarray(heatmaps, dtype=np.float32)
    if centers is None or radii is None:
        spheres = [bounding_sphere(m.points.numpy()) for m in meshes]
        centers = np.array([c for c, _ in spheres])
        radii = np.array([r for _, r in spheres])
    if bboxes is None:
        bboxes = np.stack([bounding_box(m.points.numpy()) for m in meshes])
    n_parts, n_cap = poses.shape[:2]

    log_unary = wp.zeros((n_parts, n_cap), dtype=float, device=device)
    stats = wp.zeros((n_parts, n_cap), dtype=wp.vec4, device=device)
    launch_unary(
        wp.array([m.id for m in meshes], dtype=wp.uint64, device=device),
        wp.array(np.asarray(centers, dtype=np.float32), dtype=wp.vec3, device=device),
        wp.array(np.asarray(radii, dtype=np.float32), dtype=float, device=device),
        wp.array(np.asarray(bboxes, dtype=np.float32).reshape(n_parts, 2, 3), dtype=wp.vec3, device=device),
        wp.array(poses.astype(np.float32), dtype=wp.transform, device=device),
        wp.array(heatmaps, dtype=float, device=device),
        wp.array(
            heatmaps.reshape(n_parts, -1).sum(axis=1, dtype=np.float64).astype(np.float32), device=device
        ),
        wp.array(np.asarray(depth, dtype=np.float32), dtype=float, device=device),
        wp.array([seed], dtype=int, device=device),
        *pixel_intrinsics(K),
        config,
        log_unary,
        stats,
        device=device,
        block_dim=block_dim,
        threads=threads,
    )
    return log_unary.numpy(), stats.numpy().reshape(n_parts, n_cap, 4)
