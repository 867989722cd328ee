"""Tests of the augmentation and initialisation proposals (kernels/augment.py through wbp/resample.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from wbp import resample as R
from wbp.geometry import back_project
from wbp.kernels import augment as aug_k
from wbp.kernels.common import advance_seed
from wbp.model import joint_motion
from wbp.types import Config, JointType

H, W = 12, 16
K = np.array([[20.0, 0.0, 7.6], [0.0, 22.0, 6.3], [0.0, 0.0, 1.0]])
N_KEEP = 40
N_CAP = 100
THRESHOLD = 0.3


def pq_to_matrix(pq: np.ndarray) -> np.ndarray:
    """4x4 float64 matrices of (..., 7) position + xyzw quaternion vectors."""
    pq = np.asarray(pq, dtype=np.float64)
    m = np.zeros(pq.shape[:-1] + (4, 4))
    m[..., :3, :3] = (
        Rotation.from_quat(pq[..., 3:].reshape(-1, 4)).as_matrix().reshape(pq.shape[:-1] + (3, 3))
    )
    m[..., :3, 3] = pq[..., :3]
    m[..., 3, 3] = 1.0
    return m


def matrix_to_pq(m: np.ndarray) -> np.ndarray:
    """(7,) position + xyzw quaternion of a 4x4 matrix."""
    return np.concatenate([m[:3, 3], Rotation.from_matrix(m[:3, :3]).as_quat()])


def random_pose(rng: np.random.Generator, scale: float = 0.1) -> np.ndarray:
    """A random 4x4 rigid transform with translation of the given scale."""
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    m[:3, 3] = rng.normal(scale=scale, size=3)
    return m


@dataclasses.dataclass
class Graph:
    """Host and device joint arrays of a small test MRF (the JointLayout protocol)."""

    parent: np.ndarray
    child: np.ndarray
    type: np.ndarray
    axis: np.ndarray
    limits: np.ndarray
    origin: np.ndarray
    child_offset: np.ndarray
    joint_parent: wp.array
    joint_child: wp.array
    joint_type: wp.array
    joint_axis: wp.array
    joint_limits: wp.array
    joint_origin: wp.array
    joint_child_offset: wp.array
    part_adj_start: wp.array
    part_adj_joint: wp.array


def make_graph(n_parts: int, joints: list[tuple[int, int, JointType, float, float]], rng, device) -> Graph:
    """Joint arrays and CSR adjacency for (parent, child, type, lower, upper) joints with random frames."""
    parent = np.array([j[0] for j in joints], dtype=np.int32)
    child = np.array([j[1] for j in joints], dtype=np.int32)
    jtype = np.array([int(j[2]) for j in joints], dtype=np.int32)
    limits = np.array([[j[3], j[4]] for j in joints], dtype=np.float64).reshape(-1, 2)
    axis = rng.normal(size=(len(joints), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    origin = np.array([random_pose(rng) for _ in joints]).reshape(-1, 4, 4)
    child_offset = np.array([random_pose(rng) for _ in joints]).reshape(-1, 4, 4)
    adj = [[] for _ in range(n_parts)]
    for j, (p, c, *_) in enumerate(joints):
        adj[p].append(j)
        adj[c].append(j)
    start = np.cumsum([0] + [len(a) for a in adj]).astype(np.int32)
    flat = np.array([j for a in adj for j in a], dtype=np.int32)

    def tf(ms):
        pq = np.array([matrix_to_pq(m) for m in ms], dtype=np.float32).reshape(-1, 7)
        return wp.array(pq, dtype=wp.transform, device=device)

    return Graph(
        parent=parent,
        child=child,
        type=jtype,
        axis=axis,
        limits=limits,
        origin=origin,
        child_offset=child_offset,
        joint_parent=wp.array(parent, dtype=int, device=device),
        joint_child=wp.array(child, dtype=int, device=device),
        joint_type=wp.array(jtype, dtype=int, device=device),
        joint_axis=wp.array(axis.astype(np.float32), dtype=wp.vec3, device=device),
        joint_limits=wp.array(limits.astype(np.float32), dtype=wp.vec2, device=device),
        joint_origin=tf(origin),
        joint_child_offset=tf(child_offset),
        part_adj_start=wp.array(start, dtype=int, device=device),
        part_adj_joint=wp.array(flat if flat.size else np.zeros(1, np.int32), dtype=int, device=device),
    )


# Parts 0..5: 0-1 revolute, 1-2 prismatic, 0-3 continuous, 2-5 fixed; part 4 has no joint.
JOINTS = [
    (0, 1, JointType.REVOLUTE, -0.5, 0.8),
    (1, 2, JointType.PRISMATIC, 0.0, 0.05),
    (3, 0, JointType.CONTINUOUS, -np.pi, np.pi),
    (2, 5, JointType.FIXED, 0.0, 0.0),
]
N_PARTS = 6


def random_particles(rng: np.random.Generator, n_parts: int, n: int) -> np.ndarray:
    """(n_parts, n, 7) random poses in front of the camera."""
    pos = rng.normal(size=(n_parts, n, 3)) * 0.1 + np.array([0.0, 0.0, 0.6])
    quat = Rotation.random(n_parts * n, random_state=rng.integers(2**31)).as_quat().reshape(n_parts, n, 4)
    return np.concatenate([pos, quat], axis=-1)


def random_observation(rng: np.random.Generator, n_parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps (n_parts, H, W) with zeros and a depth image with holes."""
    heat = rng.uniform(size=(n_parts, H, W)) * (rng.uniform(size=(n_parts, H, W)) < 0.3)
    depth = rng.uniform(0.4, 1.2, size=(H, W)) * (rng.uniform(size=(H, W)) < 0.8)
    return heat.astype(np.float32), depth.astype(np.float32)


@dataclasses.dataclass
class Setup:
    graph: Graph
    poses0: np.ndarray
    heat: np.ndarray
    depth: np.ndarray
    center: np.ndarray
    pixels: R.PixelProposals


def make_setup(rng, device, empty_parts=(3,)) -> Setup:
    """The six-part graph, random particles, an observation where the parts in empty_parts have no heat."""
    graph = make_graph(N_PARTS, JOINTS, rng, device)
    heat, depth = random_observation(rng, N_PARTS)
    heat[list(empty_parts)] = 0.0
    center = rng.normal(scale=0.05, size=(N_PARTS, 3))
    pixels = R.PixelProposals.build(heat, depth, K, center, THRESHOLD, device)
    return Setup(graph, random_particles(rng, N_PARTS, N_CAP), heat, depth, center, pixels)


def run_augment(s: Setup, device, frac, seed_value=5, rand_pos=0.02, rand_rot=0.3):
    """Run the augmentation once; returns (poses (P, n_cap, 7) float64, kind, src, joint)."""
    poses = wp.array(s.poses0.astype(np.float32), dtype=wp.transform, device=device)
    seed = wp.array([seed_value], dtype=int, device=device)
    aug_frac = wp.array([frac], dtype=wp.vec3, device=device)
    buf = R.AugmentBuffers.allocate(N_PARTS, N_CAP, device)
    R.augment(poses, N_KEEP, seed, aug_frac, s.graph, s.pixels, rand_pos, rand_rot, buf, device)
    return poses.numpy().astype(np.float64), buf.kind.numpy(), buf.src.numpy(), buf.joint.numpy()


def joint_value_from_relative(t: np.ndarray, jtype: int, axis: np.ndarray) -> float:
    """Joint value q with motion(q) closest to the relative transform t (float64)."""
    if jtype in (JointType.REVOLUTE, JointType.CONTINUOUS):
        rv = Rotation.from_matrix(t[:3, :3]).as_rotvec()
        return float(np.dot(rv, axis))
    if jtype == JointType.PRISMATIC:
        return float(np.dot(t[:3, 3], axis))
    return 0.0


def check_pairwise(poses, src, joint, g: Graph, p: int, slot: int, n_src: int) -> float:
    """Assert slot of part p is exactly the neighbour's particle pushed through the joint; returns q."""
    j = joint[p, slot]
    assert 0 <= j < len(g.parent) and p in (g.parent[j], g.child[j])
    assert 0 <= src[p, slot] < n_src
    x = pq_to_matrix(poses[p, slot])
    if g.child[j] == p:
        x_parent, x_child = pq_to_matrix(poses[g.parent[j], src[p, slot]]), x
    else:
        x_parent, x_child = x, pq_to_matrix(poses[g.child[j], src[p, slot]])
    t = np.linalg.inv(x_parent @ g.origin[j]) @ x_child @ np.linalg.inv(g.child_offset[j])
    q = joint_value_from_relative(t, g.type[j], g.axis[j])
    lower, upper = g.limits[j]
    assert lower - 1e-5 <= q <= upper + 1e-5
    np.testing.assert_allclose(t, joint_motion(JointType(g.type[j]), g.axis[j], q), atol=1e-5)
    return q


def mix_counts(frac, n_aug: int) -> tuple[int, int, int]:
    """Float64 reference of the (unary, pairwise, random) slot counts: round half away from zero of f * n_aug
    (the float32 fractions the kernel reads), pairwise clamped to what unary leaves, random the rest."""
    f = np.asarray(frac, dtype=np.float32).astype(np.float64) * n_aug
    n_u = min(int(np.floor(f[0] + 0.5)), n_aug)
    n_p = min(int(np.floor(f[1] + 0.5)), n_aug - n_u)
    return n_u, n_p, n_aug - n_u - n_p


def expected_kind(p: int, k: int, n_aug: int, frac, s: Setup) -> int:
    """The proposal kind slot n_keep + k of part p must have (with the no-joint / no-pixel fallbacks)."""
    n_u, n_p, _ = mix_counts(frac, n_aug)
    has_joint = p in s.graph.parent or p in s.graph.child
    has_pixels = bool(s.heat[p][(s.heat[p] > THRESHOLD) & (s.depth > 0)].size)
    if k < n_u:
        return int(aug_k.AUG_UNARY) if has_pixels else int(aug_k.AUG_RANDOM)
    if k < n_u + n_p:
        return int(aug_k.AUG_PAIR) if has_joint else int(aug_k.AUG_RANDOM)
    return int(aug_k.AUG_RANDOM)


def test_schedule_matches_config(device):
    """The device schedule kernel gives Config.aug_fractions for iterations 0..100 (default and custom)."""
    for config in (Config(), Config(aug_unary=0.1, aug_pair_step=0.07, aug_pair_every=3, aug_pair_max=0.95)):
        iteration = wp.zeros(1, dtype=int, device=device)
        frac = wp.zeros(1, dtype=wp.vec3, device=device)
        got = []
        for _ in range(101):
            R.aug_schedule(iteration, config, frac, device)
            got.append(frac.numpy()[0].copy())
            R.advance_iteration(iteration, device)
        want = np.array([config.aug_fractions(i) for i in range(101)])
        np.testing.assert_allclose(np.array(got), want, atol=1e-6)
        assert iteration.numpy()[0] == 101


def test_build_pixel_cdf_vs_numpy(rng):
    """build_pixel_cdf is the normalised cumsum of heat over pixels with heat > threshold and depth > 0."""
    heat, depth = random_observation(rng, 4)
    heat[2] = 0.0
    heat[3] = np.where(depth > 0, 0.0, 1.0)  # heat only where depth is missing
    cdf, ok = R.build_pixel_cdf(heat, depth, THRESHOLD)
    w = np.where((heat > THRESHOLD) & (depth > 0)[None], heat.astype(np.float64), 0.0).reshape(4, -1)
    for p in range(4):
        if w[p].sum() > 0:
            assert ok[p]
            np.testing.assert_allclose(cdf[p], np.cumsum(w[p]) / w[p].sum(), rtol=1e-6, atol=1e-7)
            assert cdf[p, -1] == 1.0
        else:
            assert not ok[p]
            assert not cdf[p].any()
    assert list(ok) == [True, True, False, False]


# Mixes of the n_aug = 60 augmented slots: whole counts; 7.8 / 28.2 (rounding up and down, the random share
# ignored: 0.40 would also give 24); 22.5 / 37.5 (halves round away from zero, and pairwise is clamped to
# the 37 slots unary leaves); 4.2 / 50.4 / 5.4 (random gets the remainder, 6, not round(5.4)); 13.2 / 28.8
# (pairwise rounds up).
MIXES = [(0.1, 0.55, 0.35), (0.13, 0.47, 0.40), (0.375, 0.625, 0.0), (0.07, 0.84, 0.09), (0.22, 0.48, 0.30)]


@pytest.mark.parametrize("frac", MIXES)
def test_slot_kinds_follow_mix(device, rng, frac):
    """Slots N.. are unary, then pairwise, then random in the given proportions, with the fallbacks."""
    s = make_setup(rng, device)
    poses, kind, src, joint = run_augment(s, device, frac)
    n_aug = N_CAP - N_KEEP
    for p in range(N_PARTS):
        want = [expected_kind(p, k, n_aug, frac, s) for k in range(n_aug)]
        np.testing.assert_array_equal(kind[p, N_KEEP:], want)
    # Part 0 (heat and joints) has the reference counts of each kind.
    got = [
        int((kind[0, N_KEEP:] == int(c)).sum()) for c in (aug_k.AUG_UNARY, aug_k.AUG_PAIR, aug_k.AUG_RANDOM)
    ]
    assert tuple(got) == mix_counts(frac, n_aug)
    # Slots < N are untouched.
    np.testing.assert_allclose(poses[:, :N_KEEP], s.poses0[:, :N_KEEP].astype(np.float32), atol=0)
    assert (kind[:, :N_KEEP] == -1).all()
    # Parts 4 (no joint) and 3 (no heat) exercised their fallbacks.
    assert (kind[4, N_KEEP:] != int(aug_k.AUG_PAIR)).all() and (
        kind[3, N_KEEP:] != int(aug_k.AUG_UNARY)
    ).all()


def test_pairwise_proposals_satisfy_joint(device, rng):
    """Every pairwise proposal is a neighbour's particle through the joint at a value within its limits."""
    s = make_setup(rng, device)
    poses, kind, src, joint = run_augment(s, device, (0.0, 1.0, 0.0))
    n_checked = 0
    qs = {}
    for p in range(N_PARTS):
        for slot in range(N_KEEP, N_CAP):
            if kind[p, slot] != int(aug_k.AUG_PAIR):
                assert p == 4  # the part without a joint falls back to random
                continue
            q = check_pairwise(poses, src, joint, s.graph, p, slot, N_KEEP)
            qs.setdefault(joint[p, slot], []).append(q)
            n_checked += 1
    assert n_checked == (N_PARTS - 1) * (N_CAP - N_KEEP)
    # Both roles (child and parent) of every joint are used and joint values spread over the limits.
    assert set(qs) == set(range(len(JOINTS)))
    for j, values in qs.items():
        lower, upper = s.graph.limits[j]
        if upper > lower:
            assert np.ptp(values) > 0.5 * (upper - lower)
    for j in range(len(JOINTS)):
        roles = {p for p in range(N_PARTS) if (joint[p] == j).any()}
        assert roles == {s.graph.parent[j], s.graph.child[j]}


def test_pairwise_joint_values_uniform(device, rng):
    """Pairwise proposals draw joint values uniformly within the limits (continuous: [-pi, pi]): a KS test
    per joint on ~1000 values recovered from the proposed poses in float64."""
    from scipy.stats import kstest

    n_keep, n_cap = 40, 1040
    s = make_setup(rng, device)
    g = s.graph
    poses_w = wp.array(
        random_particles(rng, N_PARTS, n_cap).astype(np.float32), dtype=wp.transform, device=device
    )
    buf = R.AugmentBuffers.allocate(N_PARTS, n_cap, device)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    pair_only = wp.array([wp.vec3(0.0, 1.0, 0.0)], dtype=wp.vec3, device=device)
    R.augment(poses_w, n_keep, seed, pair_only, g, s.pixels, 0.02, 0.3, buf, device)
    x = pq_to_matrix(poses_w.numpy())
    kind, src, joint = buf.kind.numpy(), buf.src.numpy(), buf.joint.numpy()
    qs = {j: [] for j in range(len(JOINTS))}
    for p in range(N_PARTS):
        slots = np.arange(n_keep, n_cap)
        if p == 4:  # no joint: random fallback
            assert (kind[p, slots] == int(aug_k.AUG_RANDOM)).all()
            continue
        assert (kind[p, slots] == int(aug_k.AUG_PAIR)).all()
        j, other = joint[p, slots], src[p, slots]
        is_child = g.child[j] == p
        x_other = x[np.where(is_child, g.parent[j], g.child[j]), other]
        x_parent = np.where(is_child[:, None, None], x_other, x[p, slots])
        x_child = np.where(is_child[:, None, None], x[p, slots], x_other)
        t = np.linalg.inv(x_parent @ g.origin[j]) @ x_child @ np.linalg.inv(g.child_offset[j])
        rot_q = np.einsum("ni,ni->n", Rotation.from_matrix(t[:, :3, :3]).as_rotvec(), g.axis[j])
        lin_q = np.einsum("ni,ni->n", t[:, :3, 3], g.axis[j])
        is_rot = np.isin(g.type[j], [int(JointType.REVOLUTE), int(JointType.CONTINUOUS)])
        for jj, q in zip(j, np.where(is_rot, rot_q, lin_q), strict=True):
            qs[int(jj)].append(q)
    for j in range(len(JOINTS)):
        lower, upper = g.limits[j]
        if g.type[j] == int(JointType.FIXED):
            np.testing.assert_allclose(qs[j], 0.0, atol=1e-5)
            continue
        q = np.asarray(qs[j])
        assert len(q) > 700
        assert (q >= lower - 1e-5).all() and (q <= upper + 1e-5).all()
        # Under uniformity the p-value is U(0, 1): it is below 1e-6 by chance once in a million runs. A
        # skewed draw (u^2: KS distance 1/4) gives sqrt(n) D ~ 8 here, a p-value ~ 1e-50.
        assert kstest(q, "uniform", args=(lower, upper - lower)).pvalue > 1e-6, j


def check_unary(poses, src, s: Setup, p: int, slot: int) -> None:
    """Assert the part centre of a unary proposal is the back-projection of a valid heat pixel."""
    x = pq_to_matrix(poses[p, slot])
    c = x[:3, :3] @ s.center[p] + x[:3, 3]
    u = K[0, 0] * c[0] / c[2] + K[0, 2]
    v = K[1, 1] * c[1] / c[2] + K[1, 2]
    iu, iv = int(np.rint(u)), int(np.rint(v))  # OpenCV's K: the pixel centre projects to (iu, iv)
    np.testing.assert_allclose([u - iu, v - iv], [0.0, 0.0], atol=1e-3)
    assert src[p, slot] == iv * W + iu
    assert s.heat[p, iv, iu] > THRESHOLD and s.depth[iv, iu] > 0
    np.testing.assert_allclose(c[2], s.depth[iv, iu], rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(poses[p, slot, 3:]), 1.0, atol=1e-5)


def test_unary_proposals_on_heat_pixels(device, rng):
    """Unary proposals put the part centre on a back-projected heat pixel at its observed depth."""
    s = make_setup(rng, device)
    poses, kind, src, joint = run_augment(s, device, (1.0, 0.0, 0.0))
    n_checked = 0
    for p in range(N_PARTS):
        for slot in range(N_KEEP, N_CAP):
            if p == 3:
                assert kind[p, slot] == int(aug_k.AUG_RANDOM)  # no heat: random fallback
                continue
            assert kind[p, slot] == int(aug_k.AUG_UNARY)
            check_unary(poses, src, s, p, slot)
            n_checked += 1
    assert n_checked == (N_PARTS - 1) * (N_CAP - N_KEEP)
    # Orientations are not all the same (uniform draws).
    quats = poses[0, N_KEEP:, 3:]
    assert np.abs(quats @ quats[0]).min() < 0.9


def test_unary_pixel_frequencies(device, rng):
    """Init draws pixels in proportion to heat (thresholded, valid depth) and orientations uniformly."""
    heat = np.zeros((1, 3, 4), np.float32)
    heat[0, 0, 1], heat[0, 1, 2], heat[0, 2, 3], heat[0, 2, 0] = 0.4, 0.8, 1.0, 0.9
    heat[0, 1, 1] = 0.2  # below threshold
    depth = np.full((3, 4), 0.7, np.float32)
    depth[2, 0] = 0.0  # missing depth
    n = 20000
    pixels = R.PixelProposals.build(heat, depth, K, np.zeros((1, 3)), THRESHOLD, device)
    poses = wp.zeros((1, n), dtype=wp.transform, device=device)
    buf = R.AugmentBuffers.allocate(1, n, device)
    seed = wp.array([1], dtype=int, device=device)
    R.init_unary(poses, seed, pixels, np.zeros(3), 0.0, buf, device)
    counts = np.bincount(buf.src.numpy()[0], minlength=12)
    w = np.where((heat[0] > THRESHOLD) & (depth > 0), heat[0], 0.0).ravel()
    expected = n * w / w.sum()
    np.testing.assert_array_equal(counts[w == 0], 0)
    # 5 sigma binomial tolerance.
    sd = np.sqrt(expected * (1 - w / w.sum()))
    assert np.all(np.abs(counts - expected)[w > 0] < 5 * sd[w > 0])
    # Uniform orientations: each rotation-matrix entry has mean 0 and variance 1/3.
    rot = Rotation.from_quat(poses.numpy()[0, :, 3:].astype(np.float64)).as_matrix().reshape(n, 9)
    np.testing.assert_allclose(rot.mean(axis=0), 0.0, atol=0.03)
    np.testing.assert_allclose(rot.var(axis=0), 1.0 / 3.0, atol=0.03)


def test_random_proposals_near_existing(device, rng):
    """Random proposals are Gaussian perturbations (std rand_pos, rand_rot) of a current particle."""
    s = make_setup(rng, device)
    rand_pos, rand_rot = 0.02, 0.2
    poses, kind, src, joint = run_augment(s, device, (0.0, 0.0, 1.0), rand_pos=rand_pos, rand_rot=rand_rot)
    assert (kind[:, N_KEEP:] == int(aug_k.AUG_RANDOM)).all()
    assert (src[:, N_KEEP:] >= 0).all() and (src[:, N_KEEP:] < N_KEEP).all()
    base = np.take_along_axis(poses, src[:, N_KEEP:, None], axis=1)
    dp = (poses[:, N_KEEP:, :3] - base[..., :3]).reshape(-1, 3)
    r_new = Rotation.from_quat(poses[:, N_KEEP:, 3:].reshape(-1, 4))
    r_old = Rotation.from_quat(base[..., 3:].reshape(-1, 4))
    dr = (r_old.inv() * r_new).as_rotvec()
    assert np.abs(dp).max() < 6 * rand_pos and np.abs(dr).max() < 6 * rand_rot
    np.testing.assert_allclose(dp.std(), rand_pos, rtol=0.15)
    np.testing.assert_allclose(dr.std(), rand_rot, rtol=0.15)
    np.testing.assert_allclose(np.linalg.norm(poses[:, N_KEEP:, 3:], axis=-1), 1.0, atol=1e-5)


def test_init_unary_then_neighbours(device, rng):
    """Init: own heat -> unary; else a heated neighbour -> pairwise; else object union heat; else fallback."""
    # Object A: parts 0 (heat) - 1 (no heat) - 2 (no heat); object B: part 3 (no heat, alone).
    graph = make_graph(
        4, [(0, 1, JointType.REVOLUTE, -0.3, 0.6), (1, 2, JointType.PRISMATIC, -0.02, 0.04)], rng, device
    )
    heat, depth = random_observation(rng, 4)
    heat[1:] = 0.0
    center = rng.normal(scale=0.05, size=(4, 3))
    pixels = R.PixelProposals.build(
        heat, depth, K, center, THRESHOLD, device, part_object=np.array([0, 0, 0, 1])
    )
    np.testing.assert_array_equal(pixels.has_heat.numpy(), [1, 0, 0, 0])
    np.testing.assert_array_equal(pixels.valid.numpy(), [1, 1, 1, 0])
    n_cap = 64
    poses_w = wp.zeros((4, n_cap), dtype=wp.transform, device=device)
    buf = R.AugmentBuffers.allocate(4, n_cap, device)
    seed = wp.array([9], dtype=int, device=device)
    fallback = R.fallback_point(depth, K)
    R.init_unary(poses_w, seed, pixels, fallback, 0.03, buf, device)
    R.init_from_neighbours(poses_w, seed, pixels.has_heat, graph, buf, device)
    poses, kind, src, joint = (a.numpy() for a in (poses_w, buf.kind, buf.src, buf.joint))
    poses = poses.astype(np.float64)
    # Part 2 draws from the union of object A's heat, i.e. part 0's pixels.
    s = Setup(graph, poses, np.stack([heat[0], heat[0], heat[0], heat[3]]), depth, center, pixels)
    for slot in range(n_cap):
        for p in (0, 2):
            assert kind[p, slot] == int(aug_k.AUG_UNARY)
            check_unary(poses, src, s, p, slot)
        assert kind[1, slot] == int(aug_k.AUG_PAIR) and joint[1, slot] == 0
        check_pairwise(poses, src, joint, graph, 1, slot, n_cap)
        assert kind[3, slot] == int(aug_k.AUG_RANDOM)
    c3 = np.einsum("nij,j->ni", pq_to_matrix(poses[3])[:, :3, :3], center[3]) + poses[3, :, :3]
    np.testing.assert_allclose(c3.mean(axis=0), fallback, atol=4 * 0.03 / np.sqrt(n_cap))
    np.testing.assert_allclose(c3.std(axis=0), 0.03, rtol=0.35)
    valid = depth[depth > 0]
    np.testing.assert_allclose(fallback[2], np.median(valid), rtol=1e-6)
    # n_src: part 1 hangs from part 0's first 10 slots only, still through the joint; out of range refused.
    R.init_from_neighbours(poses_w, seed, pixels.has_heat, graph, buf, device, n_src=10)
    poses, src, joint = poses_w.numpy().astype(np.float64), buf.src.numpy(), buf.joint.numpy()
    assert src[1].max() < 10 and len(np.unique(src[1])) == 10
    for slot in range(n_cap):
        check_pairwise(poses, src, joint, graph, 1, slot, 10)
    for bad in (0, n_cap + 1):
        with pytest.raises(ValueError, match="n_src"):
            R.init_from_neighbours(poses_w, seed, pixels.has_heat, graph, buf, device, n_src=bad)


def test_same_seed_same_proposals(device, rng):
    """The same seed value gives identical proposals; advance_seed gives different ones."""
    s = make_setup(rng, device)
    frac = (0.2, 0.5, 0.3)
    a = run_augment(s, device, frac, seed_value=11)
    b = run_augment(s, device, frac, seed_value=11)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    poses = wp.array(s.poses0.astype(np.float32), dtype=wp.transform, device=device)
    seed = wp.array([11], dtype=int, device=device)
    wp.launch(advance_seed, dim=1, inputs=[seed], device=device)
    buf = R.AugmentBuffers.allocate(N_PARTS, N_CAP, device)
    aug_frac = wp.array([frac], dtype=wp.vec3, device=device)
    R.augment(poses, N_KEEP, seed, aug_frac, s.graph, s.pixels, 0.02, 0.3, buf, device)
    c = poses.numpy()
    assert seed.numpy()[0] == 12
    assert not np.allclose(c[:, N_KEEP:], a[0][:, N_KEEP:])
    np.testing.assert_array_equal(c[:, :N_KEEP], a[0][:, :N_KEEP].astype(np.float32))


def test_no_augmented_slots_is_noop(device, rng):
    """With n_cap == N the augmentation launch is skipped and the particles are unchanged."""
    s = make_setup(rng, device)
    poses = wp.array(s.poses0.astype(np.float32), dtype=wp.transform, device=device)
    buf = R.AugmentBuffers.allocate(N_PARTS, N_CAP, device)
    seed = wp.array([0], dtype=int, device=device)
    frac = wp.array([(0.3, 0.3, 0.4)], dtype=wp.vec3, device=device)
    R.augment(poses, N_CAP, seed, frac, s.graph, s.pixels, 0.02, 0.3, buf, device)
    np.testing.assert_array_equal(poses.numpy(), s.poses0.astype(np.float32))


def test_cuda_graph_replay_matches_eager(device, rng):
    """A captured iteration (schedule, augment, resample, diffuse, anneal, seed) replays like eager runs."""
    if not device.startswith("cuda"):
        pytest.skip("graph capture needs CUDA")
    s = make_setup(rng, device)
    config = Config()
    log_w = wp.array(rng.normal(size=(N_PARTS, N_CAP)).astype(np.float32), dtype=float, device=device)

    def make_state():
        return {
            "poses": wp.array(s.poses0.astype(np.float32), dtype=wp.transform, device=device),
            "poses_b": wp.zeros((N_PARTS, N_CAP), dtype=wp.transform, device=device),
            "seed": wp.array([3], dtype=int, device=device),
            "iteration": wp.zeros(1, dtype=int, device=device),
            "noise": wp.array([1.0], dtype=float, device=device),
            "frac": wp.zeros(1, dtype=wp.vec3, device=device),
            "aug": R.AugmentBuffers.allocate(N_PARTS, N_CAP, device),
            "res": R.ResampleBuffers.allocate(N_PARTS, N_CAP, N_KEEP, device),
            "centre": wp.zeros(N_PARTS, dtype=wp.vec3, device=device),
        }

    def step(st):
        R.aug_schedule(st["iteration"], config, st["frac"], device)
        R.augment(
            st["poses"], N_KEEP, st["seed"], st["frac"], s.graph, s.pixels, 0.02, 0.3, st["aug"], device
        )
        R.resample(st["poses"], log_w, st["seed"], st["res"], st["poses_b"], device)
        R.diffuse(st["poses_b"], st["seed"], st["noise"], st["centre"], 0.01, 0.1, N_KEEP, device)
        wp.copy(st["poses"], st["poses_b"])
        R.anneal(st["noise"], config.anneal, config.diffuse_min_scale, device)
        wp.launch(advance_seed, dim=1, inputs=[st["seed"]], device=device)
        R.advance_iteration(st["iteration"], device)

    eager = make_state()
    snapshots = []
    for _ in range(3):
        step(eager)
        snapshots.append((eager["poses"].numpy().copy(), eager["res"].idx.numpy().copy()))
    graphed = make_state()
    with wp.ScopedCapture(device=device) as capture:
        step(graphed)
    for poses_want, idx_want in snapshots:
        wp.capture_launch(capture.graph)
        np.testing.assert_array_equal(graphed["poses"].numpy(), poses_want)
        np.testing.assert_array_equal(graphed["res"].idx.numpy(), idx_want)
    assert graphed["seed"].numpy()[0] == 6 and graphed["iteration"].numpy()[0] == 3
    assert not np.array_equal(snapshots[0][0], snapshots[1][0])


def test_principal_axis_known_cases(rng):
    """A noisy segment has its direction as axis (centroid its weighted mean); a disc and < 3 points none."""
    from wbp.geometry import principal_axis

    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    t = rng.uniform(-0.1, 0.1, size=200)
    pts = np.array([0.1, -0.2, 0.7]) + t[:, None] * d + rng.normal(scale=0.002, size=(200, 3))
    w = rng.uniform(0.5, 1.0, size=200)
    c, a = principal_axis(pts, w)
    np.testing.assert_allclose(c, (pts * w[:, None]).sum(0) / w.sum(), atol=1e-12)
    assert a is not None and abs(a @ d) > 0.999
    ang = rng.uniform(0, 2 * np.pi, size=500)
    r = np.sqrt(rng.uniform(size=500)) * 0.05
    disc = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(500)], axis=1)
    assert principal_axis(disc)[1] is None
    assert principal_axis(pts[:2])[1] is None
    assert principal_axis(pts, np.zeros(200))[1] is None


def axis_setup(device, model_points, strip=True):
    """A diagonal heat strip on a plane at 0.8 m; returns (pixels, heat, depth, expected axis)."""
    heat = np.zeros((1, H, W), np.float32)
    for k in range(2, 11):
        heat[0, k, k + 2] = 0.9 if strip else 0.0
    if not strip:
        heat[0, 4:8, 5:9] = 0.9  # a square blob: no long axis
    depth = np.full((H, W), 0.8, np.float32)
    pixels = R.PixelProposals.build(
        heat, depth, K, np.zeros((1, 3)), THRESHOLD, device, part_points=[model_points], axis_ratio=1.5
    )
    axis = np.array([0.8 / K[0, 0], 0.8 / K[1, 1], 0.0])
    return pixels, heat, depth, axis / np.linalg.norm(axis)


def test_heat_axis_of_a_strip(device, rng):
    """The observed axis of a diagonal strip at constant depth is its back-projected direction; a square
    blob, or a model part without a long axis, gives no axis."""
    rod = np.stack([rng.uniform(-0.05, 0.08, 300), rng.normal(0, 0.004, 300), rng.normal(0, 0.004, 300)], 1)
    pixels, heat, depth, axis = axis_setup(device, rod)
    assert abs(pixels.heat_axis.numpy()[0].astype(np.float64) @ axis) > 1 - 1e-5
    # The model axis is the rod points' principal axis (SVD reference), near x (~10x the others' spread).
    ref_axis = np.linalg.svd(rod - rod.mean(0), full_matrices=False)[2][0]
    assert abs(pixels.model_axis.numpy()[0].astype(np.float64) @ ref_axis) > 1 - 1e-6
    np.testing.assert_allclose(np.abs(pixels.model_axis.numpy()[0]), [1, 0, 0], atol=0.1)
    np.testing.assert_allclose(pixels.model_centre.numpy()[0], rod.mean(0), atol=1e-6)
    pts = back_project(depth, K)[heat[0] > THRESHOLD]
    np.testing.assert_allclose(pixels.heat_centre.numpy()[0], pts.mean(0), atol=1e-6)
    assert not pixels_have_axis(axis_setup(device, rod, strip=False)[0])
    ball = rng.normal(size=(300, 3)) * 0.02
    assert not pixels_have_axis(axis_setup(device, ball)[0])
    assert not pixels_have_axis(R.PixelProposals.build(heat, depth, K, np.zeros((1, 3)), THRESHOLD, device))


def pixels_have_axis(pixels) -> bool:
    return bool(np.any(pixels.heat_axis.numpy()) or np.any(pixels.model_axis.numpy()))


def draw_heat_proposals(path, pixels, n, frac, seed_value, device):
    """n heat proposals of part 0 through the initialisation or the augmentation (all of its slots unary):
    (poses (n, 7) float64, kind, src)."""
    seed = wp.array([seed_value], dtype=int, device=device)
    if path == "init":
        poses_w = wp.zeros((1, n), dtype=wp.transform, device=device)
        buf = R.AugmentBuffers.allocate(1, n, device)
        R.init_unary(poses_w, seed, pixels, np.zeros(3), 0.0, buf, device, axis_frac=frac)
        return poses_w.numpy().astype(np.float64)[0], buf.kind.numpy()[0], buf.src.numpy()[0]
    graph = make_graph(1, [], np.random.default_rng(0), device)
    poses_w = wp.zeros((1, n + 1), dtype=wp.transform, device=device)
    buf = R.AugmentBuffers.allocate(1, n + 1, device)
    unary_only = wp.array([wp.vec3(1.0, 0.0, 0.0)], dtype=wp.vec3, device=device)
    R.augment(poses_w, 1, seed, unary_only, graph, pixels, 0.02, 0.3, buf, device, axis_frac=frac)
    return poses_w.numpy().astype(np.float64)[0, 1:], buf.kind.numpy()[0, 1:], buf.src.numpy()[0, 1:]


@pytest.mark.parametrize("path", ["init", "augment"])
def test_axis_proposals(device, rng, path):
    """With init_axis_frac (aug_axis_frac), that share of the init slots (augmentation unary slots) turn the
    model axis onto +-the observed one (signs and rolls spread), with the model's point centroid on the
    observed line at the drawn pixel's position along it; the rest are the paper's uniform proposals. A part
    without axes gets none."""
    rod = np.stack([rng.uniform(-0.05, 0.08, 300), rng.normal(0, 0.004, 300), rng.normal(0, 0.004, 300)], 1)
    pixels, heat, depth, _ = axis_setup(device, rod)
    n, frac = 4000, 0.3
    poses, kind, src = draw_heat_proposals(path, pixels, n, frac, int(rng.integers(1 << 30)), device)
    assert (kind == int(aug_k.AUG_UNARY)).all()
    m_axis = pixels.model_axis.numpy()[0].astype(np.float64)
    m_centre = pixels.model_centre.numpy()[0].astype(np.float64)
    h_axis = pixels.heat_axis.numpy()[0].astype(np.float64)
    h_centre = pixels.heat_centre.numpy()[0].astype(np.float64)
    rot = Rotation.from_quat(poses[:, 3:])
    turned = rot.apply(m_axis)
    along = turned @ h_axis
    # The paper's proposal puts the part centre (here the origin) on the drawn pixel; an axis proposal puts
    # the point centroid (1.5 cm from the origin along the model axis) on the observed line instead. Sorting
    # the slots by position, not by orientation, leaves uniform draws that happen to lie along the axis
    # (about 1e-5 of them within the tolerance below) with the paper's.
    pixel_points = back_project(depth, K).reshape(-1, 3)[src]
    paper = np.linalg.norm(poses[:, :3] - pixel_points, axis=1) < 1e-5
    aligned = ~paper
    k = aligned.sum()
    assert abs(k - frac * n) < 5 * np.sqrt(n * frac * (1 - frac))
    assert (np.abs(along[aligned]) > 1 - 1e-5).all()
    # The paper's slots have uniform orientations: the turned model axis averages to zero.
    np.testing.assert_allclose(turned[paper].mean(axis=0), 0.0, atol=5 / np.sqrt(3 * paper.sum()))
    # Both signs, and rolls spread about the axis: a model vector normal to the axis turns all around it.
    assert abs(np.mean(along[aligned] > 0) - 0.5) < 5 * 0.5 / np.sqrt(k)
    normal = np.cross(m_axis, [0.0, 0.0, 1.0])
    roll = rot[aligned].apply(normal / np.linalg.norm(normal))
    for sign in (along[aligned] > 0, along[aligned] < 0):
        np.testing.assert_allclose(roll[sign].mean(axis=0), 0.0, atol=5 / np.sqrt(sign.sum()))
    # Position: the point centroid lies on the observed line, at the drawn pixel's coordinate along it.
    centre = rot[aligned].apply(m_centre) + poses[aligned, :3]
    expect = h_centre + np.outer((pixel_points[aligned] - h_centre) @ h_axis, h_axis)
    np.testing.assert_allclose(centre, expect, atol=2e-5)
    assert (heat[0].ravel()[src] > THRESHOLD).all()
    # A part without a model axis gets no axis proposals, even at axis_frac 1.
    ball_pixels = axis_setup(device, rng.normal(size=(300, 3)) * 0.02)[0]
    poses, _, src = draw_heat_proposals(path, ball_pixels, n, 1.0, 7, device)
    np.testing.assert_allclose(poses[:, :3], back_project(depth, K).reshape(-1, 3)[src], atol=1e-5)


@pytest.mark.parametrize("path", ["init", "augment"])
def test_axis_frac_zero_is_the_paper_init(device, rng, path):
    """init_axis_frac (aug_axis_frac) 0 draws exactly what the paper's init (augmentation) draws (same seed,
    same stream), with axes or without."""
    rod = np.stack([rng.uniform(-0.05, 0.08, 300), rng.normal(0, 0.004, 300), rng.normal(0, 0.004, 300)], 1)
    with_axes, heat, depth, _ = axis_setup(device, rod)
    without = R.PixelProposals.build(heat, depth, K, np.zeros((1, 3)), THRESHOLD, device)
    out = [draw_heat_proposals(path, pixels, 256, 0.0, 3, device) for pixels in (with_axes, without)]
    for a, b in zip(out[0], out[1], strict=True):
        np.testing.assert_array_equal(a, b)
