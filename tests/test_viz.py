"""Tests of the Rerun trace observer: record a fake solver run, read the .rrd back and check what it holds."""

from __future__ import annotations

import dataclasses
import os
import time
from collections import defaultdict

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
import trimesh
from matplotlib import colormaps

from wbp.model import Joint, ObjectModel, Part
from wbp.types import Config, Frame, JointType
from wbp.viz import RerunObserver, select_particles, weight_colors

W, H = 32, 24
K = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])
CENTRES = np.array([[-0.15, 0.0, 0.5], [0.0, 0.0, 0.5], [0.15, 0.0, 0.5]])
"""Camera-frame centre of each global part's estimate: 9 px apart in the 32 x 24 image."""


def _part(name: str, extents: tuple[float, float, float], rng: np.random.Generator) -> Part:
    mesh = trimesh.creation.box(extents=extents)
    points = np.asarray(mesh.sample(50, seed=int(rng.integers(1 << 30))), dtype=np.float64)
    return Part(
        name=name,
        mesh=mesh,
        points=points,
        center=rng.uniform(-0.5, 0.5, size=3) * np.asarray(extents),  # off the origin: particles sit at it
        radius=float(np.linalg.norm(extents) / 2),
        bbox=np.asarray(mesh.bounds, dtype=np.float64),
    )


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1.0
    return q


@dataclasses.dataclass
class FakeSnapshot:
    """The fields of wbp.solver.Snapshot."""

    iteration: int
    poses: np.ndarray
    log_w: np.ndarray
    best: np.ndarray
    best_log_w: np.ndarray
    ess: np.ndarray


class FakeSolver:
    """The attributes of wbp.solver.Solver that observers read, with random particles around fixed centres."""

    def __init__(self, n_particles: int, rng: np.random.Generator) -> None:
        self.rng = rng
        clamp = ObjectModel(
            name="clamp",
            parts=[_part("bar", (0.06, 0.04, 0.04), rng), _part("jaw", (0.05, 0.05, 0.03), rng)],
            joints=[
                Joint(
                    name="hinge",
                    type=JointType.REVOLUTE,
                    parent=0,
                    child=1,
                    origin=np.eye(4),
                    axis=np.array([0.0, 0.0, 1.0]),
                    lower=-1.0,
                    upper=1.0,
                )
            ],
        )
        hammer = ObjectModel(name="hammer", parts=[_part("head", (0.05, 0.05, 0.05), rng)], joints=[])
        self.models = [clamp, hammer]
        self.object_names = ["clamp_1", "hammer_1"]
        self.part_names = ["bar", "jaw", "head"]
        self.part_object = np.array([0, 0, 1])
        self.part_meshes = [p.mesh for m in self.models for p in m.parts]
        self.config = Config(n_particles=n_particles)
        self.device = "cpu"
        heat = {n: rng.uniform(0.0, 1.0, size=(H, W)).astype(np.float32) for n in self.part_names}
        self.frame = Frame(
            rgb=rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8),
            depth=rng.uniform(0.4, 0.6, size=(H, W)).astype(np.float32),
            K=K.copy(),
            heatmaps={
                "clamp_1": {"bar": heat["bar"], "jaw": heat["jaw"]},
                "hammer_1": {"head": heat["head"]},
            },
        )
        self.heat_centre = CENTRES + rng.normal(scale=0.01, size=CENTRES.shape)
        axes = rng.normal(size=(3, 3))
        self.heat_axis = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        self.heat_axis[2] = 0.0  # the hammer head has no long axis
        self.iteration = 0
        self.history: dict[int, FakeSnapshot] = {}
        self._snap = self._random_snapshot()
        self._snap.log_w[:] = 0.0  # the initial draw: no weights yet (wbp.solver.Solver.snapshot)
        self.initial = self._snap
        self.flips: dict[int, dict] = {}
        """Object flips by the iterations completed before them (every third iteration)."""
        self.flip_iteration: int | None = None
        self.flip_buffers = object() if self.config.use_messages else None
        """Set where the solver runs object flips (wbp.solver.Solver: only with messages)."""

    def _random_snapshot(self) -> FakeSnapshot:
        p, n = len(self.part_names), self.config.n_particles
        poses = np.tile(np.eye(4), (p, n, 1, 1))
        poses[:, :, :3, :3] = _random_rotations(p * n, self.rng).reshape(p, n, 3, 3)
        poses[:, :, :3, 3] = CENTRES[:, None, :] + self.rng.normal(scale=0.005, size=(p, n, 3))
        log_w = self.rng.normal(scale=5.0, size=(p, n))
        arg = log_w.argmax(axis=1)
        return FakeSnapshot(
            iteration=self.iteration,
            poses=poses,
            log_w=log_w,
            best=poses[np.arange(p), arg].copy(),
            best_log_w=log_w[np.arange(p), arg].copy(),
            ess=self.rng.uniform(1.0, n, size=p),
        )

    def snapshot(self, particles=None) -> FakeSnapshot:
        if particles is None:
            return self._snap
        return dataclasses.replace(self._snap, poses=self._snap.poses[:, particles])

    def step(self) -> None:
        self.iteration += 1
        self._snap = self._random_snapshot()
        if self.iteration % 3 == 0:
            n = len(self.models)
            u = self.rng.uniform(size=n)
            self.flips[self.iteration] = {
                "iteration": self.iteration,
                "gain": self.rng.normal(size=n),
                "taken": u < 0.4,
                "settled": u > 0.7,
            }
            self.flip_iteration = self.iteration

    def last_flip(self) -> dict | None:
        return self.flips[max(self.flips)] if self.flips else None

    def run(self, iterations: int, callback=None) -> None:
        for it in range(iterations):
            t0 = time.perf_counter()
            self.step()
            self.history[it] = self._snap
            if callback is not None:
                callback(self, it, 1e3 * (time.perf_counter() - t0) + it)


def _gt(solver: FakeSolver, rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    gt: dict[str, dict[str, np.ndarray]] = {}
    rot = _random_rotations(len(solver.part_names), rng)
    for g, name in enumerate(solver.part_names):
        pose = np.eye(4)
        pose[:3, :3] = rot[g]
        pose[:3, 3] = CENTRES[g] + rng.normal(scale=0.01, size=3)
        gt.setdefault(solver.object_names[solver.part_object[g]], {})[name] = pose
    return gt


def _read(path) -> dict[str, list]:
    """Chunks of the recording store of an .rrd, by entity path (no leading slash)."""
    out: dict[str, list] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).store().stream():
        out[chunk.entity_path.lstrip("/")].append(chunk)
    return out


def _rows(chunks: list, column: str) -> dict[int, object]:
    """Value of ``column`` by iteration over the temporal chunks of one entity."""
    rows: dict[int, object] = {}
    for c in chunks:
        rb = c.to_record_batch()
        if column not in rb.schema.names:
            continue
        for it, value in zip(rb.column("iteration").to_pylist(), rb.column(column).to_pylist(), strict=True):
            assert it not in rows, f"iteration {it} of {column} logged twice"
            rows[it] = value
    return rows


def _record(tmp_path, rng, n_particles=300, iterations=7, every=2, max_points=50, with_gt=True, finish=True):
    solver = FakeSolver(n_particles, rng)
    gt = _gt(solver, rng) if with_gt else None
    path = tmp_path / "trace.rrd"
    obs = RerunObserver(path, solver, every=every, max_points=max_points, gt=gt)
    solver.run(iterations, callback=obs)
    if finish:
        obs.finish(solver)
    obs.close()
    return solver, gt, obs, path


PARTS = ["clamp_1/bar", "clamp_1/jaw", "hammer_1/head"]
STATIC = ["world", "world/camera", "world/camera/rgb", "world/camera/depth"]
STATIC += [f"world/camera/heatmaps/{k}" for k in PARTS]
STATIC += [f"world/objects/{k}/mesh" for k in PARTS] + [f"world/gt/{k}" for k in PARTS]
STATIC += [f"world/gt/{k}/mesh" for k in PARTS]
TEMPORAL = ["world/camera/estimate_mask", "metrics/iteration_ms"]
TEMPORAL += [f"world/objects/{k}" for k in PARTS] + [f"world/particles/{k}" for k in PARTS]
TEMPORAL += [f"metrics/{k}/{m}" for k in PARTS for m in ("max_log_weight", "ess", "add_m")]


def test_layout_timeline_and_static(tmp_path, rng):
    """Every documented entity exists; static ones are static, the others lie on 'iteration' at 0, 2, 4, 6,
    the particles at -1 too (the initial draw)."""
    _, _, obs, path = _record(tmp_path, rng)
    chunks = _read(path)
    missing = sorted(set(STATIC + TEMPORAL) - set(chunks))
    assert not missing, f"entities missing from the recording: {missing}"
    for e in STATIC:
        assert all(c.is_static for c in chunks[e]), f"{e} has temporal data"
    for e in TEMPORAL:
        assert not any(c.is_static for c in chunks[e]), f"{e} has static data"
        assert all("iteration" in c.timeline_names for c in chunks[e]), (
            f"{e} is not on the iteration timeline"
        )
        its = [it for c in chunks[e] for it in c.to_record_batch().column("iteration").to_pylist()]
        want = [-1, 0, 2, 4, 6] if e.startswith("world/particles/") else [0, 2, 4, 6]
        assert sorted(its) == want, f"{e} recorded at {sorted(its)}"
    assert obs.recorded == [-1, 0, 2, 4, 6]
    assert len(rr.chunk.RrdReader(path).blueprints()) == 1, "the default blueprint is missing"


def _viridis_packed(log_w: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Rerun's packed RGBA (0xRRGGBBAA) of viridis at (log_w - lo) / (hi - lo)."""
    rgb = (np.asarray(colormaps["viridis"]((log_w - lo) / (hi - lo)))[:, :3] * 255).round().astype(np.uint64)
    return (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | 255


def test_logged_values_match_the_solver_state(tmp_path, rng):
    """Particles are an even subsample (capped), each at its pose of the part's centre, coloured over all
    the part's weights; transforms, scalars, ADD and the mask match references."""
    max_points = 50
    solver, gt, _, path = _record(tmp_path, rng, max_points=max_points)
    chunks = _read(path)
    n = solver.config.n_particles
    sub = np.arange(3, n, n // max_points)  # 300 particles, 50 points: one in each run of 6, the 4th
    for g, key in enumerate(PARTS):
        points = _rows(chunks[f"world/particles/{key}"], "Points3D:positions")
        colors = _rows(chunks[f"world/particles/{key}"], "Points3D:colors")
        translation = _rows(chunks[f"world/objects/{key}"], "Transform3D:translation")
        mat = _rows(chunks[f"world/objects/{key}"], "Transform3D:mat3x3")
        max_lw = _rows(chunks[f"metrics/{key}/max_log_weight"], "Scalars:scalars")
        ess = _rows(chunks[f"metrics/{key}/ess"], "Scalars:scalars")
        add_m = _rows(chunks[f"metrics/{key}/add_m"], "Scalars:scalars")
        obj, part = key.split("/")
        model = solver.models[solver.part_object[g]]
        pts = model.parts[model.part_index(part)].points
        centre = model.parts[model.part_index(part)].center
        for it in (-1, 0, 2, 4, 6):
            snap = solver.initial if it == -1 else solver.history[it]
            got = np.asarray(points[it], dtype=np.float64)
            assert got.shape == (max_points, 3)
            want = np.einsum("nij,j->ni", snap.poses[g, sub, :3, :3], centre) + snap.poses[g, sub, :3, 3]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
            lw = snap.log_w[g]
            if it == -1:  # equal weights: all yellow; no estimate, weight, ESS or ADD before a reweight
                np.testing.assert_array_equal(colors[it], _viridis_packed(np.ones(max_points), 0.0, 1.0))
                assert all(it not in rows for rows in (translation, mat, max_lw, ess, add_m))
                continue
            np.testing.assert_array_equal(colors[it], _viridis_packed(lw[sub], lw.min(), lw.max()))
            np.testing.assert_allclose(translation[it][0], snap.best[g, :3, 3], atol=1e-6)
            np.testing.assert_allclose(
                np.asarray(mat[it][0]).reshape(3, 3, order="F"), snap.best[g, :3, :3], atol=1e-6
            )
            np.testing.assert_allclose(max_lw[it], [snap.best_log_w[g]], rtol=1e-12)
            np.testing.assert_allclose(ess[it], [snap.ess[g]], rtol=1e-12)
            a = pts @ gt[obj][part][:3, :3].T + gt[obj][part][:3, 3]
            b = pts @ snap.best[g, :3, :3].T + snap.best[g, :3, 3]
            np.testing.assert_allclose(add_m[it], [np.linalg.norm(a - b, axis=1).mean()], rtol=1e-9)

    masks = _rows(chunks["world/camera/estimate_mask"], "SegmentationImage:buffer")
    for it in (0, 2, 4, 6):
        mask = np.asarray(masks[it], dtype=np.uint8).reshape(H, W)
        best = solver.history[it].best
        for g in range(len(PARTS)):
            c = best[g, :3, 3]
            u, v = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
            hit = mask[int(np.rint(v)), int(np.rint(u))]
            assert hit == g + 1, f"iteration {it}: part {g} missing at its centre pixel"
        assert mask[0, 0] == 0 and set(np.unique(mask)) == {0, 1, 2, 3}


def test_last_iteration_always_recorded(tmp_path, rng):
    """With every=3 over 8 iterations the recorded set is {-1 (the initial draw), 0, 3, 6, 7}; the context
    manager adds the last."""
    _, _, obs, path = _record(tmp_path, rng, iterations=8, every=3, with_gt=False)
    assert obs.recorded == [-1, 0, 3, 6, 7]
    rows = _rows(_read(path)["world/particles/clamp_1/bar"], "Points3D:positions")
    assert sorted(rows) == [-1, 0, 3, 6, 7]

    solver = FakeSolver(20, rng)
    with RerunObserver(tmp_path / "ctx.rrd", solver, every=4) as obs2:
        solver.run(6, callback=obs2)
    assert obs2.recorded == [-1, 0, 4, 5]
    assert sorted(_rows(_read(tmp_path / "ctx.rrd")["metrics/iteration_ms"], "Scalars:scalars")) == [0, 4, 5]
    with pytest.raises(RuntimeError):
        obs2.log_iteration(solver, 9)
    # Without callbacks the last iteration is numbered as the callbacks number it (from 0), the initial
    # draw -1: its particles alone (a solver that ran 0 iterations has no weight or ESS to show).
    for steps, want, metrics in ((3, [2], [2]), (0, [-1], [])):
        solver = FakeSolver(20, rng)
        for _ in range(steps):
            solver.step()
        with RerunObserver(tmp_path / f"manual{steps}.rrd", solver) as obs3:
            pass
        assert obs3.recorded == want
        chunks = _read(tmp_path / f"manual{steps}.rrd")
        assert sorted(_rows(chunks["world/particles/clamp_1/bar"], "Points3D:positions")) == want
        assert sorted(_rows(chunks.get("metrics/clamp_1/bar/ess", []), "Scalars:scalars")) == metrics
    with pytest.raises(ValueError):
        RerunObserver(tmp_path / "bad.rrd", solver, every=0)


def test_file_size_of_a_large_run(tmp_path, rng):
    """10,000 particles per part, max_points 200, 10 recorded iterations: file under 5 MB, points capped."""
    _, _, obs, path = _record(tmp_path, rng, n_particles=10_000, iterations=10, every=1, max_points=200)
    size = os.path.getsize(path)
    print(f"trace of 10 iterations, 3 parts x 10000 particles, max_points 200: {size} bytes")
    assert obs.recorded == list(range(-1, 10))
    assert size < 5_000_000
    rows = _rows(_read(path)["world/particles/hammer_1/head"], "Points3D:positions")
    assert sorted(rows) == list(range(-1, 10)) and all(len(p) == 200 for p in rows.values())


def test_select_particles_and_colors(rng):
    """select_particles gives one index in each of k equal runs (all when there are fewer); weight_colors
    maps the min and max of the weights it spans to the map's ends, -inf to the bottom."""
    np.testing.assert_array_equal(select_particles(1000, 10), 50 + 100 * np.arange(10))
    np.testing.assert_array_equal(select_particles(5, 10), np.arange(5))
    idx = select_particles(997, 31)
    assert len(idx) == 31 and np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(np.floor(idx * 31 / 997), np.arange(31))  # one in each run
    lw = rng.normal(size=1000)
    lw[3] = -np.inf
    cmap = colormaps["viridis"]
    ends = (np.asarray([cmap(0.0)[:3], cmap(1.0)[:3]]) * 255).round().astype(np.uint8)
    c = weight_colors(lw)
    np.testing.assert_array_equal(c[np.argmin(np.where(np.isfinite(lw), lw, np.inf))], ends[0])
    np.testing.assert_array_equal(c[3], ends[0])
    np.testing.assert_array_equal(c[np.argmax(lw)], ends[1])
    np.testing.assert_array_equal(weight_colors(np.zeros(4)), np.tile(ends[1], (4, 1)))
    # A subsample coloured over all the weights: the colours of the whole, not its own min-max.
    sub = select_particles(1000, 10)
    np.testing.assert_array_equal(weight_colors(lw[sub], over=lw), c[sub])
    assert not np.array_equal(weight_colors(lw[sub]), c[sub])


def test_camera_conventions(tmp_path, rng):
    """The pinhole holds K in Rerun's pixel-area convention (principal point + 0.5, column-major), the
    frame's resolution and RDF axes; the depth image is the frame's depth in metres (meter = 1)."""
    solver = FakeSolver(20, rng)
    fx, fy, cx, cy = 31.0, 27.0, 15.25, 11.75
    Kc = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    solver.frame = dataclasses.replace(solver.frame, K=Kc)
    with RerunObserver(tmp_path / "cam.rrd", solver) as obs:
        solver.run(1, callback=obs)
    chunks = _read(tmp_path / "cam.rrd")
    (pin,) = [c.to_record_batch() for c in chunks["world/camera"]]
    np.testing.assert_allclose(
        pin.column("Pinhole:image_from_camera").to_pylist()[0][0],
        [fx, 0, 0, 0, fy, 0, cx + 0.5, cy + 0.5, 1],
        rtol=1e-6,
    )
    assert pin.column("Pinhole:resolution").to_pylist()[0][0] == [W, H]
    rdf = [3, 2, 5]  # rerun's ViewDir: Right, Down, Forward
    assert pin.column("Pinhole:camera_xyz").to_pylist()[0][0] == rdf
    world = [c.to_record_batch() for c in chunks["world"]]
    (xyz,) = [
        b.column("ViewCoordinates:xyz").to_pylist()[0][0]
        for b in world
        if "ViewCoordinates:xyz" in b.schema.names
    ]
    assert xyz == rdf
    (depth,) = [c.to_record_batch() for c in chunks["world/camera/depth"]]
    assert depth.column("DepthImage:meter").to_pylist()[0] == [1.0]
    buffer = np.frombuffer(bytes(depth.column("DepthImage:buffer").to_pylist()[0][0]), dtype=np.float32)
    np.testing.assert_array_equal(buffer.reshape(H, W), solver.frame.depth)


def test_object_flips_logged_when_they_happen(tmp_path, rng):
    """Each object flip call is logged per object (gain, whether it was turned, whether it settled) at the
    iteration it followed, recorded iteration or not (every=2 records 0, 2, 4, 6; flips follow 2 and 5)."""
    solver, _, _, path = _record(tmp_path, rng, with_gt=False)
    chunks = _read(path)
    for o, name in enumerate(solver.object_names):
        gain = _rows(chunks[f"metrics/{name}/flip_gain"], "Scalars:scalars")
        taken = _rows(chunks[f"metrics/{name}/flip_taken"], "Scalars:scalars")
        settled = _rows(chunks[f"metrics/{name}/flip_settled"], "Scalars:scalars")
        assert sorted(gain) == sorted(taken) == sorted(settled) == [2, 5]
        for it in (2, 5):
            flip = solver.flips[it + 1]
            np.testing.assert_allclose(gain[it], [flip["gain"][o]], rtol=1e-12)
            assert taken[it] == [float(flip["taken"][o])]
            assert settled[it] == [float(flip["settled"][o])]


def test_heat_axes_logged_where_found(tmp_path, rng):
    """The observed axis of a part is a static segment heat centroid +- part radius along it; a part without
    one (zero axis) has no entity."""
    solver, _, _, path = _record(tmp_path, rng)
    chunks = _read(path)
    assert "world/heat_axes/hammer_1/head" not in chunks
    for g, key in enumerate(PARTS[:2]):
        e = f"world/heat_axes/{key}"
        assert e in chunks and all(c.is_static for c in chunks[e])
        strips = [s for c in chunks[e] for s in c.to_record_batch().column("LineStrips3D:strips").to_pylist()]
        got = np.asarray(strips[0][0], dtype=np.float64)
        radius = solver.models[0].parts[g].radius
        expect = solver.heat_centre[g] + np.outer([-radius, radius], solver.heat_axis[g])
        np.testing.assert_allclose(got, expect, atol=1e-6)


def test_failed_start_closes_the_recording(tmp_path, rng, monkeypatch):
    """An observer whose static logging fails closes its recording (the .rrd complete, with what was logged)
    before the error propagates, rather than leaving it open."""
    closed = []
    real_close = RerunObserver.close

    def close(self):
        closed.append(self.path)
        real_close(self)

    def broken(self):
        raise OSError("disk full")

    monkeypatch.setattr(RerunObserver, "close", close)
    monkeypatch.setattr(RerunObserver, "log_static", broken)
    with pytest.raises(OSError, match="disk full"):
        RerunObserver(tmp_path / "fail.rrd", FakeSolver(10, rng), every=1)
    assert closed == [tmp_path / "fail.rrd"]
    assert (tmp_path / "fail.rrd").stat().st_size > 0


def _blueprint(path) -> dict[str, dict[str, list]]:
    """The default blueprint's components by entity path (no leading slash)."""
    reader = rr.chunk.RrdReader(path)
    (store,) = reader.blueprints()
    out: dict[str, dict[str, list]] = defaultdict(dict)
    for c in reader.store(store=store).stream():
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if ":" in name:
                out[c.entity_path.lstrip("/")][name] = rb.column(name).to_pylist()
    return out


def _packed(rgba) -> int:
    r, g, b, a = (int(v) for v in rgba)
    return (r << 24) | (g << 16) | (b << 8) | a


def test_one_colour_per_part_and_none_grey(tmp_path, rng):
    """A part's mesh and heatmap share its colour, each part its own (meshes took the object's colour,
    heatmaps the part's: one tool's mesh matched another's heatmap); part_colors stays distinct and away
    from the ground truth's grey past 20 parts (tab20 repeats)."""
    solver, _, _, path = _record(tmp_path, rng, iterations=1)
    chunks = _read(path)
    mesh, heat = [], []
    for key in PARTS:
        (m,) = [
            c.to_record_batch().column("Mesh3D:albedo_factor").to_pylist()[0][0]
            for c in chunks[f"world/objects/{key}/mesh"]
        ]
        (h,) = [
            c.to_record_batch().column("Image:buffer").to_pylist()[0][0]
            for c in chunks[f"world/camera/heatmaps/{key}"]
        ]
        mesh.append(m)
        heat.append(_packed(list(np.asarray(h, dtype=np.uint8)[:3]) + [255]))
    assert mesh == heat, (mesh, heat)
    assert len(set(mesh)) == len(PARTS)
    from wbp.viz import part_colors

    c = part_colors(60).astype(np.float64) / 255.0
    assert len({tuple(x) for x in part_colors(60)}) == 60
    saturation = (c[:, :3].max(axis=1) - c[:, :3].min(axis=1)) / c[:, :3].max(axis=1)
    assert saturation.min() > 0.15  # no grey (tab20's palest, light blue, 0.25; its greys 0)
    gap = np.linalg.norm(c[:40, None, :3] - c[None, :40, :3], axis=2) + 10 * np.eye(40)
    assert gap.min() > 0.05  # tab20's own closest pair: 0.098
    np.testing.assert_array_equal(part_colors(5), part_colors(60)[:5])


def test_blueprint_opens_on_iteration_and_shows_the_flips(tmp_path, rng):
    """The default blueprint puts the time panel on the iteration timeline and has a view of the object
    flips' metrics where the solver runs flips, none where it does not; the recording is named."""
    solver = FakeSolver(20, rng)
    with RerunObserver(tmp_path / "flips.rrd", solver, name="scene 7") as obs:
        solver.run(4, callback=obs)
    bp = _blueprint(tmp_path / "flips.rrd")
    assert bp["time_panel"]["TimePanelBlueprint:timeline"] == [["iteration"]]
    views = {e: v for e, v in bp.items() if "ViewBlueprint:display_name" in v}
    (flip_view,) = [e for e, v in views.items() if v["ViewBlueprint:display_name"] == [["object flips"]]]
    want = [f"metrics/{o}/flip_{m}" for o in solver.object_names for m in ("gain", "taken", "settled")]
    assert bp[f"{flip_view}/ViewContents"]["ViewContents:query"] == [want]
    names = [
        c.to_record_batch().column("RecordingInfo:name").to_pylist()
        for c in _read(tmp_path / "flips.rrd")["__properties"]
        if "RecordingInfo:name" in c.to_record_batch().schema.names
    ]
    assert names == [[["scene 7"]]] or names == [["scene 7"]], names

    solver = FakeSolver(20, rng)
    solver.config = dataclasses.replace(solver.config, use_messages=False)
    solver.flip_buffers = None
    with RerunObserver(tmp_path / "noflips.rrd", solver) as obs:
        solver.run(1, callback=obs)
    bp = _blueprint(tmp_path / "noflips.rrd")
    shown = [v["ViewBlueprint:display_name"] for v in bp.values() if "ViewBlueprint:display_name" in v]
    assert [["object flips"]] not in shown and [["ESS"]] in shown


def test_trace_paths_refused_before_recording(tmp_path, rng):
    """A trace path without .rrd (the viewer will not open it), a folder, or a file that cannot be made is
    refused with the path named before anything is logged; bad trace options are ConfigErrors."""
    from wbp.types import ConfigError

    solver = FakeSolver(10, rng)
    with pytest.raises(ConfigError, match="give a name ending in .rrd"):
        RerunObserver(tmp_path / "mytrace", solver)
    assert not (tmp_path / "mytrace").exists()
    with pytest.raises(IsADirectoryError):
        RerunObserver(tmp_path, solver)
    for every, points in ((0, 10), (2, 0), (1.5, 10), (True, 10)):
        with pytest.raises(ConfigError):
            RerunObserver(tmp_path / "t.rrd", solver, every=every, max_points=points)
    if os.path.isdir("/proc"):  # no one may create a file there, root included
        with pytest.raises(OSError) as e:
            RerunObserver("/proc/wbp_trace.rrd", solver)
        assert e.value.filename == "/proc/wbp_trace.rrd" or "/proc/wbp_trace.rrd" in str(e.value)
