"""Tests of benchmarks/bench_iteration.py and ``wbp bench``: rows, ray boxes, the Open3D peer unary."""

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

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
    stale |= {"width": 160, "height": 120, "method": "MP+RGB-D"}  # this run's settings
    # another CPU model's row stays (it went before the model was in the key); a row naming none goes
    elsewhere = {**stale, "device_name": "Another CPU model"}
    other_size = {**stale, "width": 320, "height": 240}  # other settings: kept
    out.write_text(json.dumps([other, stale, elsewhere, other_size]))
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
    assert other in rows and elsewhere in rows and other_size in rows and stale not in rows
    mine = [r for r in rows if r["device"] == "cpu" and r not in (elsewhere, other_size)]
    assert sorted(r["stage"] for r in mine) == sorted(STAGES)
    types = {"device": str, "object": str, "n_particles": int, "stage": str, "median_ms": float}
    types |= {"message_particles": int, "n_parts": int, "iterations": int, "graph": bool}
    types |= {"message_cap": int, "seed": int, "width": int, "height": int, "method": str}
    for r in mine:
        for key, kind in types.items():
            assert isinstance(r[key], kind), (key, r[key])
        assert (r["object"], r["n_particles"], r["message_particles"], r["n_parts"]) == ("clamp", 32, 32, 4)
        assert r["iterations"] == 5 and r["graph"] is False and (r["message_cap"], r["seed"]) == (1000, 0)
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


def test_total_leaves_the_object_flips_out_and_amortises_them(tmp_path, monkeypatch):
    """The total is the median of the full steps no object flips follow (of all of them, one in three with
    flips, it was their 75th percentile), amortised_ms adds the flips' median call over object_flip_every;
    here with step times made up: 10 ms a plain step, 100 ms one the flips follow."""
    from wbp.benchutil import time_calls

    def made_up(solver, device, n):
        time_calls(solver.step, device, n)
        return [100.0 if solver.flip_iteration == solver.iteration else 10.0]

    monkeypatch.setattr(bench, "time_steps", made_up)
    out = tmp_path / "rows.json"
    argv = [
        "--device",
        "cpu",
        "--objects",
        "clamp",
        "--particles",
        "16",
        "--iterations",
        "9",
        "--warmup",
        "1",
    ]
    argv += ["--width", "96", "--height", "72", "--no-peer", "--warm-cache", "--no-plot", "--out", str(out)]
    assert bench.main(argv) == 0
    (total,) = [r for r in json.loads(out.read_text()) if r["stage"] == "total"]
    assert total["median_ms"] == 10.0 and total["p90_ms"] == 10.0
    assert total["object_flip_ms"] > 0.0
    assert total["amortised_ms"] == pytest.approx(10.0 + total["object_flip_ms"] / 3, abs=1e-3)
    assert total["mean_ms"] == pytest.approx((6 * 10.0 + 3 * 100.0) / 9)  # 9 full steps, 3 with flips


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


def test_hash_matches_numpy_twin(device, rng):
    """The kernels' ``hash_u32`` equals the NumPy twin on random and edge 32-bit inputs."""
    import warp as wp

    from wbp.kernels.common import hash_u32

    @wp.kernel
    def hash_all(x: wp.array(dtype=wp.uint32), out: wp.array(dtype=wp.uint32)):
        i = wp.tid()
        out[i] = hash_u32(x[i])

    x = np.concatenate([[0, 1, 0xFFFFFFFF, 0x80000000], rng.integers(0, 2**32, 4096)]).astype(np.uint32)
    out = wp.zeros(len(x), dtype=wp.uint32, device=device)
    wp.launch(hash_all, dim=len(x), inputs=[wp.array(x, dtype=wp.uint32, device=device)], outputs=[out],
              device=device)  # fmt: skip
    np.testing.assert_array_equal(out.numpy(), bench.hash_u32(x))
    assert len(np.unique(bench.hash_u32(np.arange(1 << 16)))) == 1 << 16  # a bijection: no collisions


def test_jittered_cell_pixels_uniform(rng):
    """``cell_rays`` with jitter draws each cell's pixel uniformly from the cell (chi-square over the 5 x 3
    pixels of full cells and the 2 x 3 of the border cells, over seeds), independently of the centre pixel."""
    box = {k: np.array([v]) for k, v in dict(u0=3, v0=7, bw=5 * 9 + 2, bh=3 * 11, kx=5, ky=3).items()}
    box |= {"cols": np.array([10]), "rows": np.array([11])}
    box["n_rays"] = box["cols"] * box["rows"]
    counts = {}
    for seed in rng.integers(0, 2**31, 40):
        pid, u, v, w = bench.cell_rays(box, np.array([0]), int(rng.integers(0, 18)), int(seed), True)
        col, row = (u - 3) // 5, (v - 7) // 3
        for full in (True, False):
            on = (col < 9) == full
            key = (5, 3) if full else (2, 3)
            du, dv = u[on] - 3 - 5 * col[on], v[on] - 7 - 3 * row[on]
            assert (du < key[0]).all() and (dv < key[1]).all() and (w[on] == key[0] * key[1]).all()
            counts.setdefault(key, []).append(np.bincount(du * key[1] + dv, minlength=key[0] * key[1]))
    for (cw, ch), c in counts.items():
        c = np.sum(c, axis=0)
        expected = c.sum() / (cw * ch)
        chi2 = ((c - expected) ** 2 / expected).sum()
        dof = cw * ch - 1  # bound: p < 2e-5 for a uniform draw; a wrong draw (say, half the cell) is far off
        assert chi2 < dof + 8.0 * np.sqrt(2.0 * dof), (cw, ch, c)


@pytest.mark.parametrize("jitter", [False, True])
def test_capped_sums_match_cell_reference(device, rng, jitter):
    """Capped (S = 8) sums equal a float64 reference that reads full-resolution renders at the pixels of
    ``cell_rays`` with the cells' weights: the kernel casts the rays the replica says, centre or jittered
    (up to one grazing ray of one particle that Warp and trimesh decide differently)."""
    import trimesh
    from reference import raycast_reference

    from wbp.geometry import bounding_box, bounding_sphere
    from wbp.types import Config
    from wbp.unary import compute_unary

    W, H, max_rays, seed = 120, 90, 8, int(rng.integers(0, 2**31))
    K = np.array([[140.0, 0.0, W / 2 + 0.3], [0.0, 142.0, H / 2 - 0.2], [0.0, 0.0, 1.0]])
    meshes = [
        trimesh.creation.box(extents=rng.uniform(0.03, 0.08, 3)),
        trimesh.creation.cylinder(radius=rng.uniform(0.005, 0.015), height=rng.uniform(0.08, 0.15)),
    ]
    n = 4
    poses = np.zeros((2, n, 4, 4))
    for s in range(2):
        for i in range(n):
            q = rng.normal(size=4)
            poses[s, i] = pq_to_matrix(
                np.concatenate([[*rng.uniform(-0.04, 0.04, 2), rng.uniform(0.2, 0.4)], q])
            )
    heat = rng.uniform(0.0, 1.0, (2, H, W)).astype(np.float32)
    depth = np.where(rng.random((H, W)) < 0.8, rng.uniform(0.15, 0.45, (H, W)), 0.0).astype(np.float32)
    config = Config(max_rays=max_rays, ray_jitter=jitter, occlusion_margin=0.02)
    spheres = [bounding_sphere(m.vertices) for m in meshes]
    centers, radii = np.array([c for c, _ in spheres]), np.array([r for _, r in spheres])
    bboxes = np.stack([bounding_box(m.vertices) for m in meshes])
    import warp as wp

    wmeshes = [
        wp.Mesh(
            points=wp.array(m.vertices.astype(np.float32), dtype=wp.vec3, device=device),
            indices=wp.array(m.faces.astype(np.int32).ravel(), dtype=int, device=device),
        )
        for m in meshes
    ]
    _, stats = compute_unary(
        wmeshes, poses, heat, depth, K, config, centers=centers, radii=radii, bboxes=bboxes, seed=seed
    )
    boxes = bench.ray_boxes(poses, centers, radii, bboxes, K, W, H, max_rays)
    assert (
        boxes["kx"] * boxes["ky"] > 1
    ).sum() >= n  # most particles are capped (a part seen end-on may not)
    ref = np.zeros((2, n, 4))
    moved = 0
    for s in range(2):
        box = {k: v[s] for k, v in boxes.items()}
        pid, u, v, w = bench.cell_rays(box, np.arange(n), s, seed, jitter)
        centre = bench.cell_rays(box, np.arange(n))
        moved += np.sum((u != centre[1]) | (v != centre[2]))
        for i in range(n):
            z, label = raycast_reference([meshes[s]], [poses[s, i]], K, W, H)
            on = pid == i
            ui, vi, wi = u[on], v[on], w[on].astype(np.float64)
            zr, zo, hz = z[vi, ui], depth[vi, ui].astype(np.float64), heat[s, vi, ui].astype(np.float64)
            mask = (label[vi, ui] == 0) & ~((zo > 0) & (zo < zr - 0.02))
            both = mask & (hz > 0.5) & (zo > 0)
            ref[s, i] = (
                (wi * mask).sum(),
                (wi * mask * hz).sum(),
                (wi * both * np.abs(zr - zo)).sum(),
                (wi * both).sum(),
            )
    assert ref[..., 0].min() > 0
    assert (moved > 0) == jitter  # the jitter moves rays off the cell centres, and only with it on
    close = np.isclose(stats, ref, rtol=1e-4, atol=1e-4).all(axis=-1)
    bad = np.argwhere(~close)
    assert len(bad) <= 1, f"{len(bad)} particles differ: {bad.tolist()}"
    for s, i in bad:  # one grazing ray: |M| by at most one cell's weight
        assert abs(stats[s, i, 0] - ref[s, i, 0]) <= boxes["kx"][s, i] * boxes["ky"][s, i]


def test_ray_box_known_cases():
    """A centred sphere gets half-width f r / sqrt(z^2 - r^2); a camera-facing cube its front face's box."""
    # OpenCV's K: the optical axis meets the image at (50, 40) in the boxes' pixel-area coordinates.
    K = np.array([[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]])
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


@pytest.mark.parametrize(
    ("max_rays", "occlusion", "jitter"),
    [(8, 0.0, False), (32, 0.0, False), (32, 0.01, False), (8, 0.0, True)],
)
def test_peer_unary_matches_wbp(rng, max_rays, occlusion, jitter):
    """The Open3D peer's IoU, depth error and log unary match wbp's kernel on clamp particles near and far
    (also with the occlusion-aware mask and the undetected-part IoU, and with jittered cells)."""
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
    config = Config(
        max_rays=max_rays, occlusion_margin=occlusion, iou_eps=5.0 if occlusion else 0.0, ray_jitter=jitter
    )
    seed = int(rng.integers(0, 2**31))
    centers = np.array([p.center for p in parts])
    radii = np.array([p.radius for p in parts])
    bboxes = np.stack([p.bbox for p in parts])
    meshes = [build_warp_mesh(p.mesh, "cpu") for p in parts]
    kw = {"centers": centers, "radii": radii, "bboxes": bboxes}
    wbp_out = compute_unary(meshes, poses, heat, frame.depth, frame.K, config, seed=seed, **kw)
    peer = bench.Open3DUnary(
        [p.mesh for p in parts], centers, radii, bboxes, heat, frame.depth, frame.K, config, seed=seed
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


TINY = "--device cpu --objects clamp --particles 8 --iterations 2 --warmup 1 --width 64 --height 48".split()
TINY += ["--no-peer", "--warm-cache"]


def _no_timing(monkeypatch):
    """Make any scene build or timing of ``bench`` fail the test: a refusal must come before them."""

    def timed(*args, **kwargs):
        raise AssertionError("the benchmark ran before refusing")

    monkeypatch.setattr(bench, "build_scene", timed)
    monkeypatch.setattr(bench, "bench_wbp", timed)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--device", "gpu"], "device 'gpu' is not available"),
        (["--width", "0"], "--width must be >= 8"),
        (["--height", "-10"], "--height must be >= 8"),
        (["--message-particles", "-5"], "--message-particles must be >= 0"),
        (["--warmup", "0"], "--warmup must be >= 1"),
        (["--warmup", "-1"], "--warmup must be >= 1"),
        (["--iterations", "0"], "--iterations must be >= 1"),
        (["--seed", "-1"], "--seed: seed must be in"),
        (["--seed", str(2**30 + 1)], "--seed: seed must be in"),
        (["--particles", "20,20"], "--particles: 20 given twice"),
        (["--particles", "20,x"], "--particles must be comma-separated integers"),
        (["--objects", "clamp,clamp"], "--objects: clamp given twice"),
        (["--budget", "-1"], "--budget must be >= 0"),
        (["--peer-budget", "-1"], "--peer-budget must be >= 0"),
        (["--method", "nope"], "--method: unknown"),
        (["--objects", "scene8", "--peer"], "--peer times the clamp's unary only"),
    ],
)
def test_bad_flags_refused_before_timing(tmp_path, monkeypatch, extra, message):
    """Out-of-range, unknown or repeated flags, and an unavailable device, are one-line errors (WbpError)
    raised before any scene is built; nothing is written."""
    from wbp.types import WbpError

    _no_timing(monkeypatch)
    out = tmp_path / "rows.json"
    with pytest.raises(WbpError, match=message.replace("+", r"\+")):
        bench.main([*TINY, "--out", str(out), *extra])
    assert not out.exists()


@pytest.mark.parametrize("kind", ["png", "empty", "folder", "garbage", "not a list", "not rows"])
def test_bad_out_refused_before_timing(tmp_path, monkeypatch, kind):
    """--out must be a .json file holding a list of benchmark rows (or none yet): a .png (which the plot would
    overwrite), "", a folder, garbage or another JSON is refused, naming the path, before timing; the file is
    left as it was."""
    from wbp.types import WbpError

    _no_timing(monkeypatch)
    out = tmp_path / ("x.png" if kind == "png" else "x.json")
    content = {"garbage": "{not json", "not a list": '"rows"', "not rows": "[1, 2]"}.get(kind)
    if kind == "folder":
        out.mkdir()
    elif content is not None:
        out.write_text(content)
    arg = "" if kind == "empty" else str(out)
    with pytest.raises(
        WbpError, match="--out must be a .json file" if kind in ("png", "empty") else "x.json"
    ):
        bench.main([*TINY, "--out", arg])
    assert out.is_dir() if kind == "folder" else (out.read_text() == content if content else not out.exists())


def test_wbp_bench_errors_are_one_line(tmp_path, capsys):
    """Through the ``wbp`` CLI a bad flag or device exits 2 with one line on stderr, no traceback."""
    from wbp.apps.cli import main as cli_main

    base = ["bench", *TINY, "--out", str(tmp_path / "rows.json")]
    for extra in (
        ["--width", "0"],
        ["--device", "gpu"],
        ["--warmup", "0"],
        ["--out", str(tmp_path / "x.png")],
    ):
        assert cli_main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("wbp bench: error: ") and not any("Traceback" in e for e in err), err
    assert not list(tmp_path.iterdir())


def test_private_kernel_cache_removed(tmp_path):
    """The private kernel cache a run makes (without --warm-cache) is deleted when it ends, here on a refusal
    of the device after Warp started; the script prints the error on one line and exits 2."""
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    script = ROOT / "benchmarks" / "bench_iteration.py"
    argv = [sys.executable, str(script), "--device", "gpu", "--out", str(tmp_path / "rows.json")]
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("bench_iteration.py: error: device 'gpu'")
    assert not list(tmp_path.glob("wbp_bench_iteration_*"))


def test_settings_key_and_peer_rows(tmp_path):
    """Rows of other settings (image size, method, message cap, seed) are neither replaced, nor replace: the
    default replaces only this device's rows of these settings; --merge also keeps a stage this run did not
    measure (the peer row of a --no-peer rerun)."""
    plot = _load("plot_iteration")
    path = tmp_path / "rows.json"

    def row(stage, n=20, width=160, **kw):
        base = {"device": "cpu", "device_name": "CPU X", "object": "clamp", "n_particles": n, "stage": stage}
        return {**base, "width": width, "height": 120, "method": "MP+RGB-D", "median_ms": 1.0, **kw}

    old = [row("total"), row("unary_peer"), row("total", width=320), row("total", seed=3)]
    old += [row("total", n=2000, message_particles=500), row("total", n=40)]
    path.write_text(json.dumps(old))
    merged = plot.write_rows([row("total", median_ms=2.0)], path, merge=True)
    assert merged == old[1:] + [row("total", median_ms=2.0)]  # the peer row and other settings stay
    # Without --merge: every row of these settings goes (the peer row and N = 40 too), no other.
    # Rows before "message_cap" count as the cap 1000 (or their M below N: 500), before "seed" as seed 0.
    new = [row("total", median_ms=3.0, message_cap=1000, seed=0)]
    assert plot.write_rows(new, path) == [old[2], old[3], old[4], *new]
    capped = row("total", n=2000, message_cap=500, seed=0)
    assert plot.write_rows([capped], path) == [old[2], old[3], *new, capped]  # replaces old[4] only


def test_merge_keeps_measured_rows_over_budget(tmp_path, capsys):
    """An N skipped over --budget keeps the earlier measured rows of that N on --merge (and says so), and the
    skip names the prediction and the budget with their digits."""
    out = tmp_path / "rows.json"
    settings = {"width": 64, "height": 48, "method": "MP+RGB-D", "message_cap": 1000, "seed": 0}
    measured = [
        {"device": "cpu", "object": "clamp", "n_particles": 8, "stage": st, "median_ms": 1.5, **settings}
        for st in STAGES
    ]
    out.write_text(json.dumps(measured))
    assert bench.main([*TINY, "--out", str(out), "--merge", "--budget", "1e-9", "--no-plot"]) == 0
    printed = capsys.readouterr().out
    assert "s > 1e-09 s)" in printed and "> 0 s" not in printed
    assert "kept the earlier measured rows of clamp N=8" in printed
    assert json.loads(out.read_text()) == measured


def test_interrupted_run_says_where_the_rows_are(tmp_path, monkeypatch, capsys):
    """A run cut short (Ctrl-C in the second N) leaves the finished N in <out>.partial.json and says so."""
    out = tmp_path / "rows.json"
    real, calls = bench.bench_wbp, []

    def bench_wbp(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(bench, "bench_wbp", bench_wbp)
    with pytest.raises(KeyboardInterrupt):
        bench.main([*TINY, "--particles", "8,12", "--out", str(out), "--no-plot"])
    partial = out.with_suffix(".partial.json")
    assert str(partial) in capsys.readouterr().err
    assert {r["n_particles"] for r in json.loads(partial.read_text())} == {8} and not out.exists()


def test_plot_and_table_tell_settings_apart(tmp_path, monkeypatch):
    """The plot draws one curve per settings (never one through two image sizes) and names what all curves
    share in its title; the table has a block per settings, marks the CPU's process RSS, and notes a stage
    median above the total with the total's spread."""
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    plot = _load("plot_iteration")

    def row(stage, n, width, ms, **kw):
        base = {"device": "cpu", "device_name": "CPU X", "object": "clamp", "n_particles": n, "stage": stage}
        return {**base, "width": width, "height": width * 3 // 4, "method": "MP+RGB-D", "median_ms": ms, **kw}

    rows = [row("total", 20, 160, 4.0), row("total", 60, 320, 9.0), row("total", 100, 160, 8.0)]
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    plot.plot_rows(rows, tmp_path / "p.png")
    lines = figures[0].axes[0].get_lines()
    assert sorted(tuple(line.get_xdata()) for line in lines) == [(20, 100), (60,)]
    assert sorted(line.get_label() for line in lines) == ["total (160x120)", "total (320x240)"]
    assert "MP+RGB-D, M <= 1000, seed 0" in figures[0].texts[0].get_text()

    mem = {"mem_mb": 290.0, "mem_kind": "process rss", "buffers_mb": 0.43, "iterations": 3}
    spread = [row("total", 20, 160, 4.18, p10_ms=3.5, p90_ms=7.5, **mem), row("unary", 20, 160, 6.54)]
    table = plot.format_table(spread + [row("total", 60, 320, 9.0)])
    assert "(160x120, MP+RGB-D, M <= 1000, seed 0)" in table and "(320x240, MP+RGB-D" in table
    assert "290*" in table and "RSS" in table and "0.4" in table
    assert "stage median above the total (clamp N=20: total p10-p90 3.50-7.50 ms over 3 steps)" in table
