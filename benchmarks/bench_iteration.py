"""Benchmark of one NBP iteration: set-up, compile, graph capture, steady-state step and per-stage times.

Objects: "clamp" (a synthetic scene of the clamp alone, clutter "none") and "scene8" (all eight tools piled
up among distractors, clutter "high"), both 640x480 from ``wbp.synth`` (heatmaps included). For each
(object, N particles per part) the benchmark

1. builds a throw-away solver and runs its first object-flip period of eager steps (``object_flip_every``,
   at least one; on a fresh private kernel cache unless --warm-cache, so module compilation happens here),
   then the measured solver; compile_s is the cold (set-up + those steps) minus the warm one without its
   graph captures. Warp keeps the modules it loaded, so only the first (object, N) of a run compiles every
   module ("compile_scope": "every module"); later rows hold what they add ("modules left by earlier
   rows of this run");
2. times the measured solver's set-up (setup_s), the same first steps (first_step_s the first; on CUDA it
   captures the CUDA graph, capture_s = ``Solver.capture_s``; the flips' graph is captured at their first
   call, flip_capture_s) and --warmup further steps;
3. times --iterations full steps (graph replays between wp.Event pairs on CUDA; synchronised perf_counter
   on CPU), alternating with as many ``Solver.step_profiled()`` calls (stages run eagerly);
4. for the clamp, times the peer: the same unary computed the way a Python user without wbp would, with
   Open3D's ``RaycastingScene`` (Embree, CPU, all threads) on the solver's current particles, and checks
   it agrees with wbp's unary on every particle.

Messages use M = min(N, --message-particles) sender particles (``Config.message_particles``): full N x N
messages at 100k would be 1e10 pairs per message.

Rows go to benchmarks/results/iteration.json (or --out, a .json file): other devices' rows and rows of other
settings (width, height, method, --message-particles, seed: plot_iteration.py ``SETTINGS``) are kept, this
device's rows of these settings replaced; with --merge only those of the same object, N and stage, and an N
skipped over --budget keeps an earlier measured row. Row fields: {"device" ("cpu" or the CUDA device name),
"object", "n_parts", "n_particles", "message_particles" (M), "message_cap" (--message-particles), "seed",
"stage" (augment | unary | messages | resample | total | unary_peer), "median_ms", "p10_ms", "p90_ms",
"iterations", "graph", ...}. Stage rows: ``step_profiled``
medians; "total": the full step (graph replay on CUDA), its median over the steps no object flips follow
(they follow one in object_flip_every), with "stage_sum_ms", "profiled_total_ms", "object_flip_ms" (median
of one call, eager, from the profiled steps), "amortised_ms" (the median plus object_flip_ms /
object_flip_every: an iteration's cost over a run) and "mean_ms" (the mean of every full step). wbp
rows also hold setup_s, compile_s, first_step_s, capture_s, flip_capture_s (the object flips' own graph,
captured at their first call in the warm-up), mem_mb (CUDA: the delta of the mempool in use,
or of used device memory, over the measured solver's life; CPU: the process RSS after the timing),
buffers_mb (the solver's Warp arrays), rays_per_iter and pairs_per_iter. Peer rows: "peer", "wbp_unary_ms"
(wbp's unary stage timed on the particles the peer scored), "wbp_over_peer" (wbp ms / peer ms) and "ratio"
(its inverse, the speed-up), "rays_per_iter" (of those particles), "wbp_unary_run_ms" (the run's profiled
unary median), "agree", "max_iou_diff", "max_depth_err_diff_mm", or "skipped": "over budget" once an N
exceeded --peer-budget.
The log-log plot (ms per iteration against N per stage, a panel per object) goes next to it as .png.

Usage: python benchmarks/bench_iteration.py [--device cpu|cuda:0] [--particles 300,1000]
       [--objects clamp,scene8] [--iterations 50] [--warmup 5] [--peer/--no-peer] [--peer-budget 60]
       [--width 640 --height 480] [--message-particles 1000] [--out PATH] [--merge] [--warm-cache]
Defaults: cpu runs clamp at N = 300, 1000 and scene8 at N = 300; cuda runs both at 300 ... 100k.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import pathlib
import platform
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np
import warp as wp

from wbp.benchutil import time_calls
from wbp.geometry import pixel_intrinsics
from wbp.types import Config, ConfigError, WbpError

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "iteration.json"
STAGES = ("augment", "unary", "messages", "resample")
OBJECTS = ("clamp", "scene8")
CPU_PARTICLES = {"clamp": [300, 1000], "scene8": [300]}
CUDA_PARTICLES = [300, 1000, 3000, 10000, 30000, 100000]
NEAR = 1.0e-3  # kernels/unary.py NEAR
RADIUS_PAD_REL, RADIUS_PAD_ABS = 1.0e-4, 1.0e-6  # kernels/unary.py radius and box padding
SCAN_FACTOR = 4  # kernels/unary.py: strides are at least ceil(extent / (SCAN_FACTOR * S))
IOU_TOL, DEPTH_TOL_MM = 0.02, 1.0  # peer vs wbp agreement: IoU and mean depth error [mm]


# ----------------------------------------------------------------------------------------------- helpers
def device_label(device: wp.context.Device) -> tuple[str, str]:
    """(row "device", "device_name"): the CUDA device name twice, or "cpu" and the CPU model."""
    if device.is_cuda:
        return device.name, device.name
    name = platform.processor() or platform.machine() or "cpu"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return "cpu", name


def memory_in_use(device: wp.context.Device) -> tuple[int, str]:
    """Bytes in use and how they were measured: CUDA mempool in use, CUDA used memory, or the process RSS."""
    if device.is_cuda:
        if wp.is_mempool_enabled(device):
            return int(wp.get_mempool_used_mem_current(device)), "cuda mempool used"
        return int(device.total_memory - device.free_memory), "cuda total - free"
    try:  # Linux; elsewhere no CPU figure
        status = pathlib.Path("/proc/self/status").read_text()
    except OSError:
        return 0, "unavailable"
    rss_kb = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), 0)
    return rss_kb * 1024, "process rss"


def warp_array_bytes(obj: object, depth: int = 2) -> int:
    """Bytes of the Warp arrays an object holds in its attributes (and theirs, down to ``depth`` levels)."""
    seen: set[int] = set()

    def walk(o: object, d: int) -> int:
        if isinstance(o, wp.array):
            if id(o) in seen:
                return 0
            seen.add(id(o))
            return int(o.capacity)
        if d == 0:
            return 0
        if isinstance(o, (list, tuple)):
            return sum(walk(x, d - 1) for x in o)
        if hasattr(o, "__dict__"):
            return sum(walk(x, d - 1) for x in vars(o).values())
        return 0

    return walk(obj, depth)


def quantiles(ms: list[float]) -> dict[str, float]:
    """Median, 10th and 90th percentile [ms] of a list of times."""
    p10, median, p90 = np.percentile(np.asarray(ms, dtype=np.float64), [10, 50, 90])
    return {
        "median_ms": round(float(median), 4),
        "p10_ms": round(float(p10), 4),
        "p90_ms": round(float(p90), 4),
    }


# ------------------------------------------------------------------------------------------------ scenes
def build_scene(name: str, width: int, height: int, seed: int, device: str):
    """Models, frame and object names of a benchmark object ("clamp" or "scene8") from ``wbp.synth``."""
    from wbp.assets import TOOLS
    from wbp.synth import SynthConfig, generate_scene, tool_model

    if name == "clamp":
        cfg = SynthConfig(tools=("clamp",), clutter="none", width=width, height=height)
    elif name == "scene8":
        cfg = SynthConfig(tools=tuple(TOOLS), clutter="high", width=width, height=height)
    else:
        raise ValueError(f"unknown object {name!r}; choose from {', '.join(OBJECTS)}")
    scene = generate_scene(seed, cfg, device).scene
    names = [o.name for o in scene.objects]
    return [tool_model(n) for n in names], scene.frame, names


# ------------------------------------------------------------------------------------------ ray boxes
def ray_boxes(
    poses: np.ndarray,
    centers: np.ndarray,
    radii: np.ndarray,
    bboxes: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    max_rays: int,
) -> dict[str, np.ndarray]:
    """Pixel box and ray strides of every particle: the unary kernel's rule (kernels/unary.py) in NumPy.

    The box is the smaller of the projected bounding sphere's box and the box of the 8 projected corners
    of the part's (padded) axis-aligned box; the strides (kx, ky) put about S x S rays on the projected
    part box (its image area A: k = ceil(sqrt(A) / S), cut to ceil(extent / S) per axis with the budget
    handed to the other axis, and at least ceil(extent / (4 S))); (1, 1) for a box within S x S or S = 0.

    Args:
        poses: Camera-from-part poses, shape (n_parts, n, 4, 4).
        centers: Bounding-sphere centres in the part frames, shape (n_parts, 3).
        radii: Bounding-sphere radii [m], shape (n_parts,).
        bboxes: Part-frame axis-aligned boxes, rows (min, max), shape (n_parts, 2, 3).
        K: Pinhole intrinsics (3, 3), OpenCV's (``Frame.K``).
        width: Image width [px].
        height: Image height [px].
        max_rays: S (0: every pixel of the box).

    Returns:
        Integer arrays of shape (n_parts, n): "u0", "v0" (box corner), "bw", "bh" (box size), "kx", "ky"
        (strides), "cols", "rows" (cells per box row / column) and "n_rays" (= cols * rows).
    """
    fx, fy, cx, cy = pixel_intrinsics(K)  # the kernel's pixel-area coordinates
    rot, trans = poses[..., :3, :3], poses[..., :3, 3]

    def pixel_range(lo, hi, cc, size):  # the kernel's clamp, floor / ceil and clip to the image
        lo = np.maximum(np.floor(np.clip(lo + cc, -1.0, size + 1.0)), 0).astype(np.int64)
        hi = np.minimum(np.ceil(np.clip(hi + cc, -1.0, size + 1.0)), size).astype(np.int64)
        return lo, hi

    # Bounding sphere: whole image when it reaches the near plane, empty when behind it.
    c = np.einsum("pnij,pj->pni", rot, np.asarray(centers, np.float64)) + trans
    r = np.asarray(radii, np.float64)[:, None] * (1 + RADIUS_PAD_REL) + RADIUS_PAD_ABS
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    behind, near = z + r <= NEAR, z - r <= NEAR
    d2 = np.where(behind | near, 1.0, z * z - r * r)
    sx, sy = np.sqrt(np.maximum(x * x + d2, 0.0)), np.sqrt(np.maximum(y * y + d2, 0.0))
    u0, u1 = pixel_range(fx * (x * z - r * sx) / d2, fx * (x * z + r * sx) / d2, cx, width)
    v0, v1 = pixel_range(fy * (y * z - r * sy) / d2, fy * (y * z + r * sy) / d2, cy, height)
    u0, v0 = np.where(near | behind, 0, u0), np.where(near | behind, 0, v0)
    u1, v1 = np.where(behind, 0, np.where(near, width, u1)), np.where(behind, 0, np.where(near, height, v1))
    # Corners of the padded part box: whole image when one reaches the near plane.
    bb = np.asarray(bboxes, np.float64)
    pad = (RADIUS_PAD_REL * 0.5 * np.linalg.norm(bb[:, 1] - bb[:, 0], axis=1) + RADIUS_PAD_ABS)[:, None]
    lo, hi = bb[:, 0] - pad, bb[:, 1] + pad
    h = 0.5 * (hi - lo)
    centre = np.einsum("pnij,pj->pni", rot, 0.5 * (lo + hi)) + trans
    axes = rot * h[:, None, None, :]  # column j: the half-extent along part axis j, in the camera frame
    signs = np.array([[1 if k & b else -1 for b in (1, 2, 4)] for k in range(8)], np.float64)
    corners = centre[..., None, :] + np.einsum("kj,pnij->pnki", signs, axes)
    near_box = centre[..., 2] - np.abs(axes[..., 2, :]).sum(axis=-1) <= NEAR
    cz = np.where(near_box[..., None], 1.0, corners[..., 2])
    cu, cv = corners[..., 0] / cz, corners[..., 1] / cz
    tu0, tu1 = pixel_range(fx * cu.min(axis=-1), fx * cu.max(axis=-1), cx, width)
    tv0, tv1 = pixel_range(fy * cv.min(axis=-1), fy * cv.max(axis=-1), cy, height)
    u0, v0 = np.maximum(u0, np.where(near_box, 0, tu0)), np.maximum(v0, np.where(near_box, 0, tv0))
    u1, v1 = np.minimum(u1, np.where(near_box, width, tu1)), np.minimum(v1, np.where(near_box, height, tv1))
    bw, bh = np.maximum(u1 - u0, 0), np.maximum(v1 - v0, 0)
    # Image area of the part box: its orthographic shadow along the view to its centre, on the image plane.
    dist = np.linalg.norm(centre, axis=-1)
    view = centre / np.maximum(dist, 1e-30)[..., None]
    cos = np.abs(np.einsum("pnij,pni->pnj", rot, view))  # |cos| between each part axis and the view
    faces = np.stack([h[:, 1] * h[:, 2], h[:, 0] * h[:, 2], h[:, 0] * h[:, 1]], axis=-1)[:, None]
    zc = np.maximum(centre[..., 2], NEAR)
    area = np.where(centre[..., 2] <= NEAR, 1e30, fx * fy * 4.0 * (faces * cos).sum(-1) * dist / zc**3)

    def axis_stride(extent, n):
        return np.maximum(1, (extent + n - 1) // n)

    kx = ky = np.ones_like(bw)
    if max_rays > 0:
        s2 = float(max_rays * max_rays)
        k = np.maximum(np.ceil(np.minimum(np.sqrt(area / s2), np.maximum(bw, bh))), 1).astype(np.int64)
        kx, ky = np.minimum(k, axis_stride(bw, max_rays)), np.minimum(k, axis_stride(bh, max_rays))
        fill_y = np.ceil(np.minimum(area / (s2 * kx), bh)).astype(np.int64)
        fill_x = np.ceil(np.minimum(area / (s2 * ky), bw)).astype(np.int64)
        kx, ky = np.where(ky < kx, np.maximum(kx, fill_x), kx), np.where(kx < ky, np.maximum(ky, fill_y), ky)
        kx = np.maximum(kx, axis_stride(bw, SCAN_FACTOR * max_rays))
        ky = np.maximum(ky, axis_stride(bh, SCAN_FACTOR * max_rays))
        small = (bw <= max_rays) & (bh <= max_rays)
        kx, ky = np.where(small, 1, kx), np.where(small, 1, ky)
    cols, rows = (bw + kx - 1) // kx, (bh + ky - 1) // ky
    return {"u0": u0, "v0": v0, "bw": bw, "bh": bh, "kx": kx, "ky": ky, "cols": cols, "rows": rows,
            "n_rays": cols * rows}  # fmt: skip


def part_bboxes(solver) -> np.ndarray:
    """The solver's part boxes (n_parts, 2, 3): its ``part_bbox`` array, else each ``Part.bbox``."""
    if hasattr(solver, "part_bbox"):
        return np.asarray(solver.part_bbox.numpy(), np.float64).reshape(-1, 2, 3)
    return np.stack([p.bbox for m in solver.models for p in m.parts]).astype(np.float64)


JITTER_SALT = 0x6A09E667
"""``wbp.kernels.unary.JITTER_SALT``."""


def hash_u32(x) -> np.ndarray:
    """NumPy twin of ``wbp.kernels.common.hash_u32`` (xor-shift / multiply avalanche of 32-bit integers)."""
    x = np.asarray(x).astype(np.uint64) & 0xFFFFFFFF  # uint64 products, cut to 32 bits: no overflow warnings
    x ^= x >> 16
    x = (x * 0x85EBCA6B) & 0xFFFFFFFF
    x ^= x >> 13
    x = (x * 0xC2B2AE35) & 0xFFFFFFFF
    return (x ^ (x >> 16)).astype(np.uint32)


def cell_rays(
    box: dict[str, np.ndarray], idx: np.ndarray, part: int = 0, seed: int = 0, jitter: bool = False
) -> tuple[np.ndarray, ...]:
    """The rays of particles ``idx`` of one part: (particle, u, v, weight) per ray, as the kernel orders them.

    Args:
        box: ``ray_boxes`` output sliced to one part (arrays of shape (n,)).
        idx: Particle indices.
        part: The part's index in the launch (the jitter hashes it).
        seed: The device seed of the launch (``Config.ray_jitter``).
        jitter: Each cell of more than one pixel casts through the pixel its hash draws
            (``Config.ray_jitter``) instead of its centre pixel.

    Returns:
        (pid, u, v, w): int64 arrays, one entry per ray; w is the number of box pixels the ray stands for.
    """
    n_rays = box["n_rays"][idx]
    pid = np.repeat(idx, n_rays)
    start = np.cumsum(n_rays) - n_rays
    r = np.arange(int(n_rays.sum())) - np.repeat(start, n_rays)
    cols, kx, ky = box["cols"][pid], box["kx"][pid], box["ky"][pid]
    row, col = r // cols, r % cols
    us, vs = box["u0"][pid] + col * kx, box["v0"][pid] + row * ky
    cell_w = np.minimum(kx, box["u0"][pid] + box["bw"][pid] - us)
    cell_h = np.minimum(ky, box["v0"][pid] + box["bh"][pid] - vs)
    u, v = us + cell_w // 2, vs + cell_h // 2
    if jitter:
        h = hash_u32(hash_u32(np.uint32(seed & 0xFFFFFFFF) ^ np.uint32(JITTER_SALT)) ^ np.uint32(part))
        h = hash_u32(hash_u32(h ^ pid.astype(np.uint32)) ^ r.astype(np.uint32))
        many = cell_w * cell_h > 1
        u = np.where(many, us + h % cell_w.astype(np.uint32), u)
        v = np.where(many, vs + hash_u32(h) % cell_h.astype(np.uint32), v)
    return pid, u.astype(np.int64), v.astype(np.int64), cell_w * cell_h


# ----------------------------------------------------------------------------------------------- peer
class Open3DUnary:
    """The NBP unary computed with Open3D's ``RaycastingScene`` (Embree on the CPU) and NumPy, without Warp.

    One scene per part holds the part's mesh in its own frame; a particle's rays are moved into the part
    frame (origin R^T (0 - t), direction R^T d) instead of re-adding the mesh at each pose. The rays, their
    weights and the sums follow the unary kernel: the box / stride rule of ``ray_boxes``, soft IoU, masked
    mean depth error. Rays are cast in chunks of at most ``chunk_rays``.

    Args:
        meshes: Part meshes (trimesh), part frame, metres.
        centers: Bounding-sphere centres (n_parts, 3).
        radii: Bounding-sphere radii (n_parts,).
        bboxes: Part-frame axis-aligned boxes (n_parts, 2, 3) (``Part.bbox``).
        heatmaps: Part heatmaps (n_parts, H, W) in [0, 1].
        depth: Observed depth (H, W) [m], 0 = missing.
        K: Intrinsics (3, 3).
        config: ``wbp.types.Config`` (max_rays, heat_threshold, depth terms, weights, iou_floor).
        nthreads: Embree threads; 0 = all.
        chunk_rays: Rays per ``cast_rays`` call.
        seed: Seed of the cell jitter, when ``config.ray_jitter`` (the kernel's device seed).
    """

    def __init__(
        self,
        meshes: list,
        centers: np.ndarray,
        radii: np.ndarray,
        bboxes: np.ndarray,
        heatmaps: np.ndarray,
        depth: np.ndarray,
        K: np.ndarray,
        config: Config,
        nthreads: int = 0,
        chunk_rays: int = 1 << 20,
        seed: int = 0,
    ) -> None:
        import open3d as o3d

        self.o3d = o3d
        self.scenes = []
        for m in meshes:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                o3d.core.Tensor(np.asarray(m.faces, np.uint32)),
            )
            self.scenes.append(scene)
        self.centers, self.radii = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
        self.heat = np.asarray(heatmaps, np.float32)
        self.heat_total = self.heat.reshape(len(meshes), -1).sum(axis=1, dtype=np.float64)
        self.depth = np.asarray(depth, np.float32)
        self.K, self.config = np.asarray(K, np.float64), config
        self.nthreads, self.chunk_rays, self.seed = int(nthreads), int(chunk_rays), int(seed)
        self.bboxes = np.asarray(bboxes, np.float64).reshape(-1, 2, 3)

    @property
    def threads(self) -> int:
        """Threads Embree casts with."""
        if self.nthreads:
            return self.nthreads
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def __call__(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Log unary (n_parts, n) and stats (n_parts, n, 4: |M|, |M∩Z|, depth error sum, overlap) of poses.

        Args:
            poses: Camera-from-part poses, shape (n_parts, n, 4, 4).
        """
        cfg, K = self.config, self.K
        fx, fy, cx, cy = pixel_intrinsics(K)
        H, W = self.depth.shape
        n_parts, n = poses.shape[:2]
        boxes = ray_boxes(poses, self.centers, self.radii, self.bboxes, K, W, H, cfg.max_rays)
        stats = np.zeros((n_parts, n, 4))
        for s in range(n_parts):
            box = {key: v[s] for key, v in boxes.items()}
            rot, trans = poses[s, :, :3, :3], poses[s, :, :3, 3]
            origin32 = (-np.einsum("nji,nj->ni", rot, trans)).astype(np.float32)  # R^T (0 - t)
            rows32 = rot.astype(np.float32)
            ends = np.cumsum(box["n_rays"])
            lo = 0
            while lo < n:  # chunks of whole particles with at most chunk_rays rays (at least one particle)
                base = ends[lo - 1] if lo else 0
                hi = max(lo + 1, int(np.searchsorted(ends, base + self.chunk_rays, side="right")))
                pid, u, v, w = cell_rays(box, np.arange(lo, hi), s, self.seed, cfg.ray_jitter)
                lo = hi
                if not len(pid):
                    continue
                # R^T d for d = (dx, dy, 1): dx R[0, :] + dy R[1, :] + R[2, :] (no per-ray 3x3 gather).
                dx = ((u + 0.5 - cx) / fx).astype(np.float32)[:, None]
                dy = ((v + 0.5 - cy) / fy).astype(np.float32)[:, None]
                rays = np.empty((len(pid), 6), np.float32)
                rays[:, :3] = origin32[pid]
                rays[:, 3:] = dx * rows32[pid, 0] + dy * rows32[pid, 1] + rows32[pid, 2]
                t = (
                    self.scenes[s]
                    .cast_rays(self.o3d.core.Tensor(rays), nthreads=self.nthreads)["t_hit"]
                    .numpy()
                )
                hit = np.isfinite(t)
                if cfg.use_depth and cfg.occlusion_margin > 0:  # hidden behind an observed surface
                    z = self.depth[v, u]
                    hit &= ~((z > 0) & (z < t - np.float32(cfg.occlusion_margin)))
                pid, u, v, w, t = pid[hit], u[hit], v[hit], w[hit].astype(np.float64), t[hit]
                z_heat = self.heat[s, v, u].astype(np.float64)
                z_obs = self.depth[v, u].astype(np.float64)
                masked = (z_heat > cfg.heat_threshold) & (z_obs > 0.0)
                stats[s, :, 0] += np.bincount(pid, w, minlength=n)
                stats[s, :, 1] += np.bincount(pid, w * z_heat, minlength=n)
                if cfg.use_depth:
                    stats[s, :, 2] += np.bincount(pid, w * masked * np.abs(t - z_obs), minlength=n)
                    stats[s, :, 3] += np.bincount(pid, w * masked, minlength=n)
        return log_unary_of(stats, self.heat_total, cfg), stats


def iou_and_depth(stats: np.ndarray, heat_total: np.ndarray, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Soft IoU and mean masked depth error [m] (depth_max_error where nothing overlaps) from the sums.

    Args:
        stats: Per-particle sums (..., n_parts, n, 4): |M|, |M∩Z|, depth error sum, overlap.
        heat_total: |Z| of each part's heatmap, shape (n_parts,).
        config: Supplies iou_eps and depth_max_error.
    """
    stats = np.asarray(stats, np.float64)
    total = np.asarray(heat_total, np.float64)[:, None]
    eps = np.where(total < config.iou_eps, float(config.iou_eps), 0.0)  # undetected parts only
    union = stats[..., 0] + total - stats[..., 1] + eps
    iou = np.where(union > 0, (stats[..., 1] + eps) / np.where(union > 0, union, 1.0), 0.0)
    overlap = stats[..., 3]
    err = np.where(overlap > 0, stats[..., 2] / np.where(overlap > 0, overlap, 1.0), config.depth_max_error)
    return iou, err


def log_unary_of(stats: np.ndarray, heat_total: np.ndarray, config: Config) -> np.ndarray:
    """Log unary from the per-particle sums: the unary kernel's formula in float64 (see ``iou_and_depth``)."""
    iou, err = iou_and_depth(stats, heat_total, config)
    log_u = config.rgb_weight * np.log(np.maximum(iou, config.iou_floor))
    if config.use_depth:
        log_u = log_u - config.depth_weight * err / config.depth_sigma
    return log_u


def compare_unary(
    wbp_out: tuple[np.ndarray, np.ndarray],
    peer_out: tuple[np.ndarray, np.ndarray],
    heat_total: np.ndarray,
    config: Config,
) -> dict:
    """Largest differences between two (log unary, stats) results: IoU, mean depth error [mm], log unary."""
    (lw, sw), (lp, sp) = wbp_out, peer_out
    iw, ew = iou_and_depth(sw, heat_total, config)
    ip, ep = iou_and_depth(sp, heat_total, config)
    return {
        "max_iou_diff": float(np.max(np.abs(iw - ip))),
        "max_depth_err_diff_mm": float(1e3 * np.max(np.abs(ew - ep))) if config.use_depth else 0.0,
        "max_log_unary_diff": float(np.max(np.abs(np.asarray(lw, np.float64) - lp))),
        "n_checked": int(iw.size),
    }


def wbp_unary_of(solver, pq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """wbp's unary (``wbp.unary.compute_unary``) of pose vectors (n_parts, n, 7) in a solver's frame."""
    from wbp.unary import compute_unary

    return compute_unary(
        solver.warp_meshes,
        pq,
        solver.heatmaps.numpy(),
        solver.depth.numpy(),
        np.asarray(solver.frame.K, np.float64),
        solver.config,
        centers=solver.part_center.numpy(),
        radii=solver.part_radius.numpy(),
        bboxes=part_bboxes(solver),
        device=solver.device,
    )


# ------------------------------------------------------------------------------------------ wbp timing
def time_steps(solver, device: wp.context.Device, n: int) -> list[float]:
    """Milliseconds of n full steps (``wbp.benchutil.time_calls``)."""
    return time_calls(solver.step, device, n)


def solver_rays(solver, poses: np.ndarray) -> int:
    """Rays the unary casts for ``poses`` (n_parts, n, 4, 4) in the solver's frame (``ray_boxes``)."""
    boxes = ray_boxes(
        poses,
        solver.part_center.numpy(),
        solver.part_radius.numpy(),
        part_bboxes(solver),
        np.asarray(solver.frame.K, np.float64),
        solver.frame.width,
        solver.frame.height,
        solver.config.max_rays,
    )
    return int(boxes["n_rays"].sum())


def solver_poses(solver) -> np.ndarray:
    """The solver's current particles as 4x4 matrices, (n_parts, n_cap, 4, 4)."""
    from wbp.geometry import pq_to_matrix

    return pq_to_matrix(solver.poses.numpy().astype(np.float64))


def bench_wbp(
    models: list,
    frame,
    names: list[str],
    config: Config,
    device: wp.context.Device,
    iterations: int,
    warmup: int,
    budget_s: float = 0.0,
    compiled_before: bool = False,
) -> tuple[dict, dict[str, dict], object]:
    """Time one (object, N) on wbp (see the module docstring).

    Args:
        models: Object models of the scene.
        frame: The scene's frame.
        names: Object names.
        config: Solver settings (N, M, method).
        device: Warp device.
        iterations: Timed steps, and as many profiled steps.
        warmup: Steps before timing, after the first object-flip period (``Config.object_flip_every``
            steps, at least one: the step's and the flips' compile and graph capture fall there).
        budget_s: Skip the timing when the warm-up step time predicts more than this [s]; 0: no limit.
        compiled_before: An earlier call of this process loaded the solver's modules (Warp keeps them), so
            compile_s holds only what this one adds ("compile_scope").

    Returns:
        (fields shared by the rows of this (object, N), quantiles by stage incl. "total", the solver); the
        stage dict is empty and the solver None when the timing was skipped ("skipped" in the fields).
    """
    from wbp.solver import Solver

    def build(use_graph: bool | None = None) -> tuple[Solver, float]:
        t0 = time.perf_counter()
        s = Solver(models, frame, config, str(device), object_names=names, use_graph=use_graph)
        wp.synchronize_device(device)
        return s, time.perf_counter() - t0

    def wall_steps(s: Solver, n: int) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            s.step()
            wp.synchronize_device(device)
            out.append(time.perf_counter() - t0)
        return out

    # The first k steps reach the first object flips, whose module loads at their first call.
    k = max(1, config.object_flip_every)
    cold, cold_setup = build(use_graph=False)  # compiles (or loads) every module set-up and the steps launch
    cold_steps = wall_steps(cold, k)
    del cold
    gc.collect()
    # CUDA: the mempool delta over the solver's life; CPU: the process RSS (a delta would show the freed
    # cold solver's memory being reused, not the solver's footprint).
    mem0, mem_kind = memory_in_use(device) if device.is_cuda else (0, "")
    solver, setup_s = build()
    warm_steps = wall_steps(solver, k)  # the first captures the step's graph, the k-th the flips'
    first_s = warm_steps[0]
    capture_s = solver.capture_s or 0.0
    captures = capture_s + (solver.flip_capture_s or 0.0)
    warm_ms = time_steps(solver, device, max(1, warmup))
    compile_s = max(0.0, cold_setup + sum(cold_steps) - setup_s - (sum(warm_steps) - captures))
    n_cap = solver.n_cap
    m_eff = config.message_particles if solver.sender_idx is not None else n_cap
    shared = {
        "n_parts": solver.n_parts,
        "n_particles": config.n_particles,
        "n_capacity": n_cap,
        "message_particles": int(m_eff),
        "n_msgs": solver.joints.n_msgs,
        "graph": bool(solver.use_graph),
        "setup_s": round(setup_s, 4),
        "compile_s": round(compile_s, 4),
        "compile_scope": "modules left by earlier rows of this run" if compiled_before else "every module",
        "first_step_s": round(first_s, 4),
        "cold_setup_s": round(cold_setup, 4),
        "cold_first_step_s": round(cold_steps[0], 4),
        "cold_steps": k,
        "capture_s": round(capture_s, 4) if solver.use_graph else None,
        "flip_capture_s": round(solver.flip_capture_s, 4) if solver.flip_capture_s is not None else None,
        "rays_per_iter": solver_rays(solver, solver_poses(solver)),
        "pairs_per_iter": int(solver.joints.n_msgs * n_cap * m_eff) if config.use_messages else 0,
        "buffers_mb": round(warp_array_bytes(solver) / 2**20, 3),
    }
    predicted = statistics.median(warm_ms) * 1e-3 * 2 * iterations
    if budget_s and predicted > budget_s:
        shared["skipped"] = f"over budget (predicted {predicted:.3g} s > {budget_s:.3g} s)"
        return shared, {}, None
    # Alternate full and profiled steps so both sample the same iterations: steps get cheaper as the
    # particles converge (clamp, N = 1000, CPU: unary 400 ms at iteration 8, 265 ms from iteration 40).
    steps, flipped, prof = [], [], []
    for _ in range(iterations):
        flipped.append(solver._flip_due(solver.iteration + 1))  # the flips follow this step, in its time
        steps += time_steps(solver, device, 1)
        prof.append(solver.step_profiled())
    wp.synchronize_device(device)
    mem1, mem_kind = memory_in_use(device)
    shared.update(mem_mb=round((mem1 - mem0) / 2**20, 3), mem_kind=mem_kind, iterations=iterations)
    values = {st: quantiles([p[st] for p in prof]) for st in STAGES}
    # The object flips follow one step in object_flip_every: the total is the median of the steps without
    # them (of all steps, a third with flips, it was the 75th percentile of those), amortised_ms adds the
    # flips' median call over object_flip_every, mean_ms is the mean of every step.
    plain = [ms for ms, f in zip(steps, flipped, strict=True) if not f] or steps
    values["total"] = quantiles(plain)
    values["total"]["stage_sum_ms"] = round(sum(values[st]["median_ms"] for st in STAGES), 4)
    values["total"]["profiled_total_ms"] = round(float(np.median([p["total"] for p in prof])), 4)
    values["total"]["mean_ms"] = round(float(np.mean(steps)), 4)
    flips = [p["object_flip"] for p in prof if "object_flip" in p]
    if not flips:  # an even object_flip_every puts every flip after a full step: their excess over the median
        flips = [ms - values["total"]["median_ms"] for ms, f in zip(steps, flipped, strict=True) if f]
    flip_ms = float(np.median(flips)) if flips else None
    values["total"]["object_flip_ms"] = None if flip_ms is None else round(flip_ms, 4)
    every = solver.config.object_flip_every if solver.flip_buffers is not None else 0
    values["total"]["amortised_ms"] = round(
        values["total"]["median_ms"] + (flip_ms / every if every and flip_ms is not None else 0.0), 4
    )
    return shared, values, solver


def bench_peer(solver, cache: dict, budget_s: float, repeats: int) -> dict:
    """Time the Open3D peer unary on the solver's current particles and compare it with wbp's unary.

    Args:
        solver: A wbp solver (its scene, config and current particles).
        cache: Holds the peer (its Embree scenes) between calls for the same scene.
        budget_s: Stop repeating once the timings add up to half of this [s].
        repeats: Most timings.

    Returns:
        Row fields: quantiles, repeats, the peer's name and device, the agreement check, and
        "over_budget" (the fastest timing exceeded ``budget_s``).
    """
    if "peer" not in cache:
        t0 = time.perf_counter()
        cache["peer"] = Open3DUnary(
            solver.part_meshes,
            solver.part_center.numpy(),
            solver.part_radius.numpy(),
            part_bboxes(solver),
            solver.heatmaps.numpy(),
            solver.depth.numpy(),
            np.asarray(solver.frame.K, np.float64),
            solver.config,
        )
        cache["setup_s"] = time.perf_counter() - t0
    peer = cache["peer"]
    poses = solver_poses(solver)
    times, out = [], None
    while len(times) < max(1, repeats) and (not times or sum(times) < budget_s / 2):
        t0 = time.perf_counter()
        out = peer(poses)
        times.append(time.perf_counter() - t0)
    check = compare_unary(wbp_unary_of(solver, solver.poses.numpy()), out, peer.heat_total, solver.config)
    check = {k: round(v, 6) if isinstance(v, float) else v for k, v in check.items()}
    check["agree"] = bool(check["max_iou_diff"] <= IOU_TOL and check["max_depth_err_diff_mm"] <= DEPTH_TOL_MM)
    # wbp's unary stage on these same particles (the run's profiled median saw others: the cost falls as the
    # particles converge), and the rays they cast.
    device = wp.get_device(solver.device)
    wbp_ms = statistics.median(time_calls(solver._stage_unary, device, max(5, repeats)))
    peer_ms = quantiles([1e3 * t for t in times])
    return {
        **peer_ms,
        "wbp_unary_ms": round(wbp_ms, 4),
        "wbp_over_peer": round(wbp_ms / peer_ms["median_ms"], 6) if peer_ms["median_ms"] > 0 else None,
        "ratio": round(peer_ms["median_ms"] / wbp_ms, 3) if wbp_ms > 0 else None,
        "rays_per_iter": solver_rays(solver, poses),
        "repeats": len(times),
        "peer": f"open3d RaycastingScene (CPU, {peer.threads} threads)",
        "peer_device": device_label(wp.get_device("cpu"))[1],
        "peer_setup_s": round(cache["setup_s"], 4),
        "over_budget": bool(min(times) > budget_s),
        **check,
    }


# -------------------------------------------------------------------------------------- results files
def _plot_module():
    """The sibling benchmarks/plot_iteration.py (results file, plot, table), imported by its path."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "wbp_plot_iteration", pathlib.Path(__file__).with_name("plot_iteration.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    """The benchmark's argument parser."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add = p.add_argument
    add("--device", default="", help="Warp device (default: cuda:0 if present, else cpu)")
    add("--particles", default="", help="comma-separated N for every object (default: see the docstring)")
    add("--objects", default=",".join(OBJECTS), help="comma-separated: clamp, scene8")
    add("--iterations", type=int, default=50, help="timed steps, and as many profiled steps (default 50)")
    add("--warmup", type=int, default=None, help="steps before timing, >= 1 (default: 5 on cpu, 20 on cuda)")
    add("--message-particles", type=int, default=1000, help="M = min(N, this); 0: M = N (default 1000)")
    add("--method", default="MP+RGB-D", help="solver variant, one of wbp.localize.METHODS")
    add("--width", type=int, default=640, help="image width [px] (default 640)")
    add("--height", type=int, default=480, help="image height [px] (default 480)")
    add("--seed", type=int, default=0, help="scene and solver seed")
    add("--peer", action=argparse.BooleanOptionalAction, default=None, help="Open3D peer unary (clamp)")
    add("--peer-budget", type=float, default=60.0, help="peer seconds for one N before stopping (60)")
    add("--peer-repeats", type=int, default=3, help="peer timings per N (fewer when slow; default 3)")
    add("--budget", type=float, default=0.0, help="skip an N whose wbp timing would take longer [s]; 0: none")
    add("--out", default=str(RESULTS), help="results .json file; the plot goes next to it as .png")
    add(
        "--merge",
        action="store_true",
        help="replace only earlier rows of the same object, N and stage (default: every earlier row of this "
        "device and these settings: width, height, method, --message-particles, seed)",
    )
    add("--no-plot", action="store_true", help="do not write the PNG")
    add("--warm-cache", action="store_true", help="use the shared kernel cache (compile_s ~ a load time)")
    return p


def comma_list(flag: str, text: str, cast=str) -> list:
    """The items of a comma-separated flag value.

    Raises:
        ConfigError: An item does not convert, or is given twice.
    """
    try:
        items = [cast(t.strip()) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"{flag} must be comma-separated integers, got {text!r}") from None
    twice = sorted({str(t) for t in items if items.count(t) > 1})
    if twice:
        raise ConfigError(f"{flag}: {', '.join(twice)} given twice")
    return items


def check_args(args: argparse.Namespace) -> tuple[list[str], list[int]]:
    """Refuse out-of-range flags before anything is timed (the device is checked once Warp starts).

    Returns:
        The objects and the particle counts asked for ([]: the defaults).

    Raises:
        ConfigError: A flag is out of range, unknown or repeated; --peer without the clamp.
    """
    from wbp.localize import METHODS

    objects = comma_list("--objects", args.objects)
    unknown = [o for o in objects if o not in OBJECTS]
    if unknown or not objects:
        raise ConfigError(f"--objects: unknown {unknown}; choose from {', '.join(OBJECTS)}")
    counts = comma_list("--particles", args.particles, int)
    if counts and min(counts) < 1:
        raise ConfigError(f"--particles must be >= 1, got {args.particles!r}")
    for flag, value, low in (
        ("--iterations", args.iterations, 1),
        ("--warmup", 1 if args.warmup is None else args.warmup, 1),
        ("--message-particles", args.message_particles, 0),
        ("--width", args.width, 8),  # wbp.synth's smallest image
        ("--height", args.height, 8),
        ("--peer-repeats", args.peer_repeats, 1),
        ("--budget", args.budget, 0),
        ("--peer-budget", args.peer_budget, 0),
    ):
        if not value >= low:  # also refuses a NaN budget
            raise ConfigError(f"{flag} must be >= {low}, got {value}")
    try:  # the solver's own range (the device seed is int32), here rather than after the scene is built
        Config(seed=args.seed)
    except ConfigError as e:
        raise ConfigError(f"--seed: {e}") from None
    if args.method not in METHODS:
        raise ConfigError(f"--method: unknown {args.method!r}; choose from {', '.join(METHODS)}")
    if args.peer and "clamp" not in objects:
        raise ConfigError("--peer times the clamp's unary only: add clamp to --objects or leave --peer out")
    return objects, counts


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, write the JSON rows and the plot, print a table; returns the exit status.

    Raises:
        WbpError: A flag is out of range, the device is not available or --out cannot take the rows; all are
            found before the timing.
    """
    args = build_parser().parse_args(argv)
    objects, counts = check_args(args)
    plot = _plot_module()
    plot.check_out(args.out)
    out = pathlib.Path(args.out)
    try:
        from warp._src import build as warp_build
        from warp._src import context as warp_context
    except ImportError:  # Warp before the warp._src layout
        from warp import build as warp_build
        from warp import context as warp_context

    from wbp import quiet_warp
    from wbp.solver import available_device

    quiet_warp()
    cache, private, previous = "warm", None, wp.config.kernel_cache_dir
    started = time.time()
    try:
        if not args.warm_cache:
            if getattr(warp_context, "runtime", None) is None:
                # A private cache makes compile_s a real compile without clearing the cache other users share.
                private = tempfile.mkdtemp(prefix="wbp_bench_iteration_")
                wp.config.kernel_cache_dir = private
                cache = "fresh"
            else:
                print(
                    "note: Warp is already initialised: its kernel cache is used (compile_s is a load time)"
                )
        wp.init()
        device = wp.get_device(
            available_device(args.device or ("cuda:0" if wp.is_cuda_available() else "cpu"))
        )
        return run(args, device, cache, objects, counts, out, plot)
    except BaseException:  # an error or Ctrl-C in the timing: say where the finished rows are
        partial = out.with_suffix(".partial.json")
        if partial.is_file() and partial.stat().st_mtime >= started - 0.1:  # 0.1 s: coarse file clocks
            print(f"note: the rows finished so far are in {partial}", file=sys.stderr)
        raise
    finally:
        if private is not None:  # the modules this process loaded stay loaded; later ones use the usual cache
            shutil.rmtree(private, ignore_errors=True)
            wp.config.kernel_cache_dir = previous
            if getattr(warp_context, "runtime", None) is not None:
                warp_build.init_kernel_cache(previous)


def run(args, device, cache: str, objects: list[str], counts: list[int], out: pathlib.Path, plot) -> int:
    """The benchmark proper (``main`` after the checks and the kernel cache): time, write, plot, print."""
    from wbp.localize import method_config

    dev_row, dev_name = device_label(device)
    if counts:
        plan = {o: counts for o in objects}
    else:
        plan = {o: CPU_PARTICLES[o] if device.is_cpu else CUDA_PARTICLES for o in objects}
    warmup = args.warmup if args.warmup is not None else (5 if device.is_cpu else 20)
    use_peer = args.peer is not False and "clamp" in objects
    if use_peer:
        try:
            import open3d  # noqa: F401
        except ImportError as e:
            if args.peer:
                print(f"note: --peer asked for, but open3d does not import ({e}): no peer rows")
            use_peer = False

    print(
        f"{dev_row} ({dev_name}), warp {wp.config.version}, kernel cache {cache}, {args.width}x{args.height}"
    )
    base = {
        "device": dev_row,
        "device_name": dev_name,
        "warp": wp.config.version,
        "width": args.width,
        "height": args.height,
        "method": args.method,
        "message_cap": args.message_particles,
        "seed": args.seed,
        "cache": cache,
        "warmup": warmup,
    }
    rows: list[dict] = []
    partial = out.with_suffix(".partial.json")
    for obj in objects:
        t0 = time.perf_counter()
        models, frame, names = build_scene(obj, args.width, args.height, args.seed, str(device))
        print(f"{obj}: {len(names)} object(s), scene built in {time.perf_counter() - t0:.2f} s")
        over, peer_over, peer_cache, last_peer = False, False, {}, None
        for n in plan[obj]:
            cfg = method_config(args.method, Config(n_particles=n, seed=args.seed))
            m = min(n, args.message_particles)
            cfg = dataclasses.replace(cfg, message_particles=m if m < cfg.n_capacity else 0)
            head = {**base, "object": obj, "n_particles": n, "max_rays": cfg.max_rays}
            head["load_avg_1min"] = round(os.getloadavg()[0], 2)  # other work on the host skews CPU rows
            skipped = {
                "median_ms": None,
                "iterations": 0,
                "graph": bool(device.is_cuda),
                "message_particles": cfg.message_particles or cfg.n_capacity,  # bench_wbp's M
            }
            if over:
                rows += [
                    {**head, **skipped, "stage": st, "skipped": "over budget"} for st in (*STAGES, "total")
                ]
                continue
            t0 = time.perf_counter()
            compiled = any("compile_scope" in r for r in rows)  # an earlier bench_wbp of this run
            shared, values, solver = bench_wbp(
                models, frame, names, cfg, device, args.iterations, warmup, args.budget, compiled
            )
            if solver is None:
                over = True
                rows += [{**head, **shared, **skipped, "stage": st} for st in (*STAGES, "total")]
                print(f"  N={n}: {shared['skipped']}")
                continue
            rows += [{**head, **shared, "stage": st, **values[st]} for st in (*STAGES, "total")]
            total = values["total"]["median_ms"]
            took = time.perf_counter() - t0
            print(f"  N={n} M={shared['message_particles']}: {total:.3f} ms per iteration ({took:.1f} s)")
            if use_peer and obj == "clamp":
                peer_head = {
                    **head,
                    "n_parts": shared["n_parts"],
                    "message_particles": shared["message_particles"],
                    "graph": False,
                    "stage": "unary_peer",
                    "rays_per_iter": shared["rays_per_iter"],
                    "wbp_unary_run_ms": values["unary"]["median_ms"],
                }
                predicted = last_peer[1] * n / last_peer[0] if last_peer else 0.0
                if peer_over or predicted > args.peer_budget:
                    why = "over budget"
                    if not peer_over:
                        why += f" (predicted {predicted:.3g} s > {args.peer_budget:.3g} s)"
                    rows.append({**peer_head, "median_ms": None, "iterations": 0, "skipped": why})
                    peer_over = True
                else:
                    peer = bench_peer(solver, peer_cache, args.peer_budget, args.peer_repeats)
                    peer_over = peer.pop("over_budget")
                    last_peer = (n, peer["median_ms"] * 1e-3)
                    rows.append({**peer_head, **peer, "iterations": peer["repeats"]})
                    agree = f"agrees {peer['agree']} (max IoU diff {peer['max_iou_diff']:.4f})"
                    print(
                        f"    peer {peer['median_ms']:.1f} ms, wbp's unary on the same particles "
                        f"{peer['wbp_unary_ms']:.3f} ms (wbp/peer {peer['wbp_over_peer']}); {agree}"
                    )
            partial.parent.mkdir(parents=True, exist_ok=True)  # a run cut short keeps the N it finished
            partial.write_text(json.dumps(rows, indent=2) + "\n")
            del solver
            gc.collect()

    merged = plot.write_rows(rows, out, merge=args.merge)
    partial.unlink(missing_ok=True)
    print(f"wrote {len(rows)} rows to {out}")
    if not args.no_plot:
        png = out.with_suffix(".png")
        try:
            plot.plot_rows(merged, png)
            print(f"wrote {png}")
        except ImportError as e:  # a device machine without matplotlib: plot later with plot_iteration.py
            print(f"note: no plot ({e})")
    print(plot.format_table(rows))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except WbpError as e:
        print(f"bench_iteration.py: error: {e}", file=sys.stderr)
        sys.exit(2)
