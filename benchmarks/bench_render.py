"""Benchmark of the ray-casting RGB-D renderer on a tabletop scene of about 20 meshes at 640x480.

The scene is a table (a large thin box) seen from 55 degrees above the horizon, with meshes standing on it:
the part meshes of the tools under wbp/assets/tools/<tool>/meshes/*.stl when there are any (every part of
a tool at the tool's pose: the kinematics do not matter for timing), else random primitives of about 1k
triangles each. Each device present (cpu; cuda:0 when available) is timed for

- ``render``: ``Renderer.render`` with NumPy poses (upload, launch, copy back to host),
- ``render_device``: ``Renderer.render_device`` into preallocated device images (the solver's path),
- ``render_device_nocull``: the same without per-pixel bounding-sphere culling,

reporting the first call (kernel compile, or cache load with --warm-cache) apart from the median of the
repeats. Rows go to benchmarks/results/render.json, replacing earlier rows of the same device.

Usage: python benchmarks/bench_render.py [--devices cpu,cuda:0] [--repeats N] [--warm-cache]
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

from wbp import quiet_warp
from wbp.benchutil import device_name, merge_rows
from wbp.render import Renderer, poses_to_warp

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOOLS = ROOT / "wbp" / "assets" / "tools"
RESULTS = ROOT / "benchmarks" / "results" / "render.json"
WIDTH, HEIGHT = 640, 480
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def table_frame(pitch_deg: float = 55.0, distance: float = 0.7) -> np.ndarray:
    """Camera-from-table pose: table z up, its centre ``distance`` metres along the optical axis."""
    pitch = np.deg2rad(pitch_deg)
    up = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])
    x = np.array([1.0, 0.0, 0.0])
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(up, x), up], axis=1)
    m[:3, 3] = [0.0, 0.0, distance]
    return m


def tool_groups() -> list[list[trimesh.Trimesh]]:
    """Meshes of each tool found under wbp/assets/tools (metres; millimetre files are scaled)."""
    groups = []
    for tool in sorted(TOOLS.glob("*/meshes")) if TOOLS.is_dir() else []:
        meshes = [trimesh.load_mesh(p, force="mesh") for p in sorted(tool.glob("*.stl"))]
        meshes = [m for m in meshes if len(m.faces) > 0]
        if meshes and max(m.extents.max() for m in meshes) > 2.0:
            for m in meshes:
                m.apply_scale(0.001)
        if meshes:
            groups.append(meshes)
    return groups


def primitive_groups(rng: np.random.Generator, n: int = 20) -> list[list[trimesh.Trimesh]]:
    """``n`` random primitives 3-10 cm across with about 1k triangles each, one per group."""
    groups = []
    for i in range(n):
        size = rng.uniform(0.03, 0.10, size=3)
        kind = i % 4
        if kind == 0:
            mesh = trimesh.creation.box(extents=size).subdivide().subdivide().subdivide()  # 768 faces
        elif kind == 1:
            mesh = trimesh.creation.cylinder(radius=size[0] / 2, height=size[1], sections=256)  # 1024
        elif kind == 2:
            mesh = trimesh.creation.icosphere(subdivisions=3, radius=size[0] / 2)  # 1280
        else:
            mesh = trimesh.creation.capsule(radius=size[0] / 3, height=size[1], count=[24, 24])
        groups.append([mesh])
    return groups


def build_scene(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], np.ndarray, str]:
    """Meshes and camera-from-mesh poses of the tabletop scene, and where the meshes came from."""
    groups = tool_groups()
    source = "tools"
    if not groups:
        groups, source = primitive_groups(rng), "primitives"
    table_pose = table_frame()
    table = trimesh.creation.box(extents=[1.2, 1.0, 0.02])
    lift = np.eye(4)
    lift[2, 3] = -0.01  # Top face in the table plane.
    meshes, poses = [table], [table_pose @ lift]
    cols = int(np.ceil(np.sqrt(len(groups))))
    spacing = 0.40 / max(cols - 1, 1)
    for i, group in enumerate(groups):
        row, col = divmod(i, cols)
        yaw = rng.uniform(-np.pi, np.pi)
        place = np.eye(4)
        place[:3, :3] = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])[:3, :3]
        z_min = min(m.bounds[0, 2] for m in group)
        place[:3, 3] = [-0.20 + col * spacing, -0.20 + row * spacing, -z_min]
        for mesh in group:
            meshes.append(mesh)
            poses.append(table_pose @ place)
    return meshes, np.stack(poses), source


def time_call(fn, device: wp.context.Device, repeats: int) -> tuple[float, float]:
    """Seconds of the first call and median milliseconds of ``repeats`` further calls."""
    t0 = time.perf_counter()
    fn()
    wp.synchronize_device(device)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return first, 1e3 * statistics.median(times)


def bench_device(
    device: wp.context.Device, meshes: list[trimesh.Trimesh], poses: np.ndarray, repeats: int
) -> list[dict]:
    """Timing rows of the three benches on one device."""
    rows = []
    renderer = Renderer(meshes, device)
    unculled = Renderer(renderer.warp_meshes, device, cull=False)
    device_poses = poses_to_warp(poses, device)
    images = renderer.allocate(WIDTH, HEIGHT)
    benches = {
        "render": lambda: renderer.render(poses, K, WIDTH, HEIGHT),
        "render_device": lambda: renderer.render_device(device_poses, K, WIDTH, HEIGHT, *images),
        "render_device_nocull": lambda: unculled.render_device(device_poses, K, WIDTH, HEIGHT, *images),
    }
    for name, fn in benches.items():
        first, median_ms = time_call(fn, device, repeats)
        rows.append(
            {
                "device": str(device),
                "device_name": device_name(device),
                "bench": name,
                "width": WIDTH,
                "height": HEIGHT,
                "n_meshes": len(meshes),
                "n_triangles": int(sum(len(m.faces) for m in meshes)),
                "median_ms": round(median_ms, 4),
                "compile_s": round(first, 4),
                "repeats": repeats,
            }
        )
    hit = renderer.render(poses, K, WIDTH, HEIGHT).label
    print(f"{device}: {np.mean(hit >= 0):.0%} of pixels hit, {len(np.unique(hit[hit >= 0]))} meshes visible")
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--devices", default="", help="comma-separated devices (default: cpu and cuda:0 if present)"
    )
    parser.add_argument(
        "--repeats", type=int, default=0, help="timed repeats (default: 10 on cpu, 100 on cuda)"
    )
    parser.add_argument(
        "--warm-cache", action="store_true", help="use the kernel cache (compile_s = load time)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    quiet_warp()
    if not args.warm_cache:
        # A private cache makes compile_s a real compile without clearing the cache other users share.
        wp.config.kernel_cache_dir = tempfile.mkdtemp(prefix="wbp_bench_render_")
    wp.init()
    names = (
        args.devices.split(",") if args.devices else ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    )

    meshes, poses, source = build_scene(np.random.default_rng(args.seed))
    print(f"scene: {len(meshes)} meshes ({source}), {sum(len(m.faces) for m in meshes)} triangles")
    rows = []
    for name in names:
        device = wp.get_device(name)
        repeats = args.repeats or (10 if device.is_cpu else 100)
        rows += bench_device(device, meshes, poses, repeats)
    merge_rows(RESULTS, rows)

    header = ("device", "name", "bench", "size", "meshes", "median ms", "first s")
    print("{:<10} {:<28} {:<22} {:>8} {:>6} {:>10} {:>8}".format(*header))
    for r in rows:
        size = f"{r['width']}x{r['height']}"
        print(
            f"{r['device']:<10} {r['device_name'][:28]:<28} {r['bench']:<22} {size:>8} {r['n_meshes']:>6} "
            f"{r['median_ms']:>10.3f} {r['compile_s']:>8.3f}"
        )
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
