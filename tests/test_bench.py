"""Tests of benchmarks/bench_iteration.py and ``wbp bench``: rows, ray boxes, the Open3D peer unary."""

import importlib.util
import json
import pathlib

import numpy as np
import pytest

from wbp.geometry import pq_to_matrix

ROOT = pathlib.Path(__file__).resolve().parents[1]
STAGES = ("augment", "unary", "messages", "resample", "total")


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"wbp_test_{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load("bench_iteration")


def test_benchmark_rows_schema_and_stage_sum(tmp_path):
    """A tiny CPU run writes schema-conforming stage rows (the total row carries the sum of the stage
    medians), merges, plots."""
    out = tmp_path / "iteration.json"
    other = {
        "device": "NVIDIA Test GPU",
        "object": "clamp",
        "n_particles": 300,
        "stage": "total",
        "median_ms": 1.0,
    }
    stale = {"device": "cpu", "object": "clamp", "n_particles": 999, "stage": "total", "median_ms": 1.0}
    out.write_text(json.dumps([other, stale]))
    argv = [
        "--device",
        "cpu",
        "--objects",
        "clamp",
        "--particles",
        "32",
        "--iterations",
        "5",
        "--warmup",
        "1",
    ]
    argv += ["--width", "160", "--height", "120", "--no-peer", "--warm-cache", "--out", str(out)]
    assert bench.main(argv) == 0

    rows = json.loads(out.read_text())
    assert other in rows and stale not in rows
    mine = [r for r in rows if r["device"] == "cpu"]
    assert sorted(r["stage"] for r in mine) == sorted(STAGES)
    types = {"device": str, "object": str, "n_particles": int, "stage": str, "median_ms": float}
    types |= {"message_particles": int, "n_parts": int, "iterations": int, "graph": bool}
    for r in mine:
        for key, kind in types.items():
            assert isinstance(r[key], kind), (key, r[key])
        assert (r["object"], r["n_particles"], r["message_particles"], r["n_parts"]) == ("clamp", 32, 32, 4)
        assert r["iterations"] == 5 and r["graph"] is False
        assert 0.0 <= r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]
        assert r["rays_per_iter"] > 0 and r["pairs_per_iter"] == 6 * 32 * 32  # clamp: 3 joints, 6 messages
    by_stage = {r["stage"]: r for r in mine}
    total = by_stage["total"]
    stage_sum = sum(by_stage[s]["median_ms"] for s in STAGES[:-1])
    assert total["stage_sum_ms"] == pytest.approx(stage_sum, abs=1e-3)
    # How close the stage sum comes to the full step is a measurement (benchmarks/), not a test: under load
    # the two timed passes differ by more than any fixed bound.
    assert by_stage["unary"]["median_ms"] > 0.0 and total["median_ms"] > 0.0
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_write_rows_merge(tmp_path):
    """--merge replaces only rows of the same (device, object, N); the default replaces the device's rows."""
    plot = _load("plot_iteration")
    path = tmp_path / "rows.json"

    def row(device, n, ms):
        return {"device": device, "object": "clamp", "n_particles": n, "stage": "total", "median_ms": ms}

    plot.write_rows([row("gpu", 300, 1.0), row("gpu", 1000, 2.0), row("cpu", 300, 3.0)], path)
    merged = plot.write_rows([row("gpu", 300, 9.0)], path, merge=True)
    assert merged == [row("gpu", 1000, 2.0), row("cpu", 300, 3.0), row("gpu", 300, 9.0)]
    assert plot.write_rows([row("gpu", 30, 5.0)], path) == [row("cpu", 300, 3.0), row("gpu", 30, 5.0)]
    assert json.loads(path.read_text()) == [row("cpu", 300, 3.0), row("gpu", 30, 5.0)]


@pytest.mark.parametrize("max_rays", [0, 7, 32])
def test_ray_cells_tile_the_box(rng, max_rays):
    """The peer's rays tile each particle's pixel box once (weights sum to its area) within the cell bound."""
    n_parts, n, W, H = 3, 60, 96, 72
    K = np.array([[80.0, 0.0, W / 2], [0.0, 80.0, H / 2], [0.0, 0.0, 1.0]])
    centers, radii = rng.normal(scale=0.01, size=(n_parts, 3)), rng.uniform(0.02, 0.08, n_parts)
    half = radii[:, None] * np.array(
        [[0.55, 0.3, 0.05], [0.4, 0.4, 0.4], [0.57, 0.05, 0.05]]
    )  # flat, cube, rod
    bboxes = np.stack([centers - half, centers + half], axis=1)
    # Random orientations; positions across the view, some reaching or behind the near plane.
    lo, hi = np.array([-0.3, -0.2, -0.05]), np.array([0.3, 0.2, 0.5])
    pq = np.concatenate([rng.uniform(lo, hi, (n_parts, n, 3)), rng.normal(size=(n_parts, n, 4))], axis=-1)
    boxes = bench.ray_boxes(pq_to_matrix(pq), centers, radii, bboxes, K, W, H, max_rays)
    seen = boxes["bw"] * boxes["bh"] > 0  # an empty box may lie off the image
    assert (boxes["bw"] >= 0).all() and (boxes["bh"] >= 0).all() and seen.any() and not seen.all()
    assert (boxes["u0"] >= 0).all() and (boxes["u0"] + boxes["bw"] <= W)[seen].all()
    assert (boxes["v0"] >= 0).all() and (boxes["v0"] + boxes["bh"] <= H)[seen].all()
    if max_rays:  # kernels/unary.py: at most (4 S)^2 cells, one per pixel within an S x S box
        assert (boxes["cols"] <= 4 * max_rays).all() and (boxes["rows"] <= 4 * max_rays).all()
        small = (boxes["bw"] <= max_rays) & (boxes["bh"] <= max_rays)
        assert (boxes["kx"][small] == 1).all() and (boxes["ky"][small] == 1).all() and not small.all()
    for s in range(n_parts):
        box = {k: v[s] for k, v in boxes.items()}
        pid, u, v, wgt = bench.cell_rays(box, np.arange(n))
        np.testing.assert_array_equal(np.bincount(pid, wgt, minlength=n), box["bw"] * box["bh"])
        assert (u >= box["u0"][pid]).all() and (u < box["u0"][pid] + box["bw"][pid]).all()
        assert (v >= box["v0"][pid]).all() and (v < box["v0"][pid] + box["bh"][pid]).all()
        if max_rays == 0:
            assert (wgt == 1).all()


def test_ray_box_known_cases():
    """A centred sphere gets half-width f r / sqrt(z^2 - r^2); a camera-facing cube its front face's box."""
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    pose = np.eye(4)[None, None].copy()
    pose[..., 2, 3] = 0.5
    pad = 1 + 1e-4
    # Sphere inside a cube of half-size 0.12: the sphere's box is the tighter one.
    r, cube = 0.1, np.array([[[-0.12] * 3, [0.12] * 3]])
    boxes = bench.ray_boxes(pose, np.zeros((1, 3)), np.array([r]), cube, K, 100, 80, 0)
    half = 100.0 * r * pad / np.sqrt(0.25 - (r * pad) ** 2)
    assert (boxes["u0"][0, 0], boxes["v0"][0, 0]) == (np.floor(50 - half), np.floor(40 - half))
    assert boxes["bw"][0, 0] == np.ceil(50 + half) - np.floor(50 - half)
    assert boxes["bh"][0, 0] == np.ceil(40 + half) - np.floor(40 - half)
    # Cube of half-size 0.05 inside a large sphere: the front face at z = 0.45 spans f h / 0.45.
    h, cube = 0.05, np.array([[[-0.05] * 3, [0.05] * 3]])
    boxes = bench.ray_boxes(pose, np.zeros((1, 3)), np.array([0.2]), cube, K, 100, 80, 8)
    half = 100.0 * h / (0.5 - h)
    assert (boxes["u0"][0, 0], boxes["v0"][0, 0]) == (np.floor(50 - half), np.floor(40 - half))
    assert boxes["bw"][0, 0] == np.ceil(50 + half) - np.floor(50 - half)
    # Its image area is about (2 f h / z)^2 at the centre: k = ceil(sqrt(A) / S) along both axes.
    k = np.ceil(100.0 * 2 * h / 0.5 / 8)
    assert boxes["kx"][0, 0] == boxes["ky"][0, 0] == k


@pytest.mark.parametrize(("max_rays", "occlusion"), [(8, 0.0), (32, 0.0), (32, 0.01)])
def test_peer_unary_matches_wbp(rng, max_rays, occlusion):
    """The Open3D peer's IoU, depth error and log unary match wbp's kernel on clamp particles near and far
    (also with the occlusion-aware mask and the undetected-part IoU)."""
    pytest.importorskip("open3d")
    from wbp.render import build_warp_mesh
    from wbp.synth import SynthConfig, generate_scene, tool_model
    from wbp.types import Config
    from wbp.unary import compute_unary

    result = generate_scene(3, SynthConfig(tools=("clamp",), width=160, height=120), "cpu")
    frame, parts = result.scene.frame, tool_model("clamp").parts
    heat = np.stack([frame.heatmaps["clamp"][p.name] for p in parts])
    gt = np.stack([result.scene.gt["clamp"][p.name] for p in parts])
    n = 12
    poses = np.repeat(gt[:, None], n, axis=1)
    poses[..., :3, 3] += rng.normal(size=poses[..., :3, 3].shape) * np.linspace(0.0, 0.05, n)[None, :, None]
    heat[-1] = 0.0  # one part undetected (iou_eps applies to it)
    t = gt[:, :3, 3]  # the last particle of each part 4 cm farther along its ray: behind the observed surface
    poses[:, -1, :3, 3] = t * (1.0 + 0.04 / np.linalg.norm(t, axis=1, keepdims=True))
    config = Config(max_rays=max_rays, occlusion_margin=occlusion, iou_eps=5.0 if occlusion else 0.0)
    centers = np.array([p.center for p in parts])
    radii = np.array([p.radius for p in parts])
    bboxes = np.stack([p.bbox for p in parts])
    meshes = [build_warp_mesh(p.mesh, "cpu") for p in parts]
    kw = {"centers": centers, "radii": radii, "bboxes": bboxes}
    wbp_out = compute_unary(meshes, poses, heat, frame.depth, frame.K, config, **kw)
    peer = bench.Open3DUnary(
        [p.mesh for p in parts], centers, radii, bboxes, heat, frame.depth, frame.K, config
    )
    peer_out = peer(poses)
    assert wbp_out[1][:, 0, 0].min() > 0  # the true poses are seen: the comparison covers real overlaps
    iou_w, err_w = bench.iou_and_depth(wbp_out[1], peer.heat_total, config)
    iou_p, err_p = bench.iou_and_depth(peer_out[1], peer.heat_total, config)
    np.testing.assert_allclose(iou_p, iou_w, atol=bench.IOU_TOL)
    np.testing.assert_allclose(err_p, err_w, atol=1e-3 * bench.DEPTH_TOL_MM)
    np.testing.assert_allclose(peer_out[0], wbp_out[0], atol=0.1)
    if occlusion:  # some particles were really hidden in part: the comparison covers the occlusion test
        plain = compute_unary(meshes, poses, heat, frame.depth, frame.K, Config(max_rays=max_rays), **kw)
        assert np.any(plain[1][..., 0] > wbp_out[1][..., 0])


def test_wbp_bench_command_line():
    """``wbp bench`` parses its options into the benchmark's command line and dispatches to run_bench."""
    from wbp.apps.bench_cmd import bench_argv, run_bench
    from wbp.apps.cli import build_parser

    options = "--device cpu --particles 300,1000 --objects clamp --iterations 7 --out x.json".split()
    args = build_parser().parse_args(["bench", *options, "--no-peer"])
    assert args.func is run_bench
    assert bench_argv(args) == [*options, "--no-peer"]
    assert bench.build_parser().parse_args(bench_argv(args)).iterations == 7
