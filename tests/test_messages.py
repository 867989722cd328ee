"""Tests of the fused message kernel and the reweight kernel (kernels/messages.py through wbp/messages.py)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp
from scipy.special import logsumexp
from test_pairwise import (
    SIGMA_R,
    SIGMA_T,
    pq_to_matrix_f32,
    ref_log_psi,
    ref_project,
    ref_relative,
    upload_poses,
)

from wbp.geometry import pq_to_matrix
from wbp.messages import JointArrays, launch_messages, launch_reweight
from wbp.model import Joint, ObjectModel, Part, axis_angle_matrix
from wbp.types import JointType


def make_part(name: str) -> Part:
    """A small box part (the mesh is not used by the messages)."""
    mesh = trimesh.creation.box(extents=(0.06, 0.02, 0.01))
    return Part(name, mesh, mesh.vertices.copy(), np.zeros(3), 0.035, mesh.bounds.copy())


def transform(rotvec, t) -> np.ndarray:
    """A 4x4 transform from an axis-angle vector and a translation."""
    m = np.eye(4)
    angle = np.linalg.norm(rotvec)
    if angle > 0:
        m[:3, :3] = axis_angle_matrix(np.asarray(rotvec) / angle, angle)
    m[:3, 3] = t
    return m


def make_models() -> list[ObjectModel]:
    """Two objects: a 3-part chain (revolute, then prismatic) and a 2-part object with a fixed joint."""
    pliers = ObjectModel(
        name="pliers",
        parts=[make_part("handle"), make_part("jaw"), make_part("slider")],
        joints=[
            Joint("hinge", JointType.REVOLUTE, 0, 1, transform([0.1, -0.2, 0.3], [0.03, 0.0, 0.01]),
                  np.array([0.0, 0.0, 1.0]), -0.4, 0.9),
            Joint("slide", JointType.PRISMATIC, 1, 2, transform([0.0, 0.5, 0.0], [0.0, 0.02, 0.0]),
                  np.array([0.6, 0.8, 0.0]), -0.01, 0.03, transform([0.2, 0.0, 0.1], [0.005, 0.0, 0.0])),
        ],
    )  # fmt: skip
    hammer = ObjectModel(
        name="hammer",
        parts=[make_part("head"), make_part("shaft")],
        joints=[Joint("weld", JointType.FIXED, 0, 1, transform([0.0, 0.0, 1.2], [0.0, -0.08, 0.0]),
                      np.array([1.0, 0.0, 0.0]), 0.0, 0.0)],
    )  # fmt: skip
    return [pliers, hammer]


def random_rigid(rng: np.random.Generator, n: int, t_scale: float, r_scale: float) -> np.ndarray:
    """n random transforms (n, 4, 4) with Gaussian axis-angle (std r_scale) and translation (std t_scale)."""
    return np.stack(
        [transform(rng.normal(scale=r_scale, size=3), rng.normal(scale=t_scale, size=3)) for _ in range(n)]
    )


def particle_poses(models: list[ObjectModel], rng: np.random.Generator, n: int) -> np.ndarray:
    """(n_parts, n, 4, 4) particles: each model's forward kinematics at random (partly out-of-limit) joint
    values around one base pose, every part perturbed independently, so pairs span psi ~ 1 to psi << 1."""
    rows = []
    for model in models:
        base = transform([0.3, 0.2, -0.1], [0.05, -0.02, 0.6])
        per_particle = []
        for _ in range(n):
            q = {j.name: rng.uniform(j.lower - 0.2 * (j.upper - j.lower), j.upper + 0.2 * (j.upper - j.lower))
                 for j in model.joints if j.type != JointType.FIXED}  # fmt: skip
            base_i = base @ random_rigid(rng, 1, 0.01, 0.1)[0]
            poses = model.part_poses(base_i, q)
            per_particle.append([poses[p.name] for p in model.parts])
        per_part = np.transpose(np.array(per_particle), (1, 0, 2, 3))  # (n_model_parts, n, 4, 4)
        per_part = per_part @ random_rigid(rng, per_part.shape[0] * n, 0.003, 0.03).reshape(per_part.shape)
        rows.extend(per_part)
    return np.array(rows)


def dense_reference(models, poses, log_unary, sender_idx=None):
    """float64 messages (n_msgs, n): the full dense log-sum-exp over the matrix of reference log psi."""
    joints = [j for model in models for j in model.joints]
    offsets = np.cumsum([0] + [len(m.parts) for m in models])[:-1]
    parents = [off + j.parent for model, off in zip(models, offsets, strict=True) for j in model.joints]
    children = [off + j.child for model, off in zip(models, offsets, strict=True) for j in model.joints]
    n = poses.shape[1]
    poses = pq_to_matrix_f32(poses)
    out = np.zeros((2 * len(joints), n))
    for j, joint in enumerate(joints):
        for d in (0, 1):
            receiver, sender = (children[j], parents[j]) if d == 0 else (parents[j], children[j])
            cols = np.arange(n) if sender_idx is None else sender_idx[sender]
            X_r = np.repeat(poses[receiver], len(cols), axis=0)  # row-major (i, k) pairs
            X_s = np.tile(poses[sender][cols], (n, 1, 1))
            X_parent, X_child = (X_s, X_r) if d == 0 else (X_r, X_s)
            m = len(X_r)
            T = ref_relative(
                np.repeat(pq_to_matrix_f32(joint.origin)[None], m, 0),
                np.repeat(pq_to_matrix_f32(joint.child_offset)[None], m, 0),
                X_parent,
                X_child,
            )
            _, d_t, d_r = ref_project(np.full(m, joint.type), np.tile(joint.axis, (m, 1)),
                                      np.full(m, joint.lower), np.full(m, joint.upper), T)  # fmt: skip
            L = ref_log_psi(d_t, d_r).reshape(n, len(cols))
            phi = log_unary[sender][cols]
            # Full: log psi + log phi_t. Subsampled: log psi alone (the draw weighed phi_t), empty senders
            # left out (drawn only where every sender is empty).
            L = L + (phi if sender_idx is None else np.where(phi > -1e30, 0.0, -np.inf))[None, :]
            lse = logsumexp(L, axis=1)
            out[2 * j + d] = np.where(np.isfinite(lse), lse, 0.0)
    return out


def run_messages(joints, poses, log_unary, device, sender_idx=None, tiled=False, block_dim=64, threads=None):
    """Launch the message kernel on NumPy inputs; returns the (n_msgs, n) messages."""
    n = poses.shape[1]
    log_msg = wp.full((joints.n_msgs, n), 123.0, dtype=float, device=device)
    idx = None if sender_idx is None else wp.array(sender_idx.astype(np.int32), dtype=wp.int32, device=device)
    launch_messages(
        joints,
        upload_poses(poses, device),
        wp.array(log_unary.astype(np.float32), dtype=float, device=device),
        SIGMA_T,
        SIGMA_R,
        log_msg,
        device=device,
        sender_idx=idx,
        tiled=tiled,
        block_dim=block_dim,
        threads=threads,
    )
    return log_msg.numpy()


@pytest.fixture
def problem(rng):
    """Particles and unaries of the two-object scene: N = 96, some zero-weight senders, part 4 all of them."""
    models = make_models()
    n = 96
    poses = particle_poses(models, rng, n)
    log_unary = rng.uniform(-5.0, 0.0, size=(5, n))
    log_unary[rng.uniform(size=log_unary.shape) < 0.1] = -np.inf
    log_unary[4] = -np.inf  # the hammer's shaft: every sender empty, so its message to the head is 0
    return models, poses, log_unary


def test_joint_arrays_concatenate_models(device):
    """Global part indices, offsets and the incidence CSR of two concatenated models are the known ones."""
    joints = JointArrays.from_models(make_models(), device=device)
    assert (joints.n_parts, joints.n_joints, joints.n_msgs) == (5, 3, 6)
    assert joints.part_offset == [0, 3] and joints.joint_offset == [0, 2]
    np.testing.assert_array_equal(joints.joint_parent.numpy(), [0, 1, 3])
    np.testing.assert_array_equal(joints.joint_child.numpy(), [1, 2, 4])
    np.testing.assert_array_equal(joints.joint_type.numpy(), [1, 3, 0])
    np.testing.assert_array_equal(joints.part_adj_start.numpy(), [0, 1, 3, 4, 5, 6])
    np.testing.assert_array_equal(joints.part_adj_joint.numpy(), [0, 0, 1, 1, 2, 2])
    np.testing.assert_allclose(
        joints.joint_limits.numpy(), [[-0.4, 0.9], [-0.01, 0.03], [0.0, 0.0]], atol=1e-7
    )
    models = make_models()
    pq = joints.joint_child_offset.numpy()[1]
    np.testing.assert_allclose(pq_to_matrix(pq), models[0].joints[1].child_offset, atol=1e-6)


@pytest.mark.parametrize("tiled", [False, True])
def test_full_messages_match_dense_logsumexp(device, problem, tiled):
    """Every directed message equals the float64 dense log-sum-exp of log psi + log phi_t (0 when all senders
    are empty), for both launch shapes."""
    models, poses, log_unary = problem
    joints = JointArrays.from_models(models, device=device)
    msg = run_messages(joints, poses, log_unary, device, tiled=tiled)
    ref = dense_reference(models, poses, log_unary)
    # The guard case, and informative messages (varying over the receiver particles).
    assert np.all(ref[5] == 0.0) and np.all(ref[:5].std(axis=1) > 0.1)
    np.testing.assert_allclose(msg, ref, rtol=1e-4, atol=1e-4)


def test_tiled_lanes_combine_on_cpu_blocks(problem):
    """With CPU cooperative blocks on, the split-sender kernel's per-lane (max, sum) pairs combine to the
    dense reference (exercises the block reductions without a GPU)."""
    models, poses, log_unary = problem
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        joints = JointArrays.from_models(models, device="cpu")
        # 16 lanes: some receive 6 senders, and log_unary holds -inf entries, so some lanes start empty.
        msg = run_messages(joints, poses, log_unary, "cpu", tiled=True, block_dim=16)
        # Only 3 valid senders for 16 lanes (most lanes sum nothing).
        few = np.full_like(log_unary, -np.inf)
        few[:, [3, 40, 77]] = [-1.0, -2.5, -0.3]
        msg_few = run_messages(joints, poses, few, "cpu", tiled=True, block_dim=16)
    finally:
        wp.config.enable_cpu_blocks = previous
    np.testing.assert_allclose(msg, dense_reference(models, poses, log_unary), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(msg_few, dense_reference(models, poses, few), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("tiled", [False, True])
def test_subsampled_messages_match_chosen_columns(device, problem, rng, tiled):
    """With sender_idx, a message is the dense log-sum-exp of log psi alone over the chosen sender columns
    that are not empty; where every sender is empty (part 4, drawn uniformly) it is 0, as the full message."""
    models, poses, log_unary = problem
    joints = JointArrays.from_models(models, device=device)
    sender_idx = rng.integers(0, poses.shape[1], size=(5, 24))  # with repeats, as a draw by weight has
    msg = run_messages(joints, poses, log_unary, device, sender_idx=sender_idx, tiled=tiled)
    ref = dense_reference(models, poses, log_unary, sender_idx=sender_idx)
    np.testing.assert_allclose(msg, ref, rtol=1e-4, atol=1e-4)
    # The weight is in the draw, not the sum: informative messages with equal-weight senders ...
    assert np.all(ref[:5].std(axis=1) > 0.1)
    # ... and the all-empty part's message is 0 in both modes.
    assert np.all(msg[5] == 0.0)
    np.testing.assert_array_equal(msg[5], run_messages(joints, poses, log_unary, device, tiled=tiled)[5])


def test_cpu_threads_match_one_launch(problem, rng):
    """On the CPU the per-receiver messages split over 1, 2 or 3 host threads (receiver slices) are bitwise
    those of one launch, full and subsampled, and every receiver is written."""
    models, poses, log_unary = problem
    joints = JointArrays.from_models(models, device="cpu")
    sender_idx = rng.integers(0, poses.shape[1], size=(5, 24))
    for idx in (None, sender_idx):
        runs = [run_messages(joints, poses, log_unary, "cpu", sender_idx=idx, threads=t) for t in (1, 2, 3)]
        assert not np.any(runs[0] == 123.0)  # the fill value of run_messages' output
        for msg in runs[1:]:
            np.testing.assert_array_equal(msg, runs[0])


@pytest.mark.parametrize("use_messages", [True, False])
def test_reweight_adds_incoming_messages(device, rng, use_messages):
    """log_w = log_unary + the sum of the messages into each part (exactly log_unary without messages)."""
    joints = JointArrays.from_models(make_models(), device=device)
    n = 50
    log_unary = rng.uniform(-10.0, 0.0, size=(5, n)).astype(np.float32)
    log_msg = rng.uniform(-20.0, 0.0, size=(6, n)).astype(np.float32)
    log_w = wp.zeros((5, n), dtype=float, device=device)
    launch_reweight(
        joints,
        wp.array(log_unary, dtype=float, device=device),
        wp.array(log_msg, dtype=float, device=device),
        log_w,
        use_messages=use_messages,
        device=device,
    )
    if use_messages:
        # Joints 0: 0 -> 1, 1: 1 -> 2, 2: 3 -> 4; message 2 j into the child, 2 j + 1 into the parent.
        incoming = {0: [1], 1: [0, 3], 2: [2], 3: [5], 4: [4]}
        expected = np.stack([log_unary[p] + log_msg[incoming[p]].sum(axis=0) for p in range(5)])
        np.testing.assert_allclose(log_w.numpy(), expected, rtol=1e-6, atol=1e-5)
    else:
        np.testing.assert_array_equal(log_w.numpy(), log_unary)
