"""Benchmark of the NBP unary kernel: rays/s and particles/s for 4 parts and a few particle counts.

The 4 parts are the meshes of one tool under wbp/assets/tools/<tool>/meshes/*.stl (the clamp by default)
when present, else primitives. Each part sits at a random pose 0.4-0.6 m in front of a 640x480 camera
(f = 600 px); its heatmap is its mask at that pose and the depth image holds the rendered depth (embree
through trimesh when available). Particles are that pose moved by 1 cm / 0.2 rad, as in a belief that has
begun to converge. The first launch (kernel compile; a cache load with --warm-cache) is timed apart from the
median of the repeats; on CUDA the launch is captured in a graph (as the solver runs it) and timed with CUDA
events. Rays are the cells the kernel scans (counted on the host with a replica of the kernel's box and stride
rule); the cells whose ray misses the part's bounding box skip the BVH, so the time follows the rays that
land on the part more than this count.

Rows go to benchmarks/results/unary.json (or --out), replacing earlier rows of the same device and model:
{"device", "device_name", "n_parts", "n_particles", "max_rays", "block_dim", "median_ms", "compile_s",
"rays_per_s", "particles_per_s", "rays_per_particle"}.

Without --particles / --max-rays it runs S = 32 at N = 300, 3000 (cpu; also 30k and 100k on cuda) and the
exact S = 0 at N = 30 (cpu) or 300 (cuda); block_dim 1 on cpu (the fastest measured: 4 lanes with
--cpu-blocks ran 10% slower, 8 or 32 lanes 2.3x slower) and 64, 128 on cuda.

Usage: python benchmarks/bench_unary.py [--device cpu|cuda:0] [--particles 300,3000] [--max-rays 32]
       [--block-dims 1] [--cpu-blocks] [--repeats N] [--tool clamp] [--warm-cache]
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np
import trimesh
import warp as wp

from wbp.benchutil import device_name, merge_rows, time_calls
from wbp.geometry import bounding_box, bounding_sphere, matrix_to_pq
from wbp.types import Config
from wbp.unary import launch_unary

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOOLS = ROOT / "wbp" / "assets" / "tools"
RESULTS = ROOT / "benchmarks" / "results" / "unary.json"
WIDTH, HEIGHT = 640, 480
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
N_PARTS = 4


def part_meshes(tool: str, rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], str]:
    """Four part meshes (metres): the tool's when it has at least 4 (else cycled), or primitives."""
    files = sorted((TOOLS / tool / "meshes").glob("*.stl"))
    if files:
        meshes = [trimesh.load_mesh(p, force="mesh") for p in files]
        if max(m.extents.max() for m in meshes) > 2.0:  # millimetre files
            for m in meshes:
                m.apply_scale(0.001)
        return [meshes[i % len(meshes)] for i in range(N_PARTS)], tool
    prims = [
        trimesh.creation.box(extents=rng.uniform(0.03, 0.10, size=3)),
        trimesh.creation.cylinder(radius=0.02, height=0.08, sections=64),
        trimesh.creation.capsule(radius=0.015, height=0.06, count=[16, 16]),
        trimesh.creation.icosphere(subdivisions=3, radius=0.03),
    ]
    return prims, "primitives"


def random_pose(rng: np.random.Generator, z: float) -> np.ndarray:
    """Camera-from-part pose with a uniform rotation, in the middle half of the image at depth z."""
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    u, v = rng.uniform(0.25, 0.75) * WIDTH, rng.uniform(0.25, 0.75) * HEIGHT
    pose[:3, 3] = [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]
    return pose


def perturbed(
    rng: np.random.Generator, pose: np.ndarray, n: int, sigma_t: float, sigma_r: float
) -> np.ndarray:
    """n copies of pose with Gaussian translation (sigma_t m) and axis-angle rotation (sigma_r rad) noise."""
    w = rng.normal(size=(n, 3)) * sigma_r
    angle = np.linalg.norm(w, axis=1)[:, None, None]
    x, y, z = (w / np.maximum(angle[:, :, 0], 1e-12)).T
    zero = np.zeros_like(x)
    axis_hat = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(n, 3, 3)  # [axis]_x
    rot = np.eye(3) + np.sin(angle) * axis_hat + (1.0 - np.cos(angle)) * axis_hat @ axis_hat  # Rodrigues
    out = np.repeat(pose[None], n, axis=0)
    out[:, :3, :3] = pose[:3, :3] @ rot
    out[:, :3, 3] += rng.normal(size=(n, 3)) * sigma_t
    return out


def render_observation(
    meshes: list[trimesh.Trimesh], poses: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps (n_parts, H, W: 1 on each part's own mask) and the scene depth (H, W) at the given poses."""
    u, v = np.meshgrid(np.arange(WIDTH) + 0.5, np.arange(HEIGHT) + 0.5)
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    heat = np.zeros((len(meshes), HEIGHT * WIDTH), dtype=np.float32)
    depth = np.full(HEIGHT * WIDTH, np.inf)
    for s, (mesh, pose) in enumerate(zip(meshes, poses, strict=True)):
        placed = mesh.copy().apply_transform(pose)
        locs, ray_idx, _ = placed.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
        heat[s, ray_idx] = 1.0
        np.minimum.at(depth, ray_idx, locs[:, 2])
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return heat.reshape(-1, HEIGHT, WIDTH), depth.reshape(HEIGHT, WIDTH).astype(np.float32)


def pixel_boxes(
    poses: np.ndarray, centers: np.ndarray, radii: np.ndarray, bboxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Width and height [px] of each particle's pixel box (NumPy replica of the kernel's rule): the sphere's
    box cut by the projected corners' box (whole image when a corner reaches the near plane)."""
    c = np.einsum("pnij,pj->pni", poses[..., :3, :3], centers) + poses[..., :3, 3]
    r = np.broadcast_to(radii[:, None] * (1 + 1e-4) + 1e-6, c.shape[:2])
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    d2 = np.maximum(z * z - r * r, 1e-12)
    sx, sy = np.sqrt(x * x + d2), np.sqrt(y * y + d2)
    lo = [K[0, 0] * (x * z - r * sx) / d2 + K[0, 2], K[1, 1] * (y * z - r * sy) / d2 + K[1, 2]]
    hi = [K[0, 0] * (x * z + r * sx) / d2 + K[0, 2], K[1, 1] * (y * z + r * sy) / d2 + K[1, 2]]
    near = z - r <= 1e-3
    # The 8 corners of each part's box, camera frame: (p, n, 8, 3).
    bits = np.array([[(i >> j) & 1 for j in range(3)] for i in range(8)])
    corners = np.where(bits[None], bboxes[:, None, 1], bboxes[:, None, 0])  # (p, 8, 3)
    cam = np.einsum("pnij,pcj->pnci", poses[..., :3, :3], corners) + poses[..., None, :3, 3]
    corner_near = (cam[..., 2] <= 1e-3).any(axis=-1)
    proj = [K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2], K[1, 1] * cam[..., 1] / cam[..., 2] + K[1, 2]]
    extents = []
    for axis, size in ((0, WIDTH), (1, HEIGHT)):
        a = np.maximum(np.where(near, -np.inf, lo[axis]), np.where(corner_near, -np.inf, proj[axis].min(-1)))
        b = np.minimum(np.where(near, np.inf, hi[axis]), np.where(corner_near, np.inf, proj[axis].max(-1)))
        a = np.clip(np.floor(np.clip(a, -1, size + 1)), 0, None)
        b = np.clip(np.ceil(np.clip(b, -1, size + 1)), None, size)
        extents.append(np.where(z + r <= 1e-3, 0, np.maximum(b - a, 0)))
    return extents[0], extents[1]


def box_image_areas(poses: np.ndarray, bboxes: np.ndarray) -> np.ndarray:
    """Approximate image area [px²] of each particle's part box (NumPy replica of ``box_image_area``)."""
    h = 0.5 * (bboxes[:, 1] - bboxes[:, 0])  # (p, 3)
    c = np.einsum("pnij,pj->pni", poses[..., :3, :3], 0.5 * (bboxes[:, 0] + bboxes[:, 1])) + poses[..., :3, 3]
    dist = np.linalg.norm(c, axis=-1)
    cos = np.abs(np.einsum("pnji,pnj->pni", poses[..., :3, :3], c / dist[..., None]))  # |axis_i . view|
    faces = np.stack([h[:, 1] * h[:, 2], h[:, 0] * h[:, 2], h[:, 0] * h[:, 1]], axis=-1)[:, None]
    z = np.maximum(c[..., 2], 1e-3)
    return np.where(c[..., 2] > 1e-3, K[0, 0] * K[1, 1] * 4 * (faces * cos).sum(-1) * dist / z**3, 1e30)


def count_rays(
    poses: np.ndarray, centers: np.ndarray, radii: np.ndarray, bboxes: np.ndarray, max_rays: int
) -> int:
    """Rays the kernel casts: the cells of each particle's pixel box (NumPy replica of ``ray_strides``);
    those that miss the part's box skip the BVH."""
    bw, bh = pixel_boxes(poses, centers, radii, bboxes)
    if max_rays <= 0:
        return int((bw * bh).sum())
    s2 = float(max_rays * max_rays)
    area = box_image_areas(poses, bboxes)
    k = np.maximum(np.ceil(np.minimum(np.sqrt(area / s2), np.maximum(bw, bh))), 1)
    kx = np.minimum(k, np.maximum(1, np.ceil(bw / max_rays)))
    ky = np.minimum(k, np.maximum(1, np.ceil(bh / max_rays)))
    with np.errstate(divide="ignore", invalid="ignore"):
        ky = np.where(kx < ky, np.maximum(ky, np.ceil(np.minimum(area / (s2 * kx), bh))), ky)
        kx = np.where(ky < kx, np.maximum(kx, np.ceil(np.minimum(area / (s2 * ky), bw))), kx)
    kx = np.maximum(kx, np.ceil(bw / (4 * max_rays)))
    ky = np.maximum(ky, np.ceil(bh / (4 * max_rays)))
    capped = (bw > max_rays) | (bh > max_rays)
    kx, ky = np.where(capped, np.maximum(kx, 1), 1), np.where(capped, np.maximum(ky, 1), 1)
    return int((np.ceil(bw / kx) * np.ceil(bh / ky)).sum())


def time_launch(launch, device: wp.context.Device, repeats: int) -> tuple[float, float]:
    """Seconds of the first launch beyond a steady one (its compile or module load: 0 when the module was
    loaded already) and the median milliseconds of ``repeats`` more."""
    t0 = time.perf_counter()
    launch()
    wp.synchronize_device(device)
    first = time.perf_counter() - t0
    if device.is_cuda:  # the launch as a graph: its own launch overhead left out
        with wp.ScopedCapture(device=device) as capture:
            launch()
        stream = wp.get_stream(device)
        wp.capture_launch(capture.graph, stream=stream)  # warm the graph
        times = time_calls(lambda: wp.capture_launch(capture.graph, stream=stream), device, repeats)
    else:
        times = time_calls(launch, device, repeats)
    median = statistics.median(times)
    return max(0.0, first - 1e-3 * median), median


def bench(
    device: wp.context.Device,
    meshes: list[trimesh.Trimesh],
    truth: list[np.ndarray],
    heat: np.ndarray,
    depth: np.ndarray,
    n_particles: int,
    max_rays: int,
    block_dim: int,
    repeats: int,
    rng: np.random.Generator,
) -> dict:
    """One timing row: the unary of n_particles per part on device."""
    spheres = [bounding_sphere(m.vertices) for m in meshes]
    centers = np.array([c for c, _ in spheres])
    radii = np.array([r for _, r in spheres])
    bboxes = np.stack([bounding_box(m.vertices) for m in meshes])
    poses = np.stack([perturbed(rng, t, n_particles, 0.01, 0.2) for t in truth])
    wmeshes = [
        wp.Mesh(
            points=wp.array(m.vertices.astype(np.float32), dtype=wp.vec3, device=device),
            indices=wp.array(m.faces.astype(np.int32).ravel(), dtype=int, device=device),
        )
        for m in meshes
    ]
    args = dict(
        mesh_ids=wp.array([m.id for m in wmeshes], dtype=wp.uint64, device=device),
        part_center=wp.array(centers.astype(np.float32), dtype=wp.vec3, device=device),
        part_radius=wp.array(radii.astype(np.float32), dtype=float, device=device),
        part_bbox=wp.array(bboxes.astype(np.float32), dtype=wp.vec3, device=device),
        poses=wp.array(matrix_to_pq(poses).astype(np.float32), dtype=wp.transform, device=device),
        heatmaps=wp.array(heat, dtype=float, device=device),
        heat_total=wp.array(heat.reshape(N_PARTS, -1).sum(axis=1), dtype=float, device=device),
        depth=wp.array(depth, dtype=float, device=device),
        seed=wp.zeros(1, dtype=int, device=device),
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2],
        cy=K[1, 2],
        config=Config(max_rays=max_rays),
        log_unary_out=wp.zeros((N_PARTS, n_particles), dtype=float, device=device),
        stats_out=wp.zeros((N_PARTS, n_particles), dtype=wp.vec4, device=device),
    )

    def launch():
        launch_unary(**args, device=device, block_dim=block_dim)

    first, median_ms = time_launch(launch, device, repeats)
    rays = count_rays(poses, centers, radii, bboxes, max_rays)
    return {
        "device": str(device),
        "device_name": device_name(device),
        "n_parts": N_PARTS,
        "n_particles": n_particles,
        "max_rays": max_rays,
        "block_dim": block_dim,
        "median_ms": round(median_ms, 4),
        "compile_s": round(first, 4),
        "rays_per_s": round(rays / (median_ms * 1e-3), 1),
        "particles_per_s": round(N_PARTS * n_particles / (median_ms * 1e-3), 1),
        "rays_per_particle": round(rays / (N_PARTS * n_particles), 1),
        "repeats": repeats,
    }


def ints(text: str) -> list[int]:
    """Comma-separated integers."""
    return [int(t) for t in text.split(",") if t]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="", help="Warp device (default: cuda:0 if present, else cpu)")
    parser.add_argument(
        "--particles", default="", help="particles per part (default cpu 300,3000; cuda up to 100k)"
    )
    parser.add_argument(
        "--max-rays", default="", help="comma-separated S values (0 = every pixel; default 32)"
    )
    parser.add_argument(
        "--block-dims", default="", help="lanes per particle (default: 1 on cpu, 128 on cuda)"
    )
    parser.add_argument(
        "--repeats", type=int, default=0, help="timed repeats (default: 5 on cpu, 100 on cuda)"
    )
    parser.add_argument(
        "--tool", default="clamp", help="tool under wbp/assets/tools whose part meshes are used"
    )
    parser.add_argument(
        "--cpu-blocks", action="store_true", help="set wp.config.enable_cpu_blocks (block_dim > 1)"
    )
    parser.add_argument(
        "--warm-cache", action="store_true", help="use the kernel cache (compile_s = load time)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", default=str(RESULTS), help=f"results file (default: {RESULTS.relative_to(ROOT)})"
    )
    args = parser.parse_args(argv)

    wp.config.quiet = True
    wp.config.enable_cpu_blocks = args.cpu_blocks
    if not args.warm_cache:
        # A private cache makes compile_s a real compile without clearing the cache other users share.
        wp.config.kernel_cache_dir = tempfile.mkdtemp(prefix="wbp_bench_unary_")
    wp.init()
    device = wp.get_device(args.device or ("cuda:0" if wp.is_cuda_available() else "cpu"))
    if args.particles or args.max_rays:
        runs = [(s, n) for s in ints(args.max_rays or "32") for n in ints(args.particles or "300,3000")]
    elif device.is_cpu:  # capped at S = 32, plus one exact (S = 0) run
        runs = [(32, 300), (32, 3000), (0, 30)]
    else:
        runs = [(32, 300), (32, 3000), (32, 30000), (32, 100000), (0, 300)]
    block_dims = ints(args.block_dims) or ([1] if device.is_cpu else [64, 128])
    repeats = args.repeats or (5 if device.is_cpu else 100)

    rng = np.random.default_rng(args.seed)
    meshes, source = part_meshes(args.tool, rng)
    truth = [random_pose(rng, rng.uniform(0.4, 0.6)) for _ in meshes]
    heat, depth = render_observation(meshes, truth)
    print(f"{device} ({device_name(device)}): {N_PARTS} parts ({source}), {WIDTH}x{HEIGHT}")
    rows = []
    header = ("N", "S", "B", "median ms", "first s", "rays/particle", "Mrays/s", "particles/s")
    print("{:>7} {:>4} {:>4} {:>10} {:>8} {:>14} {:>9} {:>12}".format(*header))
    for max_rays, n in runs:
        for block_dim in block_dims:
            rng_run = np.random.default_rng(args.seed)
            row = bench(device, meshes, truth, heat, depth, n, max_rays, block_dim, repeats, rng_run)
            rows.append(row)
            print(
                f"{n:>7} {max_rays:>4} {block_dim:>4} {row['median_ms']:>10.3f} {row['compile_s']:>8.3f} "
                f"{row['rays_per_particle']:>14.1f} {row['rays_per_s'] / 1e6:>9.2f} "
                f"{row['particles_per_s']:>12.0f}"
            )
    merge_rows(args.out, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
