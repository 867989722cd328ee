"""Cases of the Python core that random inputs never reach (model, io.urdf, solver, object_flip, synth,
synth_sensor, eval, checks): limits, thresholds and offsets, from a mutation audit in which each of these
caught a change that every other test let through (the code named in each docstring)."""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from wbp.io import load_object
from wbp.model import axis_angle_matrix
from wbp.types import Config

SMALL = Config(n_particles=12, n_iterations=3, max_rays=16, seed=3)


def _write_urdf(tmp_path, body, name="robot.urdf"):
    path = tmp_path / name
    path.write_text(f'<?xml version="1.0"?>\n<robot name="t">\n{body}\n</robot>\n')
    return path


BOX_LINK = '<link name="{}"><visual><geometry><box size="0.01 0.02 0.03"/></geometry></visual></link>'


# ---------------------------------------------------------------------------------------------------------
# wbp.model
# ---------------------------------------------------------------------------------------------------------


def test_part_poses_default_joint_value_is_zero_clamped_into_the_limits(tmp_path):
    """Catches: a joint left out takes 0 even where 0 is outside its limits. A revolute joint limited to
    [0.2, 0.6] about z, left out of joint_values, places its child at 0.2 rad; one limited to [-0.7, -0.3] at
    -0.3; a prismatic one limited to [0.01, 0.05] along x at 1 cm."""
    body = "".join(BOX_LINK.format(n) for n in "abcd")
    body += (
        '<joint name="r1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>'
        '<limit lower="0.2" upper="0.6"/></joint>'
        '<joint name="r2" type="revolute"><parent link="a"/><child link="c"/><axis xyz="0 0 1"/>'
        '<limit lower="-0.7" upper="-0.3"/></joint>'
        '<joint name="p" type="prismatic"><parent link="a"/><child link="d"/><axis xyz="1 0 0"/>'
        '<limit lower="0.01" upper="0.05"/></joint>'
    )
    model = load_object(_write_urdf(tmp_path, body), n_points=10)
    poses = model.part_poses(np.eye(4))
    np.testing.assert_allclose(poses["b"][:3, :3], axis_angle_matrix([0, 0, 1], 0.2), atol=1e-12)
    np.testing.assert_allclose(poses["c"][:3, :3], axis_angle_matrix([0, 0, 1], -0.3), atol=1e-12)
    np.testing.assert_allclose(poses["d"][:3, 3], [0.01, 0, 0], atol=1e-12)
    # Given values are taken as they are (no clamping of what the caller passes).
    np.testing.assert_allclose(model.part_poses(np.eye(4), {"r1": 0.0})["b"][:3, :3], np.eye(3), atol=1e-12)


# ---------------------------------------------------------------------------------------------------------
# wbp.io.urdf
# ---------------------------------------------------------------------------------------------------------


def test_revolute_joint_with_equal_limits_loads(tmp_path):
    """Catches: lower == upper refused. URDF limits default to 0: a revolute joint whose <limit> gives
    only effort and velocity is [0, 0], and one with lower = upper = 0.3 is [0.3, 0.3]; both load and place
    their child at that value."""
    body = "".join(BOX_LINK.format(n) for n in "abc")
    body += (
        '<joint name="d" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>'
        '<limit effort="1" velocity="1"/></joint>'
        '<joint name="e" type="revolute"><parent link="a"/><child link="c"/><axis xyz="0 0 1"/>'
        '<limit lower="0.3" upper="0.3" effort="1" velocity="1"/></joint>'
    )
    model = load_object(_write_urdf(tmp_path, body), n_points=10)
    joints = {j.name: j for j in model.joints}
    assert (joints["d"].lower, joints["d"].upper) == (0.0, 0.0)
    assert (joints["e"].lower, joints["e"].upper) == (0.3, 0.3)
    np.testing.assert_allclose(
        model.part_poses(np.eye(4))["c"][:3, :3], axis_angle_matrix([0, 0, 1], 0.3), atol=1e-12
    )


def test_chain_of_fixed_joints_is_named_after_its_last(tmp_path):
    """Parts a and b joined by fixed joints f1, f2 through a geometry-less link m give one fixed joint named
    f2 (Joint.name: the last fixed one, the child part's own), its origin the two origins composed, its
    child_offset the identity."""
    body = BOX_LINK.format("a") + BOX_LINK.format("b") + '<link name="m"/>'
    body += (
        '<joint name="f1" type="fixed"><parent link="a"/><child link="m"/>'
        '<origin xyz="0.1 0 0" rpy="0 0 0.5"/></joint>'
        '<joint name="f2" type="fixed"><parent link="m"/><child link="b"/>'
        '<origin xyz="0 0.2 0" rpy="0.3 0 0"/></joint>'
    )
    model = load_object(_write_urdf(tmp_path, body), n_points=10)
    (j,) = model.joints
    assert j.name == "f2" and j.type.name == "FIXED"
    o1, o2 = np.eye(4), np.eye(4)
    o1[:3, :3], o1[:3, 3] = axis_angle_matrix([0, 0, 1], 0.5), (0.1, 0, 0)
    o2[:3, :3], o2[:3, 3] = axis_angle_matrix([1, 0, 0], 0.3), (0, 0.2, 0)
    np.testing.assert_allclose(j.origin, o1 @ o2, atol=1e-12)
    np.testing.assert_allclose(j.child_offset, np.eye(4), atol=0)


# ---------------------------------------------------------------------------------------------------------
# wbp.solver
# ---------------------------------------------------------------------------------------------------------


def _frame(tool="longnose_pliers", seed=1):
    from test_solver import make_frame

    return make_frame(tool, seed=seed, device="cpu")


def test_noise_scale_anneals_down_to_its_floor():
    """Catches: the floor dropped. After k iterations the diffusion noise scale is
    max(anneal^k, diffuse_min_scale): with anneal 0.5 and floor 0.1, 0.5, 0.25, 0.125, then 0.1 for good."""
    from wbp.solver import Solver

    model, frame, _, _ = _frame()
    cfg = dataclasses.replace(SMALL, anneal=0.5, diffuse_min_scale=0.1, object_flip_every=0)
    solver = Solver([model], frame, cfg, "cpu")
    got = []
    for _ in range(6):
        solver.step()
        got.append(float(solver.noise_scale.numpy()[0]))
    np.testing.assert_allclose(got, [0.5, 0.25, 0.125, 0.1, 0.1, 0.1], rtol=1e-6)


def _fk_estimate(solver, models, qs):
    """Put every part's estimate at forward kinematics of the given joint values (as after an iteration)."""
    from wbp.geometry import matrix_to_pq

    poses = []
    for k, (model, q) in enumerate(zip(models, qs, strict=True)):
        base = np.eye(4)
        base[:3, :3] = axis_angle_matrix([1, 0.3, 0], 0.4 + k)
        base[:3, 3] = [0.05 * k, 0.0, 0.7]
        fk = model.part_poses(base, q)
        poses += [fk[p.name] for p in model.parts]
    solver.res.best_pose.assign(matrix_to_pq(np.stack(poses)).astype(np.float32))
    solver.res.best_logw.assign(np.arange(1, solver.n_parts + 1, dtype=np.float32) * -1.0)
    solver.iteration = 1  # the estimate is read from the buffers an iteration writes


def test_estimate_of_the_second_object_reads_its_own_joints_and_scores():
    """Catches: object k's joints read from the first object's slots and the score leaves out the
    object's last part. Two pliers in one solver with estimates at forward kinematics of 0.1 and 0.4 rad:
    each reports its own joint value (zero residual), and its score is the sum of its parts' best log
    weights (-1 - 2 and -3 - 4) less their messages' norms (``Solver.message_norms``)."""
    from wbp.solver import Solver

    model, frame, _, _ = _frame()
    frame.heatmaps = {"a": frame.heatmaps[model.name], "b": frame.heatmaps[model.name]}
    solver = Solver([model, model], frame, dataclasses.replace(SMALL, object_flip_every=0), "cpu", ["a", "b"])
    (jn,) = model.joint_names
    _fk_estimate(solver, [model, model], [{jn: 0.1}, {jn: 0.4}])
    est = solver.estimate()
    assert est["a"].joints[jn] == pytest.approx(0.1, abs=1e-4)
    assert est["b"].joints[jn] == pytest.approx(0.4, abs=1e-4)
    for e in est.values():
        assert e.joint_residuals[jn][0] < 1e-5 and e.joint_residuals[jn][1] < 1e-3
    norms = solver.message_norms()
    assert est["a"].score == pytest.approx(-3.0 - norms[0] - norms[1])
    assert est["b"].score == pytest.approx(-7.0 - norms[2] - norms[3])


def test_initial_draw_is_capped_at_init_max(monkeypatch):
    """Catches: init_max ignored. With init_oversample 10 and init_max 30, 12 particles draw and score
    30 initial poses per part (not 120), then keep 12; with init_max 500, 120."""
    from wbp.solver import Solver

    seen = []
    unary = Solver._unary

    def recording(self, poses, log_unary_out, stats_out, config=None):
        seen.append(poses.shape[1])
        unary(self, poses, log_unary_out, stats_out, config)

    monkeypatch.setattr(Solver, "_unary", recording)
    model, frame, _, _ = _frame()
    for cap, want in ((30, 30), (500, 120)):
        seen.clear()
        cfg = dataclasses.replace(SMALL, init_oversample=10, init_max=cap, object_flip_every=0)
        solver = Solver([model], frame, cfg, "cpu")
        assert seen == [want] and solver.n_cap == 12


def test_a_coarse_cap_at_max_rays_is_no_coarse_look():
    """Catches: ``<`` for ``<=``. coarse_cap gives 0 (no coarse look) for a cap at or above max_rays, the
    cap below it; so a solver whose object_flip_coarse_rays equals max_rays allocates no rescoring and
    scores the flips' candidates once, at max_rays."""
    from wbp.solver import Solver, coarse_cap

    cfg = dataclasses.replace(SMALL, max_rays=24)
    assert [coarse_cap(r, cfg) for r in (0, 8, 23, 24, 32)] == [0, 8, 23, 0, 0]
    assert coarse_cap(24, dataclasses.replace(cfg, max_rays=0)) == 24  # max_rays 0: no cap at all
    model, frame, _, _ = _frame()
    solver = Solver([model], frame, dataclasses.replace(cfg, object_flip_coarse_rays=24), "cpu")
    assert solver.flip_buffers.n_rescore == 0 and solver._coarse_config is None


# ---------------------------------------------------------------------------------------------------------
# wbp.object_flip
# ---------------------------------------------------------------------------------------------------------


def test_refinement_rounds_halve_the_jitter_from_the_full_scale(monkeypatch):
    """Catches: the first round already at half scale. The object flips' local search launches round r
    at sigma * 0.5^r: (1 cm, 0.2 rad), (5 mm, 0.1 rad), (2.5 mm, 0.05 rad) for three rounds."""
    from wbp.kernels import object_flip as flip_k
    from wbp.solver import Solver

    model, frame, _, _ = _frame("hammer", seed=3)
    cfg = dataclasses.replace(
        SMALL,
        object_flip_every=1,
        object_flip_refine=3,
        object_flip_jitter_pos=0.01,
        object_flip_jitter_rot=0.2,
    )
    solver = Solver([model], frame, cfg, "cpu")
    calls = []
    launch = wp.launch

    def recording(kernel, *args, **kwargs):
        if kernel is flip_k.refine_candidates:
            calls.append(tuple(kwargs["inputs"][-3:]))
        return launch(kernel, *args, **kwargs)

    monkeypatch.setattr(wp, "launch", recording)
    solver.step()
    assert len(calls) == 3
    for r, (rr, pos, rot) in enumerate(calls):
        assert rr == r
        assert pos == pytest.approx(0.01 * 0.5**r) and rot == pytest.approx(0.2 * 0.5**r)


def test_roll_axes_keep_an_axis_exactly_at_the_threshold():
    """Catches: ``>`` for ``>=``. ``roll_axes_of`` keeps axis k where ``roll_symmetry`` is at least the
    threshold: with the threshold set to an axis' own ratio, that axis is kept."""
    from wbp.object_flip import roll_axes_of, roll_symmetry
    from wbp.render import build_warp_mesh
    from wbp.synth import tool_model

    model = tool_model("hammer")
    meshes = [build_warp_mesh(p.mesh, "cpu") for p in model.parts]
    ratio = roll_symmetry(model, meshes, 0.5, "cpu")
    k = int(np.argmax(ratio))
    assert roll_axes_of([model], meshes, 0.5, float(ratio[k]), "cpu").tolist() == [1 << k]


def test_roll_symmetry_turns_about_the_mean_of_the_part_centres():
    """Catches: pivot at the mean of the surface points. roll_symmetry equals a float64 reference of its
    documented formula (points turned about the mean of the parts' bounding-sphere centres, 90th percentile
    of their distance to the surface over the mean distance moved) on a model whose parts' centres and
    points have different means (a long box and a small sphere off its end)."""
    import trimesh

    from wbp.model import Joint, ObjectModel, Part
    from wbp.object_flip import roll_symmetry
    from wbp.render import build_warp_mesh
    from wbp.types import JointType

    rng = np.random.default_rng(5)
    box = trimesh.creation.box(extents=(0.2, 0.03, 0.02))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    parts = []
    for name, mesh, n in (("box", box, 2000), ("ball", ball, 100)):
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 30)))
        parts.append(Part(name, mesh, pts, np.zeros(3), 0.1, mesh.bounds.copy()))
    origin = np.eye(4)
    origin[:3, 3] = (0.1, 0.03, 0.0)
    model = ObjectModel(
        "m", parts, [Joint("j", JointType.FIXED, 0, 1, origin, np.array([1.0, 0, 0]), 0.0, 0.0)]
    )
    meshes = [build_warp_mesh(p.mesh, "cpu") for p in parts]
    got = roll_symmetry(model, meshes, 0.5, "cpu")

    local = [np.eye(4), origin]
    pts = np.concatenate([p.points @ T[:3, :3].T + T[:3, 3] for p, T in zip(parts, local, strict=True)])
    centre = np.mean([T[:3, :3] @ p.center + T[:3, 3] for p, T in zip(parts, local, strict=True)], axis=0)
    world = trimesh.util.concatenate([box, ball.copy().apply_transform(origin)])
    want = []
    for k in range(3):
        R = axis_angle_matrix(np.eye(3)[k], 0.5)
        turned = (pts - centre) @ R.T + centre
        _, dist, _ = trimesh.proximity.closest_point(world, turned)
        want.append(np.percentile(dist, 90) / np.mean(np.linalg.norm(turned - pts, axis=1)))
    np.testing.assert_allclose(got, want, rtol=2e-3)


def test_top_turns_never_exceed_the_turns():
    """Catches: n_top not capped at n_turns. A top larger than an object's turns jitters each turn once:
    n_top(T, top) = T, and the buffers hold T top slots and (T + 1) (jitter - 1) jitter columns."""
    from wbp.object_flip import ObjectFlipBuffers, n_candidates, n_top, n_turns

    T = n_turns(2)
    assert n_top(T, 1000) == T and n_top(T, 3) == 3 and n_top(T, 0) == T
    assert n_candidates(2, 3, 0.0, 1000) == 1 + T + (T + 1) * 2
    b = ObjectFlipBuffers.allocate(np.array([0, 0]), "cpu", jitter=3, top=1000)
    assert b.top_turn.shape == (1, T) and b.jit_pose.shape == (2, (T + 1) * 2)
    assert b.n_candidates == n_candidates(2, 3, 0.0, 1000)


# ---------------------------------------------------------------------------------------------------------
# wbp.synth, wbp.synth_sensor
# ---------------------------------------------------------------------------------------------------------


def _plane_normals(K, H, W, cos):
    """Unit normals making angle acos(cos) with each pixel's ray."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    side = np.cross(ray, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    return (cos * ray + math.sqrt(1 - cos * cos) * side).astype(np.float32)


def test_grazing_dropout_ramps_from_one_to_zero_between_once_and_twice_grazing_cos():
    """Catches: the ramp ending at grazing_cos. A flat depth seen at |n . ray| = 1.5 grazing_cos drops
    about half its pixels, at 2.5 grazing_cos about none (no jump, no random dropout)."""
    from wbp.synth import SynthConfig
    from wbp.synth_sensor import simulate_depth

    cfg = SynthConfig(width=200, height=200, dropout=0.0)
    K = np.array([[150.0, 0, 100], [0, 150.0, 100], [0, 0, 1]])
    depth = np.full((200, 200), 1.0, np.float32)
    rng = np.random.default_rng(0)
    half = simulate_depth(depth, _plane_normals(K, 200, 200, 1.5 * cfg.grazing_cos), K, rng, cfg)
    assert 0.4 < (half == 0).mean() < 0.6
    none = simulate_depth(depth, _plane_normals(K, 200, 200, 2.5 * cfg.grazing_cos), K, rng, cfg)
    assert (none == 0).mean() < 0.03


def test_depth_outside_the_sensor_range_reads_as_missing():
    """Catches: the far end of depth_range dropped. Fronto-parallel planes at 4 m and 0.3 m, outside
    depth_range (0.35, 3.5), read as missing everywhere; one at 3 m does not."""
    from wbp.synth import SynthConfig
    from wbp.synth_sensor import simulate_depth

    cfg = SynthConfig(dropout=0.0)
    normal = np.zeros((100, 100, 3), np.float32)
    normal[..., 2] = -1.0
    rng = np.random.default_rng(0)
    for z, seen in ((4.0, False), (0.3, False), (3.0, True)):
        out = simulate_depth(np.full((100, 100), z, np.float32), normal, cfg.K, rng, cfg)
        assert ((out > 0).mean() > 0.9) == seen, z


def test_heatmap_peak_is_drawn_below_one_with_noise():
    """Catches: every heatmap rescaled to a maximum of 1. At quality 0 a large part's heatmap peaks at a
    value drawn from [0.6, 1] (not always 1); at quality 1 it peaks at 1."""
    from wbp.synth_sensor import simulate_heatmaps

    mask = np.zeros((120, 160), bool)
    mask[30:90, 40:120] = True
    peaks = [
        simulate_heatmaps({"o": {"p": mask}}, 0.0, np.random.default_rng(s))["o"]["p"].max()
        for s in range(12)
    ]
    assert min(peaks) >= 0.6 - 1e-6 and max(peaks) <= 1.0
    assert min(peaks) < 0.9
    clean = simulate_heatmaps({"o": {"p": mask}}, 1.0, np.random.default_rng(0))["o"]["p"]
    assert clean.max() == pytest.approx(1.0)


def test_similar_parts_need_radii_within_the_ratio():
    """Catches: the radius test always true. Parts of one object are similar only when their
    bounding-sphere radii differ by at most ``ratio``: 1 cm is like 1.3 cm, not like 5 cm."""
    from wbp.synth_sensor import similar_parts

    parts = [SimpleNamespace(name=n, radius=r) for n, r in (("a", 0.01), ("b", 0.05), ("c", 0.013))]
    sim = similar_parts({"x": SimpleNamespace(parts=parts)})
    assert sim[("x", "a")] == [("x", "c")]
    assert sim[("x", "b")] == []
    assert sim[("x", "c")] == [("x", "a")]


# ---------------------------------------------------------------------------------------------------------
# wbp.eval
# ---------------------------------------------------------------------------------------------------------


def test_screwdriver_pass_rate_is_of_add_s():
    """Catches: the screwdriver's entry taken from its ADD pass rate. Table 2's screwdriver_adds_pass is
    the fraction of screwdriver instances with ADD-S < 4 cm, whatever their ADD."""
    from wbp.eval import table2

    rows = [
        {"method": "m", "class": "screwdriver", "add": a, "add_s": s}
        for a, s in ((0.10, 0.01), (0.09, 0.02), (0.02, 0.05), (0.08, 0.03))
    ]
    t2 = table2(rows, ["m"])
    assert t2["classes"]["screwdriver"]["m"] == 0.25
    assert t2["screwdriver_adds_pass"]["m"] == 0.75


def test_only_instances_with_no_visible_part_are_excluded(tmp_path):
    """Catches: an instance left out when any part is hidden. _invisible names the objects every part
    of which has visible fraction 0, not those with one hidden part."""
    from wbp.eval import _invisible

    meta = {"visible_fraction": {"a": {"p": 0.0, "q": 0.3}, "b": {"p": 0.0, "q": 0.0}, "c": {"p": 1.0}}}
    (tmp_path / "synth.json").write_text(json.dumps(meta))
    assert _invisible(tmp_path) == ["b"]


def _fake_icp(monkeypatch, fitness, rmse):
    """wbp.eval with one masked-depth cloud (the hammer's first part) and ICP results given by hand: pose k
    is the identity moved to x = k."""
    import wbp.eval as ev
    from wbp.synth import tool_model

    model = tool_model("hammer")
    part = model.parts[0].name
    cloud = np.random.default_rng(0).normal(scale=0.01, size=(50, 3)) + [0, 0, 0.7]
    monkeypatch.setattr(ev, "part_clouds", lambda *a: {("hammer", part): cloud})
    poses = np.tile(np.eye(4), (len(fitness), 1, 1))
    poses[:, 0, 3] = np.arange(len(fitness))

    def fake(keys, clouds, inits, *a):
        assert len(keys) == len(fitness)
        return SimpleNamespace(fitness=np.asarray(fitness), rmse=np.asarray(rmse), poses=poses)

    monkeypatch.setattr(ev, "_icp_problems", fake)
    scene = SimpleNamespace(
        objects=[SimpleNamespace(name="hammer")],
        frame=SimpleNamespace(depth=np.full((4, 4), 0.7, np.float32)),
    )
    return ev, scene, {"hammer": model}, part


def test_drn_icp_takes_the_best_fitness_then_the_lowest_rmse(monkeypatch):
    """Catches: RMSE as the first key. Of four ICP results, fitness (0.5, 0.9, 0.9, 0.2) and RMSE
    (1, 5, 3, 0.1) mm, DRN+ICP keeps the third: the best fitness, the lower RMSE of the two."""
    from wbp.eval import EvalSettings

    ev, scene, models, part = _fake_icp(monkeypatch, [0.5, 0.9, 0.9, 0.2], [1e-3, 5e-3, 3e-3, 1e-4])
    out = ev.drn_icp(scene, models, EvalSettings(n_proposals=4), "cpu")
    assert out["hammer"][part][0, 3] == 2.0


def test_icp_refine_keeps_the_estimate_where_icp_found_no_inlier(monkeypatch):
    """Catches: a result of fitness 0 taken. MP+RGB+ICP keeps a part's solver estimate when ICP ends
    with no inlier (fitness 0), and takes the ICP pose when it has some."""
    from wbp.eval import EvalSettings

    est = {"hammer": {}}
    for fit, want in ((0.0, 7.0), (0.4, 0.0)):
        ev, scene, models, part = _fake_icp(monkeypatch, [fit], [1e-3])
        start = np.eye(4)
        start[0, 3] = 7.0
        est = {"hammer": {p.name: start for p in models["hammer"].parts}}
        out = ev.icp_refine(scene, models, est, EvalSettings(), "cpu")
        assert out["hammer"][part][0, 3] == want


# ---------------------------------------------------------------------------------------------------------
# wbp.checks
# ---------------------------------------------------------------------------------------------------------


def _clamp_scene():
    from wbp.synth import SynthConfig, generate_scene, tool_model

    result = generate_scene(3, SynthConfig(tools=("clamp",), width=160, height=120), "cpu")
    return result.scene, tool_model("clamp")


def test_heat_scale_uses_the_geometric_mean_focal_length():
    """Catches: fx alone. heat_scale divides the pixel extent by sqrt(fx fy): a K with fy four times
    larger halves it, as fx and fy both doubled do."""
    from wbp.checks import heat_scale

    scene, model = _clamp_scene()
    base = heat_scale(scene, model, "clamp", 0.5)
    K = scene.frame.K.copy()
    K[1, 1] *= 4.0
    tall = dataclasses.replace(scene, frame=dataclasses.replace(scene.frame, K=K))
    assert heat_scale(tall, model, "clamp", 0.5) == pytest.approx(base / 2.0, rel=1e-9)


def test_principal_point_in_the_last_half_pixel_is_inside_the_image():
    """Catches: bounds [0, W - 1]. In OpenCV's convention the image spans [-0.5, W - 0.5]: a principal
    point at (-0.3, H - 0.7) gets no note of lying outside (only the one of lying far off the centre), one at
    (-0.6, 10) or (10, H - 0.4) does; the image's centre gets none."""
    from wbp.checks import depth_notes

    def notes(cx, cy, kind="outside"):
        K = np.array([[100.0, 0, cx], [0, 100.0, cy], [0, 0, 1]])
        frame = SimpleNamespace(depth=np.full((40, 60), 0.8, np.float32), K=K)
        found = depth_notes(SimpleNamespace(frame=frame, depth_scale=0.001))
        return [n for n in found if "principal" in n and kind in n]

    assert notes(-0.3, 40 - 0.7) == [] and len(notes(-0.3, 40 - 0.7, "off its centre")) == 1
    assert len(notes(-0.6, 10)) == 1 and len(notes(10, 40 - 0.4)) == 1
    assert notes(29.5, 19.5, "principal") == []


def test_object_scale_notes_are_relative_to_the_scene_median(monkeypatch):
    """Catches: each object's scale compared with OBJECT_SCALE_RANGE itself, not over the median. Three
    objects all 100 times too large get the scene's note only; of three at 1, 1 and 0.01, the last alone
    gets an object note."""
    import wbp.checks as checks

    scene = SimpleNamespace(objects=[SimpleNamespace(name=n) for n in "abc"])
    models = {n: None for n in "abc"}

    def with_scales(scales):
        monkeypatch.setattr(checks, "heat_scale", lambda scene, model, name, t: scales[name])
        return checks.scale_notes(scene, models, Config())

    big = with_scales({"a": 100.0, "b": 120.0, "c": 90.0})
    assert len(big) == 1 and big[0].startswith("camera.json:")
    odd = with_scales({"a": 1.0, "b": 1.0, "c": 0.01})
    assert len(odd) == 1 and odd[0].startswith("objects.json: c's heat")
