"""End-to-end solver tests on small synthetic frames with known ground truth."""

import dataclasses
import pickle

import numpy as np
import pytest
import warp as wp

from wbp import metrics
from wbp.assets import tool_urdf
from wbp.io import load_object
from wbp.model import axis_angle_matrix
from wbp.render import Renderer
from wbp.solver import Solver
from wbp.types import Config, Frame, SceneError

W, H = 160, 120
K = np.array([[131.25, 0.0, 80.0], [0.0, 131.25, 60.0], [0.0, 0.0, 1.0]])


def make_frame(tool: str, seed: int, device: str):
    """A clean uncluttered frame of one tool: heatmaps are the part masks, depth the rendered depth."""
    rng = np.random.default_rng(seed)
    model = load_object(tool_urdf(tool))
    base = np.eye(4)
    base[:3, :3] = axis_angle_matrix([1, 0, 0], np.deg2rad(rng.uniform(40, 60))) @ axis_angle_matrix(
        [0, 0, 1], rng.uniform(-np.pi, np.pi)
    )
    base[:3, 3] = [rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.6, 0.8)]
    q = model.random_joint_values(rng)
    gt = model.part_poses(base, q)
    res = Renderer([p.mesh for p in model.parts], device).render(
        np.stack([gt[p.name] for p in model.parts]), K, W, H
    )
    heat = {p.name: (res.label == i).astype(np.float32) for i, p in enumerate(model.parts)}
    frame = Frame(rgb=np.zeros((H, W, 3), np.uint8), depth=res.depth, K=K, heatmaps={model.name: heat})
    return model, frame, gt, q


CONFIG = Config(n_particles=100, n_iterations=40, max_rays=16, seed=3)


# The hammer of seed 7 ends turned over about its handle (ADD 4.4 cm) without the object flips.
@pytest.mark.parametrize("tool", ["boxcutter", "longnose_pliers", "hammer"])
def test_localizes_two_part_tool(tool, device):
    """MP+RGB-D localises a two-part tool in a clean uncluttered frame to ADD < 2 cm, joint value included."""
    model, frame, gt, q = make_frame(tool, seed=7, device=device)
    cfg = dataclasses.replace(CONFIG, n_particles=200, n_iterations=60)
    est = Solver([model], frame, cfg, device).run()[model.name]
    err = metrics.object_errors(model, gt, est.parts)
    assert err["object"]["add"] < 0.02, err
    for name, value in q.items():
        assert abs(est.joints[name] - value) < 0.1


def _spoil(frame, what):
    f = dataclasses.replace(frame, heatmaps={k: dict(v) for k, v in frame.heatmaps.items()})
    heat = f.heatmaps["boxcutter"]
    part = next(iter(heat))
    if what == "uint16 depth":
        f.depth = (f.depth * 1000).astype(np.uint16)
    elif what == "NaN depth":
        f.depth = np.where(f.depth > 0, f.depth, np.nan).astype(np.float32)
    elif what == "heat in 0..255":
        heat[part] = heat[part] * 255.0
    elif what == "heat of another size":
        heat[part] = heat[part][:-1]
    elif what == "skewed K":
        f.K = K + [[0, 0.5, 0], [0, 0, 0], [0, 0, 0]]
    elif what == "misspelled part":
        heat[part + "_"] = heat.pop(part)
    elif what == "misspelled object":
        f.heatmaps["Boxcutter"] = f.heatmaps.pop("boxcutter")
    return f


@pytest.mark.parametrize(
    "what, message",
    [
        ("uint16 depth", "depth must be float metres, got uint16"),
        ("NaN depth", "NaN/inf"),
        ("heat in 0..255", r"must lie in \[0, 1\].*got \[0.0, 255.0\]"),
        ("heat of another size", r"has shape \(119, 160\)"),
        ("skewed K", "no skew"),
        ("misspelled part", "that the model lacks"),
        ("misspelled object", "none for boxcutter but some for Boxcutter, not an object of this solver"),
    ],
)
def test_solver_refuses_a_frame_it_would_misread(what, message):
    """The Python path checks the frame as the scene reader does: what would be used silently (depth in
    sensor units, NaN, heat in 0..255, skew, a heatmap under a part name the model lacks) raises
    SceneError."""
    model, frame, _, _ = make_frame("boxcutter", seed=1, device="cpu")
    Solver([model], frame, dataclasses.replace(CONFIG, n_particles=4), "cpu")  # the clean frame is taken
    with pytest.raises(SceneError, match=message):
        Solver([model], _spoil(frame, what), CONFIG, "cpu")


def test_solver_checks_its_config_again():
    """A Config field set after construction (Config is not frozen) is checked when the Solver takes it,
    and the Solver holds its own copy; heatmaps of objects it does not solve are left alone."""
    from wbp.types import ConfigError

    model, frame, _, _ = make_frame("boxcutter", seed=1, device="cpu")
    for name, value in (("use_depth", "false"), ("message_particles", -3), ("init_oversample", 2.5)):
        cfg = dataclasses.replace(CONFIG, n_particles=4)
        setattr(cfg, name, value)
        with pytest.raises(ConfigError, match=name):
            Solver([model], frame, cfg, "cpu")
    cfg = dataclasses.replace(CONFIG, n_particles=4)
    other = dict(frame.heatmaps["boxcutter"])
    solver = Solver(
        [model], dataclasses.replace(frame, heatmaps={**frame.heatmaps, "hammer": other}), cfg, "cpu"
    )
    cfg.n_particles = 7
    assert solver.config.n_particles == 4 and solver.config is not cfg
    # The solver's own copy cannot change (its buffers hold 4 particles); copies of it are the caller's.
    with pytest.raises(ConfigError, match="n_particles cannot change; set up a new Solver"):
        solver.config.n_particles = 7
    assert solver.config.n_particles == 4
    for copy in (dataclasses.replace(solver.config), pickle.loads(pickle.dumps(solver.config))):
        assert copy == solver.config
        copy.n_particles = 7
        assert copy.n_particles == 7


@pytest.mark.parametrize("augmentation", [False, True])
def test_part_without_heat_starts_from_its_neighbours_kept_particles(device, augmentation):
    """With the initial draw oversampled (the default), every initial particle of a part without heat is a
    particle its neighbour kept, pushed through the joint at a value within the limits (float64 check), and
    its provenance says so. (Placed from the whole oversampled draw, nine in ten hung from a neighbour
    particle the resampling then dropped.) With augmentation, the neighbour particle is one of the n_keep
    the first augmentation keeps, so the pair still holds after it (from all n_cap, one in three did not)."""
    from test_augment import joint_value_from_relative

    from wbp.geometry import pq_to_matrix
    from wbp.kernels import augment as aug_k

    model, frame, _, _ = make_frame("longnose_pliers", seed=2, device=device)
    joint = model.joints[0]
    child = model.parts[joint.child].name
    frame.heatmaps[model.name][child] = np.zeros_like(frame.heatmaps[model.name][child])
    cfg = dataclasses.replace(CONFIG, n_particles=60, object_flip_every=0, use_augmentation=augmentation)
    assert cfg.init_oversample > 1 and joint.upper > joint.lower
    solver = Solver([model], frame, cfg, device)
    assert (solver.n_cap > solver.n_keep) == augmentation
    kind, src = solver.aug_buffers.kind.numpy(), solver.aug_buffers.src.numpy()
    n = solver.n_cap
    assert (kind[joint.child, :n] == int(aug_k.AUG_PAIR)).all()
    assert (kind[joint.parent, :n] == int(aug_k.AUG_UNARY)).all()  # the kept draws' own provenance
    if augmentation:
        solver._stage_augment()  # what the first step does before it scores anything
        n = solver.n_keep  # the slots it left
    poses = solver.poses.numpy().astype(np.float64)
    qs = []
    for slot in range(n):
        assert 0 <= src[joint.child, slot] < solver.n_keep
        x_parent = pq_to_matrix(poses[joint.parent, src[joint.child, slot]])
        x_child = pq_to_matrix(poses[joint.child, slot])
        t = np.linalg.inv(x_parent @ joint.origin) @ x_child @ np.linalg.inv(joint.child_offset)
        q = joint_value_from_relative(t, joint.type, joint.axis)
        assert joint.lower - 1e-5 <= q <= joint.upper + 1e-5
        np.testing.assert_allclose(joint.child_from_parent(x_parent, q), x_child, atol=2e-5)
        qs.append(q)
    assert np.ptp(qs) > 0.3 * (joint.upper - joint.lower)  # joint values drawn over the limits


def test_same_seed_same_estimate(device):
    """The same seed on the same device gives bit-identical estimates; another seed differs."""
    model, frame, _, _ = make_frame("longnose_pliers", seed=1, device=device)
    cfg = dataclasses.replace(CONFIG, n_iterations=10)
    a = Solver([model], frame, cfg, device).run()[model.name]
    b = Solver([model], frame, cfg, device).run()[model.name]
    c = Solver([model], frame, dataclasses.replace(cfg, seed=99), device).run()[model.name]
    for part in a.parts:
        np.testing.assert_array_equal(a.parts[part], b.parts[part])
    assert any(not np.array_equal(a.parts[p], c.parts[p]) for p in a.parts)


def test_batched_objects_match_separate(device):
    """Two objects in one solver are localised as well as separately (objects are independent)."""
    m1, f1, gt1, _ = make_frame("hammer", seed=11, device=device)
    m2, f2, gt2, _ = make_frame("screwdriver", seed=12, device=device)
    # Put both into one frame: depth is the nearer of the two, heat as rendered alone.
    depth = np.where((f1.depth > 0) & ((f2.depth == 0) | (f1.depth < f2.depth)), f1.depth, f2.depth)
    frame = Frame(rgb=f1.rgb, depth=depth, K=K, heatmaps={**f1.heatmaps, **f2.heatmaps})
    est = Solver([m1, m2], frame, CONFIG, device).run()
    assert set(est) == {"hammer", "screwdriver"}
    for m, gt in ((m1, gt1), (m2, gt2)):
        assert metrics.object_errors(m, gt, est[m.name].parts)["object"]["add"] < 0.03


def test_coarse_looks_score_at_their_caps_and_localise(device, monkeypatch):
    """With init_coarse_rays and object_flip_coarse_rays the initial draw and the flips' candidates are
    scored at their caps, every other unary (the iterations', the flips' rescoring and refinement) at
    max_rays; MP+RGB-D with both still localises a two-part tool in a clean frame to ADD < 2 cm."""
    caps = []
    unary = Solver._unary

    def recording(self, poses, log_unary_out, stats_out, config=None):
        caps.append((poses.shape[1], (config or self.config).max_rays))
        unary(self, poses, log_unary_out, stats_out, config)

    monkeypatch.setattr(Solver, "_unary", recording)
    model, frame, gt, _ = make_frame("longnose_pliers", seed=7, device=device)
    cfg = dataclasses.replace(
        CONFIG, n_particles=200, n_iterations=60, max_rays=24, init_coarse_rays=8, object_flip_coarse_rays=12
    )
    solver = Solver([model], frame, cfg, device)
    b = solver.flip_buffers
    assert caps == [(cfg.init_oversample * solver.n_cap, 8)]
    est = solver.run()[model.name]
    first_look = {b.exact_pose.shape[1], b.jit_pose.shape[1]}
    for n, cap in caps[1:]:
        assert cap == (12 if n in first_look else 24), (n, cap)
    assert sum(cap == 12 for _, cap in caps) == 2 * (cfg.n_iterations // cfg.object_flip_every)
    err = metrics.object_errors(model, gt, est.parts)
    assert err["object"]["add"] < 0.02, err
    # a cap at or above max_rays is no coarser: one look, at max_rays
    caps.clear()
    same = Solver(
        [model], frame, dataclasses.replace(cfg, init_coarse_rays=24, object_flip_coarse_rays=32), device
    )
    assert caps == [(cfg.init_oversample * same.n_cap, 24)] and same.flip_buffers.n_rescore == 0


@pytest.mark.skipif(not wp.is_cuda_available(), reason="CUDA graph capture needs a GPU")
def test_cuda_graph_matches_eager():
    """On CUDA the replays of the captured graphs (the iteration's and, every object_flip_every iterations,
    the object flips') give the same estimate as eager launches."""
    model, frame, _, _ = make_frame("clamp", seed=2, device="cuda:0")
    cfg = dataclasses.replace(CONFIG, n_iterations=15)
    g = Solver([model], frame, cfg, "cuda:0", use_graph=True)
    e = Solver([model], frame, cfg, "cuda:0", use_graph=False)
    est_g, est_e = g.run()[model.name], e.run()[model.name]
    assert g._graph is not None and g._flip_graph is not None and g.flip_capture_s > 0
    assert g.last_flip()["iteration"] == e.last_flip()["iteration"] == 15
    for part in est_g.parts:
        np.testing.assert_allclose(est_g.parts[part], est_e.parts[part], atol=1e-5)


@pytest.mark.parametrize("extra", [{}, {"use_augmentation": True, "ray_jitter": True}])
def test_captured_launches_replay_as_launched(extra, monkeypatch):
    """The CPU stand-in for the CUDA graphs: one iteration's launches, and the object flips', recorded once
    by Warp's capture on the CPU (one host thread) and replayed give bitwise the particles of eager launches
    over seven iterations with two flip calls, so no launch takes a host value that changes between
    iterations (the device seed is advanced on the device); the capture itself runs nothing."""
    monkeypatch.setenv("WBP_CPU_THREADS", "1")  # a capture records the launches of its own thread only
    model, frame, _, _ = make_frame("clamp", seed=2, device="cpu")
    cfg = dataclasses.replace(CONFIG, **extra)
    eager, replayed = (Solver([model], frame, cfg, "cpu") for _ in range(2))
    with wp.ScopedCapture(device="cpu") as step:
        replayed._launch_step()
    with wp.ScopedCapture(device="cpu") as flips:
        replayed._object_flip()
    np.testing.assert_array_equal(replayed.poses.numpy(), eager.poses.numpy())
    for k in range(1, 8):
        eager._launch_step()
        wp.capture_launch(step.graph)
        if k % cfg.object_flip_every == 0:
            eager._object_flip()
            wp.capture_launch(flips.graph)
    assert not np.array_equal(replayed.poses.numpy(), Solver([model], frame, cfg, "cpu").poses.numpy())
    np.testing.assert_array_equal(replayed.poses.numpy(), eager.poses.numpy())
    np.testing.assert_array_equal(replayed.seed.numpy(), eager.seed.numpy())


def test_method_configs():
    """The paper's variants: MP+RGB drops the depth term and flips every RGB_FLIP_EVERY iterations unless the
    base sets its own period; Parts-PF drops the messages (85 iterations unless set); unknown names raise."""
    from wbp.localize import RGB_FLIP_EVERY, method_config

    base = Config()
    assert method_config("MP+RGB-D", base) == base
    rgb = method_config("MP+RGB", base)
    assert not rgb.use_depth and rgb.object_flip_every == RGB_FLIP_EVERY != base.object_flip_every
    assert method_config("MP+RGB", dataclasses.replace(base, object_flip_every=7)).object_flip_every == 7
    assert method_config("MP+RGB-D+Aug", base).use_augmentation
    pf = method_config("Parts-PF", base)
    assert not pf.use_messages and pf.n_iterations == 85
    assert method_config("Parts-PF", dataclasses.replace(base, n_iterations=20)).n_iterations == 20
    # An explicit count holds for every method, the default one included (--iterations 100 for Parts-PF).
    for method in ("Parts-PF", "MP+RGB-D"):
        assert method_config(method, base, iterations=100).n_iterations == 100
    assert method_config("Parts-PF", base, iterations=None).n_iterations == 85
    with pytest.raises(ValueError, match="unknown method"):
        method_config("MP+X", base)


def test_snapshot_copies_the_state(device):
    """``snapshot()`` gives the particles as 4x4 poses (checked against a float64 quaternion formula), each
    particle's ancestor weight, and ``snapshot(idx)`` the poses of the particles idx with the same weights."""
    model, frame, _, _ = make_frame("longnose_pliers", seed=2, device=device)
    solver = Solver([model], frame, dataclasses.replace(CONFIG, n_particles=40), device)
    first = solver.snapshot()
    assert first.iteration == 0 and np.all(first.log_w == 0.0) and np.all(first.ess == 40.0)
    assert np.all(np.isnan(first.best_log_w))  # no weight yet, as Estimate.score: no 0 to outrank real ones
    for _ in range(2):
        solver.step()
    snap = solver.snapshot()
    pq = solver.poses.numpy()[:, :40].astype(np.float64)
    x, y, z, w = np.moveaxis(pq[..., 3:] / np.linalg.norm(pq[..., 3:], axis=-1, keepdims=True), -1, 0)
    rot = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )  # (3, 3, parts, N)
    assert snap.iteration == 2 and snap.poses.shape == (2, 40, 4, 4)
    np.testing.assert_allclose(snap.poses[..., :3, :3], np.moveaxis(rot, (0, 1), (-2, -1)), atol=1e-12)
    np.testing.assert_array_equal(snap.poses[..., :3, 3], pq[..., :3])
    ancestors = solver.res.idx.numpy()
    np.testing.assert_array_equal(
        snap.log_w, np.take_along_axis(solver.log_w.numpy(), ancestors, axis=1).astype(np.float64)
    )
    idx = np.array([39, 0, 7, 7])
    sub = solver.snapshot(idx)
    np.testing.assert_array_equal(sub.poses, snap.poses[:, idx])
    np.testing.assert_array_equal(sub.log_w, snap.log_w)


def test_calls_before_any_iteration_and_bad_arguments_are_refused_or_marked():
    """Before any iteration the score is NaN (no weight yet; 0 would outrank every real, negative score) and
    the object flips refuse to run (they turn each object about an estimate there is not yet); run() takes
    a count >= 0 only; snapshot() takes 1-D integer indices in [0, N) or a mask of N."""
    model, frame, _, _ = make_frame("longnose_pliers", seed=1, device="cpu")
    cfg = dataclasses.replace(CONFIG, n_particles=12, n_iterations=3)
    solver = Solver([model], frame, cfg, "cpu")
    assert np.isnan(solver.estimate()[model.name].score)
    with pytest.raises(RuntimeError, match="object flips follow an iteration: run step"):
        solver.object_flips()
    for bad in (-3, 2.7, "2", True):
        with pytest.raises(ValueError, match="iterations must be an integer >= 0"):
            solver.run(bad)
    assert solver.iteration == 0
    solver.run(np.int64(1))
    assert solver.iteration == 1 and np.isfinite(solver.estimate()[model.name].score)
    n = solver.n_keep
    mask = np.zeros(n, bool)
    mask[[5, 7, 9]] = True
    full = solver.snapshot().poses
    np.testing.assert_array_equal(solver.snapshot(mask).poses, full[:, [5, 7, 9]])
    np.testing.assert_array_equal(solver.snapshot(np.array([9, 0])).poses, full[:, [9, 0]])
    for bad in ([-1], [n], [1.0, 2.0], 5, [[0, 1]], mask[:-1]):
        with pytest.raises(ValueError, match=r"particles must be a 1-D array of integer indices in \[0, "):
            solver.snapshot(bad)


def test_solver_arguments_of_the_wrong_form_say_which_form():
    """A dict of models, or one name as object_names, is a TypeError naming the forms; two instances of one
    model without object_names get the hint."""
    model, frame, _, _ = make_frame("longnose_pliers", seed=1, device="cpu")
    with pytest.raises(TypeError, match="Solver takes a list of ObjectModel"):
        Solver({model.name: model}, frame, CONFIG, "cpu")
    with pytest.raises(TypeError, match="a list of names"):
        Solver([model], frame, CONFIG, "cpu", object_names=model.name)
    with pytest.raises(ValueError, match=r"two instances of one model need object_names"):
        Solver([model, model], frame, CONFIG, "cpu")


def test_an_unavailable_device_is_one_scene_error():
    """Solver on a device Warp does not have: a SceneError naming it (was Warp's own ValueError)."""
    model, frame, _, _ = make_frame("longnose_pliers", seed=1, device="cpu")
    with pytest.raises(SceneError, match="device 'cuda:9' is not available"):
        Solver([model], frame, CONFIG, "cuda:9")


@pytest.mark.parametrize("message_particles", [1000, 16])
def test_score_takes_each_message_as_a_log_mean_over_its_senders(device, message_particles):
    """Estimate.score: the best log weights less, per part, log sum_k phi_t over each incoming message's
    senders (float64 reference) or log M for M senders drawn by weight. A message so normalised is the log
    of a weighted mean of psi <= 1, so it is <= 0 at every receiver particle (the raw log sum was up to
    log N above it: the score grew by log 2 a message per doubling of N); without messages, nothing."""
    from scipy.special import logsumexp

    model, frame, _, _ = make_frame("longnose_pliers", seed=2, device=device)
    cfg = dataclasses.replace(CONFIG, n_particles=64, message_particles=message_particles)
    solver = Solver([model], frame, cfg, device)
    solver.run(3)
    log_phi = solver.log_unary.numpy().astype(np.float64)
    parent, child = solver.joints.joint_parent.numpy(), solver.joints.joint_child.numpy()
    m = log_phi.shape[1] if message_particles >= 64 else message_particles
    per_sender = logsumexp(log_phi, axis=1) if message_particles >= 64 else np.full(len(log_phi), np.log(m))
    expected = np.zeros(solver.n_parts)
    for j in range(len(parent)):
        expected[child[j]] += per_sender[parent[j]]
        expected[parent[j]] += per_sender[child[j]]
    np.testing.assert_allclose(solver.message_norms(), expected, rtol=1e-9, atol=1e-9)
    log_msg = solver.log_msg.numpy().astype(np.float64)
    for j in range(len(parent)):  # message 2 j runs parent -> child, 2 j + 1 child -> parent
        assert log_msg[2 * j].max() - per_sender[parent[j]] <= 1e-4
        assert log_msg[2 * j + 1].max() - per_sender[child[j]] <= 1e-4
    (est,) = solver.estimate().values()
    assert est.score == pytest.approx(float(np.sum(solver.res.best_logw.numpy() - expected)), abs=1e-4)
    alone = Solver([model], frame, dataclasses.replace(cfg, use_messages=False), device)
    alone.run(1)
    assert np.all(alone.message_norms() == 0.0)
