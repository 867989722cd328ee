"""Tests of the joint pairwise potential (kernels/pairwise.py) against a float64 NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from wbp.geometry import matrix_to_pq, pq_to_matrix
from wbp.kernels import pairwise as pairwise_k
from wbp.messages import JointArrays, launch_joint_state, launch_messages, launch_pairwise
from wbp.model import joint_motion
from wbp.types import JointType

SIGMA_T = 0.01
SIGMA_R = 0.1
TYPES = (JointType.FIXED, JointType.REVOLUTE, JointType.CONTINUOUS, JointType.PRISMATIC)


# ---------------------------------------------------------------------------------------------------------
# float64 NumPy reference (4x4 matrices), vectorised over a batch of pairs.


def rot_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi] of rotation matrices (..., 3, 3)."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).magnitude().reshape(R.shape[:-2])


def axis_rotations(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of angle[k] about axis[k]."""
    return Rotation.from_rotvec(axis * angle[:, None]).as_matrix()


def ref_relative(origin, child_offset, X_parent, X_child) -> np.ndarray:
    """T_rel = (X_parent origin)^-1 X_child child_offset^-1, batched (n, 4, 4)."""
    return np.linalg.inv(X_parent @ origin) @ X_child @ np.linalg.inv(child_offset)


def ref_project(jtype, axis, lower, upper, T_rel):
    """Nearest valid configuration of each relative transform. Returns (q*, d_t, d_r), each (n,).

    Revolute: the in-limit representative theta + 2 pi k of the twist angle (the smallest one), else the
    limit whose rotation is nearer to R_rel (measured with rotation matrices, not the kernel's formula).
    """
    jtype = np.asarray(jtype)
    n = len(jtype)
    R = T_rel[:, :3, :3]
    t = T_rel[:, :3, 3]
    quat = Rotation.from_matrix(R).as_quat()
    quat = np.where(quat[:, 3:4] < 0.0, -quat, quat)
    theta = 2.0 * np.arctan2(np.sum(quat[:, :3] * axis, axis=1), quat[:, 3])

    reps = theta[:, None] + 2.0 * np.pi * np.arange(-3, 4)[None, :]
    inside = (reps >= lower[:, None]) & (reps <= upper[:, None])
    q_in = np.where(inside, reps, np.inf).min(axis=1)
    d_lower = rot_angle(np.swapaxes(axis_rotations(axis, lower), 1, 2) @ R)
    d_upper = rot_angle(np.swapaxes(axis_rotations(axis, upper), 1, 2) @ R)
    q_rev = np.where(inside.any(axis=1), q_in, np.where(d_upper <= d_lower, upper, lower))

    q = np.zeros(n)
    rot = (jtype == JointType.REVOLUTE) | (jtype == JointType.CONTINUOUS)
    q = np.where(jtype == JointType.REVOLUTE, q_rev, q)
    q = np.where(jtype == JointType.CONTINUOUS, theta, q)
    q = np.where(jtype == JointType.PRISMATIC, np.clip(np.sum(t * axis, axis=1), lower, upper), q)

    R_valid = np.where(rot[:, None, None], axis_rotations(axis, q), np.eye(3))
    t_valid = np.where((jtype == JointType.PRISMATIC)[:, None], axis * q[:, None], 0.0)
    d_t = np.linalg.norm(t - t_valid, axis=1)
    d_r = rot_angle(np.swapaxes(R_valid, 1, 2) @ R)
    # The kernel's documented float32 round-off threshold.
    d_t = np.where(d_t < float(pairwise_k.EPS_T), 0.0, d_t)
    d_r = np.where(d_r < float(pairwise_k.EPS_R), 0.0, d_r)
    return q, d_t, d_r


def ref_log_psi(d_t, d_r, sigma_t=SIGMA_T, sigma_r=SIGMA_R):
    """log psi = -(d_t / sigma_t + d_r / sigma_r)."""
    return -(d_t / sigma_t + d_r / sigma_r)


# ---------------------------------------------------------------------------------------------------------
# Random inputs.


def random_pose(rng: np.random.Generator, scale: float, n: int | None = None) -> np.ndarray:
    """Random rigid transforms (4x4, or (n, 4, 4)) with normal translations of the given scale."""
    m = np.zeros((1 if n is None else n, 4, 4))
    m[:, :3, :3] = Rotation.random(len(m), random_state=rng).as_matrix()
    m[:, :3, 3] = rng.normal(scale=scale, size=(len(m), 3))
    m[:, 3, 3] = 1.0
    return m[0] if n is None else m


def camera_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random part poses in front of the camera (about 0.5 m away)."""
    m = random_pose(rng, 0.1, n)
    m[:, 2, 3] += 0.5
    return m


def random_joints(rng: np.random.Generator, n: int, wide: bool = True):
    """n random joints: (type, axis, lower, upper, origin, child_offset) arrays, all four types."""
    jtype = np.array([TYPES[k % 4] for k in range(n)])
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    lower = rng.uniform(-2.5, 0.0, n)
    upper = rng.uniform(0.0, 2.5, n)
    if wide:
        # Some revolute joints span more than a turn: several representatives of an angle are in the limits.
        wide_rev = (jtype == JointType.REVOLUTE) & (rng.uniform(size=n) < 0.3)
        lower = np.where(wide_rev, rng.uniform(-5.0, -3.5, n), lower)
        upper = np.where(wide_rev, rng.uniform(3.5, 5.0, n), upper)
    prism = jtype == JointType.PRISMATIC
    lower = np.where(prism, lower * 0.04, lower)
    upper = np.where(prism, upper * 0.04, upper)
    lower = np.where(jtype == JointType.CONTINUOUS, -np.pi, np.where(jtype == JointType.FIXED, 0.0, lower))
    upper = np.where(jtype == JointType.CONTINUOUS, np.pi, np.where(jtype == JointType.FIXED, 0.0, upper))
    origin = random_pose(rng, 0.05, n)
    child_offset = random_pose(rng, 0.03, n)
    return jtype, axis, lower, upper, origin, child_offset


def through_joint(jtype, axis, origin, child_offset, X_parent, q) -> np.ndarray:
    """Child poses X_parent origin motion(q) child_offset (n, 4, 4)."""
    motion = np.stack([joint_motion(JointType(t), a, v) for t, a, v in zip(jtype, axis, q, strict=True)])
    return X_parent @ origin @ motion @ child_offset


class Joints:
    """The device joint arrays of random joints (the model part of pairwise_kernel's inputs)."""

    def __init__(self, jtype, axis, lower, upper, origin, child_offset, device):
        n = len(jtype)
        self.arrays = JointArrays(
            joint_parent=wp.zeros(n, dtype=wp.int32, device=device),
            joint_child=wp.zeros(n, dtype=wp.int32, device=device),
            joint_type=wp.array(np.asarray(jtype, dtype=np.int32), dtype=wp.int32, device=device),
            joint_axis=wp.array(axis.astype(np.float32), dtype=wp.vec3, device=device),
            joint_limits=wp.array(
                np.stack([lower, upper], 1).astype(np.float32), dtype=wp.vec2, device=device
            ),
            joint_origin=upload_poses(origin, device),
            joint_child_offset=upload_poses(child_offset, device),
            part_adj_start=wp.zeros(1, dtype=wp.int32, device=device),
            part_adj_joint=wp.zeros(0, dtype=wp.int32, device=device),
            part_offset=[0],
            joint_offset=[0],
            n_parts=0,
            n_joints=n,
            device=wp.get_device(device),
        )


def upload_poses(m: np.ndarray, device) -> wp.array:
    """(..., 4, 4) float64 matrices as a wp.transform array of the leading shape."""
    return wp.array(matrix_to_pq(m).astype(np.float32), dtype=wp.transform, device=device)


def pq_to_matrix_f32(m: np.ndarray) -> np.ndarray:
    """The transforms after the round trip through float32 pose vectors (what the kernel reads)."""
    return pq_to_matrix(matrix_to_pq(m).astype(np.float32).astype(np.float64))


def run_pairwise(joints: Joints, X_parent, X_child, device, sigma_t=SIGMA_T, sigma_r=SIGMA_R):
    """Run the pairwise kernel on pair k = joint k. Returns (log psi, q*, d_t, d_r) as NumPy arrays."""
    n = len(X_parent)
    log_psi = wp.zeros(n, dtype=float, device=device)
    q = wp.zeros(n, dtype=float, device=device)
    err = wp.zeros(n, dtype=wp.vec2, device=device)
    launch_pairwise(
        joints.arrays,
        wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=device),
        upload_poses(X_parent, device),
        upload_poses(X_child, device),
        sigma_t,
        sigma_r,
        log_psi,
        q,
        err,
        device=device,
    )
    e = err.numpy()
    return log_psi.numpy(), q.numpy(), e[:, 0], e[:, 1]


# ---------------------------------------------------------------------------------------------------------


def test_matches_reference_on_random_pairs(device, rng):
    """log psi, d_t, d_r and q* equal the float64 reference on random and near-valid pairs of every type."""
    n = 800
    jtype, axis, lower, upper, origin, child_offset = random_joints(rng, n)
    X_parent = camera_poses(rng, n)
    # Half the children anywhere, half through the joint at a value up to 2 rad / 8 cm past the limits,
    # then perturbed: every branch of the projection (inside, past either limit, round the circle) is hit.
    q_gen = rng.uniform(lower - 2.0, upper + 2.0)
    q_gen = np.where(jtype == JointType.PRISMATIC, rng.uniform(lower - 0.08, upper + 0.08), q_gen)
    near = through_joint(jtype, axis, origin, child_offset, X_parent, q_gen) @ random_pose(rng, 0.003, n)
    noise = Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3))).as_matrix()
    near[:, :3, :3] = near[:, :3, :3] @ noise
    X_child = np.where((np.arange(n) % 2 == 0)[:, None, None], camera_poses(rng, n), near)

    joints = Joints(jtype, axis, lower, upper, origin, child_offset, device)
    log_psi, q, d_t, d_r = run_pairwise(joints, X_parent, X_child, device)
    # The reference sees the poses the kernel saw (rounded to float32), so only the arithmetic differs.
    rt = pq_to_matrix_f32
    q_ref, d_t_ref, d_r_ref = ref_project(
        jtype, axis, lower, upper, ref_relative(rt(origin), rt(child_offset), rt(X_parent), rt(X_child))
    )
    np.testing.assert_allclose(d_t, d_t_ref, rtol=1e-5, atol=1e-4 * SIGMA_T)
    np.testing.assert_allclose(d_r, d_r_ref, rtol=1e-5, atol=1e-4 * SIGMA_R)
    np.testing.assert_allclose(log_psi, ref_log_psi(d_t_ref, d_r_ref), rtol=1e-5, atol=2e-4)

    # q* is compared where it is well defined: not where the twist is undefined (rotation by ~pi about a
    # perpendicular axis), nor where an out-of-limit angle is (almost) equally near both limits.
    T_rel = ref_relative(rt(origin), rt(child_offset), rt(X_parent), rt(X_child))
    quat = Rotation.from_matrix(T_rel[:, :3, :3]).as_quat()
    twist_norm = np.hypot(np.sum(quat[:, :3] * axis, axis=1), quat[:, 3])
    d_lower = rot_angle(np.swapaxes(axis_rotations(axis, lower), 1, 2) @ T_rel[:, :3, :3])
    d_upper = rot_angle(np.swapaxes(axis_rotations(axis, upper), 1, 2) @ T_rel[:, :3, :3])
    rot = (jtype == JointType.REVOLUTE) | (jtype == JointType.CONTINUOUS)
    tie = (jtype == JointType.REVOLUTE) & (np.abs(d_lower - d_upper) < 1e-3)
    ok = ~rot | ((twist_norm > 1e-2) & ~tie)
    dq = q - q_ref
    dq = np.where(jtype == JointType.CONTINUOUS, np.angle(np.exp(1j * dq)), dq)  # +pi and -pi are one angle
    assert ok.sum() > 0.8 * n
    np.testing.assert_allclose(dq[ok], 0.0, atol=2e-4)


@pytest.mark.parametrize("at_limits", [False, True])
def test_valid_configurations_score_zero(device, rng, at_limits):
    """Poses generated through the joint at in-limit values score log psi == 0 and give back q, all types."""
    n = 400
    jtype, axis, lower, upper, origin, child_offset = random_joints(rng, n)
    q_gen = lower + (upper - lower) * (rng.integers(0, 2, n) if at_limits else rng.uniform(size=n))
    X_parent = camera_poses(rng, n)
    X_child = through_joint(jtype, axis, origin, child_offset, X_parent, q_gen)
    log_psi, q, d_t, d_r = run_pairwise(
        Joints(jtype, axis, lower, upper, origin, child_offset, device), X_parent, X_child, device
    )
    np.testing.assert_allclose(log_psi, 0.0, atol=1e-5)
    np.testing.assert_allclose(d_t, 0.0, atol=1e-7)
    np.testing.assert_allclose(d_r, 0.0, atol=1e-7)
    # q* is q itself, up to a whole turn for revolute joints spanning more than one and for continuous ones.
    dq = q - q_gen
    turns = (jtype == JointType.CONTINUOUS) | ((jtype == JointType.REVOLUTE) & (upper - lower > 2.0 * np.pi))
    dq = np.where(turns, np.angle(np.exp(1j * dq)), dq)
    np.testing.assert_allclose(dq, 0.0, atol=2e-4)


@pytest.mark.parametrize("jtype", [JointType.REVOLUTE, JointType.PRISMATIC])
def test_score_falls_monotonically_outside_limits(device, rng, jtype):
    """Past either limit, log psi = -excess / sigma: strictly falling as the value leaves the limits."""
    lower, upper = (-0.7, 1.1) if jtype == JointType.REVOLUTE else (-0.02, 0.05)
    sigma = SIGMA_R if jtype == JointType.REVOLUTE else SIGMA_T
    # Revolute excesses stay below half the gap round the circle (2 pi - 1.8) / 2, where the other limit
    # becomes the nearer one.
    excess = np.linspace(0.0, 2.0, 41) if jtype == JointType.REVOLUTE else np.linspace(0.0, 0.1, 41)
    q_gen = np.concatenate([upper + excess, lower - excess])
    n = len(q_gen)
    types = np.full(n, jtype)
    axis = np.tile(rng.normal(size=3), (n, 1))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    origin = np.tile(random_pose(rng, 0.05), (n, 1, 1))
    child_offset = np.tile(random_pose(rng, 0.03), (n, 1, 1))
    X_parent = np.tile(camera_poses(rng, 1), (n, 1, 1))
    X_child = through_joint(types, axis, origin, child_offset, X_parent, q_gen)
    joints = Joints(types, axis, np.full(n, lower), np.full(n, upper), origin, child_offset, device)
    log_psi, q, _, _ = run_pairwise(joints, X_parent, X_child, device)
    np.testing.assert_allclose(log_psi, -np.concatenate([excess, excess]) / sigma, atol=2e-4 / sigma)
    for half in (log_psi[: len(excess)], log_psi[len(excess) :]):
        assert half[0] == 0.0
        assert np.all(np.diff(half) < 0.0)
    np.testing.assert_allclose(q, np.concatenate([np.full(41, upper), np.full(41, lower)]), atol=1e-6)


def test_revolute_projects_round_the_circle(device):
    """An angle far below the limits [0, 1] but nearer to 1 going round projects to the upper limit."""
    axis = np.array([[0.0, 0.0, 1.0]])
    X_parent = np.eye(4)[None]
    X_child = through_joint([JointType.REVOLUTE], axis, np.eye(4)[None], np.eye(4)[None], X_parent, [-3.0])
    joints = Joints(
        [JointType.REVOLUTE], axis, np.array([0.0]), np.array([1.0]), np.eye(4)[None], np.eye(4)[None], device
    )
    log_psi, q, d_t, d_r = run_pairwise(joints, X_parent, X_child, device)
    np.testing.assert_allclose(q, [1.0], atol=1e-6)
    np.testing.assert_allclose(d_r, [2.0 * np.pi - 4.0], atol=1e-5)
    np.testing.assert_allclose(d_t, [0.0], atol=1e-7)


def test_revolute_nearer_limit_at_gap_midpoint(device, rng):
    """Angles 2-10 mrad either side of the middle of the out-of-limit gap project to the nearer limit round
    the circle (upper before the middle, lower after it): d_r = gap / 2 - |offset|, d_t = 0, as the float64
    reference gives; fixed offsets, so a decision moved off the middle fails on every seed."""
    offsets = np.array([-0.01, -0.005, -0.002, 0.002, 0.005, 0.01])
    # Fixed limit pairs (a small, a middling and a wide gap; one spanning pi) and random ones.
    limits = np.array([[0.0, 1.0], [-0.7, 1.1], [-2.9, 2.8], [-np.pi, 0.2]])
    limits = np.concatenate([limits, np.stack([rng.uniform(-2.5, 0.0, 4), rng.uniform(0.0, 2.5, 4)], 1)])
    lower, upper = np.repeat(limits[:, 0], len(offsets)), np.repeat(limits[:, 1], len(offsets))
    delta = np.tile(offsets, len(limits))
    n = len(delta)
    gap = 2.0 * np.pi - (upper - lower)
    q_gen = upper + 0.5 * gap + delta  # past the upper limit by half the gap, give or take delta
    jtype = np.full(n, JointType.REVOLUTE)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    origin = random_pose(rng, 0.05, n)
    child_offset = random_pose(rng, 0.03, n)
    X_parent = camera_poses(rng, n)
    X_child = through_joint(jtype, axis, origin, child_offset, X_parent, q_gen)
    joints = Joints(jtype, axis, lower, upper, origin, child_offset, device)
    log_psi, q, d_t, d_r = run_pairwise(joints, X_parent, X_child, device)
    nearer = np.where(delta < 0.0, upper, lower)
    np.testing.assert_allclose(q, nearer, atol=1e-5)
    np.testing.assert_allclose(d_r, 0.5 * gap - np.abs(delta), atol=2e-5)
    np.testing.assert_allclose(d_t, 0.0, atol=1e-7)
    np.testing.assert_allclose(log_psi, -(0.5 * gap - np.abs(delta)) / SIGMA_R, atol=2e-4)
    q_ref, _, d_r_ref = ref_project(
        jtype, axis, lower, upper, ref_relative(origin, child_offset, X_parent, X_child)
    )
    np.testing.assert_allclose(q_ref, nearer, atol=1e-12)
    np.testing.assert_allclose(d_r, d_r_ref, atol=2e-5)


def test_fixed_joint_any_perturbation_lowers_score(device, rng):
    """A fixed joint scores 0 at its configuration and strictly less after any perturbation, even 0.1 mm."""
    n = 300
    jtype = np.full(n, JointType.FIXED)
    axis = np.tile([1.0, 0.0, 0.0], (n, 1))
    origin = random_pose(rng, 0.05, n)
    child_offset = random_pose(rng, 0.03, n)
    X_parent = camera_poses(rng, n)
    X_valid = through_joint(jtype, axis, origin, child_offset, X_parent, np.zeros(n))
    scale = 10.0 ** rng.uniform(-4.0, -1.0, n)  # 0.1 mm .. 10 cm, 0.1 mrad .. 0.1 rad
    delta = np.zeros((n, 4, 4))
    delta[:] = np.eye(4)
    kind = np.arange(n) % 3  # translation only, rotation only, both
    # Unit directions times the scale: every perturbation is at least 0.1 mm or 0.1 mrad, ten times the
    # kernel's round-off dead zone (EPS_T = 1e-5 m, EPS_R = 1e-5 rad); a bare normal draw could fall in it.
    unit = rng.normal(size=(2, n, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
    delta[:, :3, 3] = np.where((kind != 1)[:, None], unit[0] * scale[:, None], 0.0)
    rotvec = np.where((kind != 0)[:, None], unit[1] * scale[:, None], 0.0)
    delta[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X_child = X_valid @ delta
    joints = Joints(jtype, axis, np.zeros(n), np.zeros(n), origin, child_offset, device)
    log_psi_valid, _, _, _ = run_pairwise(joints, X_parent, X_valid, device)
    log_psi, _, _, _ = run_pairwise(joints, X_parent, X_child, device)
    np.testing.assert_allclose(log_psi_valid, 0.0, atol=1e-5)
    assert np.all(log_psi < 0.0)
    _, d_t_ref, d_r_ref = ref_project(
        jtype, axis, np.zeros(n), np.zeros(n), ref_relative(origin, child_offset, X_parent, X_child)
    )
    big = (d_t_ref > 1e-3) | (d_r_ref > 1e-2)
    np.testing.assert_allclose(log_psi[big], ref_log_psi(d_t_ref, d_r_ref)[big], rtol=2e-3)


def test_both_message_directions_use_the_same_psi(device, rng):
    """The message kernel's per-pair log psi equals pairwise_kernel's for parent->child and child->parent."""
    n = 64
    jtype, axis, lower, upper, origin, child_offset = random_joints(rng, 4)
    for j in range(4):
        joint = Joints(
            jtype[j : j + 1],
            axis[j : j + 1],
            lower[j : j + 1],
            upper[j : j + 1],
            origin[j : j + 1],
            child_offset[j : j + 1],
            device,
        )
        arrays = joint.arrays
        arrays.joint_parent = wp.array([0], dtype=wp.int32, device=device)
        arrays.joint_child = wp.array([1], dtype=wp.int32, device=device)
        # Particles of the parent (row 0) and the child (row 1): near-valid pairs, so psi is informative.
        P = camera_poses(rng, n)
        q_gen = rng.uniform(lower[j] - 0.3, upper[j] + 0.3, n)
        C = through_joint(
            np.full(n, jtype[j]),
            np.tile(axis[j], (n, 1)),
            np.tile(origin[j], (n, 1, 1)),
            np.tile(child_offset[j], (n, 1, 1)),
            P,
            q_gen,
        )
        C = C @ random_pose(rng, 0.002, n)
        poses = upload_poses(np.stack([P, C]), device)
        # One sender per part (M = 1): message 0 at child particle i is psi(P[k0], C[i]); message 1 at parent
        # particle i is psi(P[i], C[k1]).
        k0, k1 = 5, 17
        sender_idx = wp.array(np.array([[k0], [k1]], dtype=np.int32), dtype=wp.int32, device=device)
        log_msg = wp.zeros((2, n), dtype=float, device=device)
        launch_messages(
            arrays,
            poses,
            wp.zeros((2, n), dtype=float, device=device),
            SIGMA_T,
            SIGMA_R,
            log_msg,
            device=device,
            sender_idx=sender_idx,
        )
        msg = log_msg.numpy()
        single = Joints(
            np.full(n, jtype[j]),
            np.tile(axis[j], (n, 1)),
            np.full(n, lower[j]),
            np.full(n, upper[j]),
            np.tile(origin[j], (n, 1, 1)),
            np.tile(child_offset[j], (n, 1, 1)),
            device,
        )
        psi_down, _, _, _ = run_pairwise(single, np.repeat(P[k0 : k0 + 1], n, 0), C, device)
        psi_up, _, _, _ = run_pairwise(single, P, np.repeat(C[k1 : k1 + 1], n, 0), device)
        np.testing.assert_allclose(msg[0], psi_down, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(msg[1], psi_up, rtol=1e-5, atol=1e-4)


def test_joint_state_recovers_joint_values(device, rng):
    """joint_state_kernel gives log psi 0 and the generating joint values for forward-kinematics poses."""
    jtype = np.array([JointType.REVOLUTE, JointType.PRISMATIC, JointType.CONTINUOUS, JointType.FIXED])
    _, axis, lower, upper, origin, child_offset = random_joints(rng, 4, wide=False)
    lower = np.array([-1.0, -0.02, -np.pi, 0.0])
    upper = np.array([1.5, 0.04, np.pi, 0.0])
    q_gen = np.array([0.7, 0.013, -2.9, 0.0])
    # A chain: part 0 -> 1 -> 2 -> 3 -> 4.
    poses = [camera_poses(rng, 1)[0]]
    for j in range(4):
        poses.append(
            through_joint(
                jtype[j : j + 1],
                axis[j : j + 1],
                origin[j : j + 1],
                child_offset[j : j + 1],
                poses[-1][None],
                q_gen[j : j + 1],
            )[0]
        )
    joints = Joints(jtype, axis, lower, upper, origin, child_offset, device).arrays
    joints.joint_parent = wp.array(np.arange(4, dtype=np.int32), dtype=wp.int32, device=device)
    joints.joint_child = wp.array(np.arange(1, 5, dtype=np.int32), dtype=wp.int32, device=device)
    log_psi = wp.zeros(4, dtype=float, device=device)
    q = wp.zeros(4, dtype=float, device=device)
    launch_joint_state(
        joints, upload_poses(np.stack(poses), device), SIGMA_T, SIGMA_R, log_psi, q, device=device
    )
    np.testing.assert_allclose(log_psi.numpy(), 0.0, atol=1e-5)
    np.testing.assert_allclose(q.numpy(), q_gen, atol=2e-5)
