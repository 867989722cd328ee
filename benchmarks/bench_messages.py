"""Benchmark of the fused message kernel: directed messages for the clamp (a chain of 3 joints, 6 messages).

The clamp model is wbp/assets/tools/clamp/clamp.urdf when present, else a synthetic 4-part chain with the
same joint types (fixed, prismatic, fixed). Particles are the model's forward kinematics at random joint
values, perturbed by 5 mm / 0.05 rad per part. For each particle count N, every message at every receiver
particle is computed against all N senders (full mode: n_msgs * N * N pairs per launch); the first launch
(kernel compile or cache load) is reported apart from the median over the repeats.

Launch shapes (kernels/messages.py): ``thread`` (one thread per receiver particle; the CPU default) and
``tiled`` (split-sender, ``block_dim`` lanes per receiver; the CUDA default). On CPU only ``thread`` is
timed unless asked: Warp runs one lane per block there, so ``tiled`` is the same loop.

Rows {"device", "device_name", "method", "n_msgs", "n_particles", "median_ms", "pairs_per_s", "compile_s",
"repeats"} go to benchmarks/results/messages.json (or --out), replacing earlier rows of the same device and
model.

Usage: python benchmarks/bench_messages.py [--devices cpu,cuda:0] [--sizes 300,1000] [--methods thread,tiled]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import numpy as np
import trimesh
import warp as wp

from wbp import quiet_warp
from wbp.benchutil import device_name, merge_rows
from wbp.geometry import matrix_to_pq
from wbp.messages import DEFAULT_BLOCK_DIM, JointArrays, launch_messages
from wbp.model import Joint, ObjectModel, Part
from wbp.types import JointType

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLAMP = ROOT / "wbp" / "assets" / "tools" / "clamp" / "clamp.urdf"
RESULTS = ROOT / "benchmarks" / "results" / "messages.json"
SIGMA_T, SIGMA_R = 0.01, 0.1


def clamp_model() -> ObjectModel:
    """The clamp: loaded from its URDF, or a synthetic chain of the same joint types without it."""
    if CLAMP.is_file():
        from wbp.io import load_object

        return load_object(CLAMP)
    mesh = trimesh.creation.box(extents=(0.1, 0.02, 0.02))
    parts = [
        Part(f"part{k}", mesh, mesh.vertices.copy(), np.zeros(3), 0.06, mesh.bounds.copy()) for k in range(4)
    ]
    offset = np.eye(4)
    offset[:3, 3] = [0.05, 0.0, 0.0]
    x = np.array([1.0, 0.0, 0.0])
    joints = [
        Joint("top", JointType.FIXED, 0, 1, offset, x, 0.0, 0.0),
        Joint("bottom", JointType.PRISMATIC, 0, 2, offset, x, 0.0, 0.2),
        Joint("handle", JointType.FIXED, 2, 3, offset, x, 0.0, 0.0),
    ]
    return ObjectModel("clamp", parts, joints)


def random_rotations(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """n rotation matrices with Gaussian axis-angle vectors (std sigma rad per component)."""
    w = rng.normal(scale=sigma, size=(n, 3))
    angle = np.linalg.norm(w, axis=1, keepdims=True)
    k = w / np.maximum(angle, 1e-12)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - np.swapaxes(K, 1, 2)
    s, c = np.sin(angle)[:, :, None], np.cos(angle)[:, :, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def particles(model: ObjectModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n_parts, n, 7) float32 pose vectors: forward kinematics at random joint values, perturbed per part."""
    base = np.eye(4)
    base[:3, 3] = [0.0, 0.0, 0.6]
    poses = np.zeros((len(model.parts), n, 4, 4))
    for i in range(n):
        fk = model.part_poses(base, model.random_joint_values(rng))
        for p, part in enumerate(model.parts):
            poses[p, i] = fk[part.name]
    flat = poses.reshape(-1, 4, 4)
    flat[:, :3, :3] = flat[:, :3, :3] @ random_rotations(rng, len(flat), 0.05)
    flat[:, :3, 3] += rng.normal(scale=0.005, size=(len(flat), 3))
    return matrix_to_pq(poses).astype(np.float32)


def bench(
    device: str, n: int, method: str, repeats: int, model: ObjectModel, rng: np.random.Generator
) -> dict:
    """Time the full-mode message launch for N = n particles on one device and launch shape."""
    joints = JointArrays.from_models([model], device=device)
    pose = wp.array(particles(model, n, rng), dtype=wp.transform, device=device)
    log_unary = wp.array(rng.uniform(-5.0, 0.0, size=(joints.n_parts, n)).astype(np.float32), device=device)
    log_msg = wp.zeros((joints.n_msgs, n), dtype=float, device=device)
    tiled = method == "tiled"

    def launch() -> None:
        launch_messages(joints, pose, log_unary, SIGMA_T, SIGMA_R, log_msg, device=device, tiled=tiled)

    t0 = time.perf_counter()
    launch()
    wp.synchronize_device(device)
    compile_s = time.perf_counter() - t0

    # Launches per timed batch: enough for ~20 ms, so launch overhead does not dominate small problems.
    t0 = time.perf_counter()
    launch()
    wp.synchronize_device(device)
    once = time.perf_counter() - t0
    inner = max(1, min(1000, int(0.02 / max(once, 1e-6))))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            launch()
        wp.synchronize_device(device)
        times.append((time.perf_counter() - t0) / inner)
    median = statistics.median(times)
    dev = wp.get_device(device)
    return {
        "device": dev.alias,
        "device_name": device_name(dev),
        "method": method if not tiled else f"tiled{DEFAULT_BLOCK_DIM}",
        "n_msgs": joints.n_msgs,
        "n_particles": n,
        "median_ms": round(median * 1e3, 4),
        "pairs_per_s": float(f"{joints.n_msgs * n * n / median:.4g}"),
        "compile_s": round(compile_s, 4),
        "repeats": repeats,
    }


def main() -> None:
    """Run the benchmark and write the JSON rows."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--devices", default=None, help="comma-separated devices (default: cpu and cuda:0 if present)"
    )
    parser.add_argument(
        "--sizes", default=None, help="particle counts N (default: CPU 300,1000; CUDA up to 100000)"
    )
    parser.add_argument("--methods", default=None, help="thread,tiled (default: thread on CPU, both on CUDA)")
    parser.add_argument(
        "--out", default=str(RESULTS), help=f"results file (default: {RESULTS.relative_to(ROOT)})"
    )
    parser.add_argument(
        "--repeats", type=int, default=None, help="timed batches per size (default: 10; 3 for N >= 1e5)"
    )
    args = parser.parse_args()

    quiet_warp()
    wp.init()
    devices = (
        args.devices.split(",") if args.devices else ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    )
    model = clamp_model()
    rows = []
    for device in devices:
        is_cuda = wp.get_device(device).is_cuda
        sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else (
            [300, 1000, 10000, 100000] if is_cuda else [300, 1000]
        )  # fmt: skip
        methods = (
            args.methods.split(",") if args.methods else (["tiled", "thread"] if is_cuda else ["thread"])
        )
        for method in methods:
            for n in sizes:
                repeats = args.repeats or (3 if n >= 100000 else 10)
                row = bench(device, n, method, repeats, model, np.random.default_rng(0))
                print(json.dumps(row))
                rows.append(row)

    merge_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
