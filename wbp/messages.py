"""Device joint arrays of a scene and the launch helpers of the pairwise, message and reweight kernels.

The parts of every object of a scene are concatenated into one global part list (object k's parts start at
``JointArrays.part_offset[k]``) and its joints into one global joint list whose parent/child entries are
global part indices. Directed message m = 2 j + d: d = 0 parent -> child, d = 1 child -> parent.

The launch helpers allocate nothing: every output is passed in, so they can run inside ``Solver.step()``
and a captured CUDA graph.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from .geometry import matrix_to_pq
from .kernels.messages import make_message_kernel, make_reweight_kernel
from .kernels.pairwise import joint_state_kernel, pairwise_kernel
from .model import ObjectModel
from .parallel import cpu_ranges, run_parallel

DEFAULT_BLOCK_DIM = 64
"""Lanes per receiver particle of the split-sender message kernel on CUDA."""


@dataclasses.dataclass
class JointArrays:
    """The joints of a scene (all objects) as device arrays, with the per-part incidence lists (CSR)."""

    joint_parent: wp.array
    """Global index of each joint's parent part, shape (n_joints,), int32."""
    joint_child: wp.array
    """Global index of each joint's child part, shape (n_joints,), int32."""
    joint_type: wp.array
    """Joint type code (``wbp.types.JointType``), shape (n_joints,), int32."""
    joint_axis: wp.array
    """Unit joint axis in the joint frame, shape (n_joints,), vec3."""
    joint_limits: wp.array
    """(lower, upper) limits [rad or m], shape (n_joints,), vec2; continuous: (-pi, pi), fixed: (0, 0)."""
    joint_origin: wp.array
    """Parent-part-from-joint transform, shape (n_joints,), transform."""
    joint_child_offset: wp.array
    """Joint-after-motion-from-child transform, shape (n_joints,), transform."""
    part_adj_start: wp.array
    """CSR row starts: part p's incident joints are part_adj_joint[start[p]:start[p + 1]], (n_parts + 1,)."""
    part_adj_joint: wp.array
    """Joints incident on each part, in increasing joint order, shape (2 * n_joints,), int32."""
    part_offset: list[int]
    """Global index of the first part of each model."""
    joint_offset: list[int]
    """Global index of the first joint of each model."""
    n_parts: int
    """Number of parts over all models."""
    n_joints: int
    """Number of joints over all models."""
    device: wp.context.Device
    """Device holding the arrays."""

    @property
    def n_msgs(self) -> int:
        """Number of directed messages, 2 * n_joints."""
        return 2 * self.n_joints

    @classmethod
    def from_models(cls, models: list[ObjectModel], device: str | wp.context.Device) -> JointArrays:
        """Concatenate the parts and joints of several object models into global device arrays.

        Args:
            models: The scene's object models, in order.
            device: Device of the arrays, e.g. ``"cpu"`` or ``"cuda:0"``.

        Returns:
            The joint arrays, with ``part_offset[k]`` the global index of model k's first part.
        """
        device = wp.get_device(device)
        part_offset, joint_offset = [], []
        parent, child, jtype, axis, limits, origin, offset = [], [], [], [], [], [], []
        n_parts = 0
        for model in models:
            part_offset.append(n_parts)
            joint_offset.append(len(parent))
            for joint in model.joints:
                parent.append(n_parts + joint.parent)
                child.append(n_parts + joint.child)
                jtype.append(int(joint.type))
                a = np.asarray(joint.axis, dtype=np.float64)
                axis.append(a / np.linalg.norm(a))
                limits.append((joint.lower, joint.upper))
                origin.append(matrix_to_pq(joint.origin))
                offset.append(matrix_to_pq(joint.child_offset))
            n_parts += len(model.parts)
        n_joints = len(parent)

        # CSR of the joints incident on each part (each joint appears under its parent and its child).
        incident: list[list[int]] = [[] for _ in range(n_parts)]
        for j in range(n_joints):
            incident[parent[j]].append(j)
            incident[child[j]].append(j)
        adj_start = np.zeros(n_parts + 1, dtype=np.int32)
        adj_start[1:] = np.cumsum([len(js) for js in incident])
        adj_joint = np.array([j for js in incident for j in js], dtype=np.int32)

        def empty_or(values, dtype, width):
            if not values:
                return wp.zeros(0, dtype=dtype, device=device)
            return wp.array(
                np.asarray(values, dtype=np.float32).reshape(-1, width), dtype=dtype, device=device
            )

        return cls(
            joint_parent=wp.array(np.asarray(parent, dtype=np.int32), dtype=wp.int32, device=device),
            joint_child=wp.array(np.asarray(child, dtype=np.int32), dtype=wp.int32, device=device),
            joint_type=wp.array(np.asarray(jtype, dtype=np.int32), dtype=wp.int32, device=device),
            joint_axis=empty_or(axis, wp.vec3, 3),
            joint_limits=empty_or(limits, wp.vec2, 2),
            joint_origin=empty_or(origin, wp.transform, 7),
            joint_child_offset=empty_or(offset, wp.transform, 7),
            part_adj_start=wp.array(adj_start, dtype=wp.int32, device=device),
            part_adj_joint=wp.array(adj_joint, dtype=wp.int32, device=device),
            part_offset=part_offset,
            joint_offset=joint_offset,
            n_parts=n_parts,
            n_joints=n_joints,
            device=device,
        )

    def model_inputs(self) -> list[wp.array]:
        """The joint arrays in the order the message kernel takes them (parent, child, type, axis, limits,
        origin, child_offset)."""
        return [
            self.joint_parent,
            self.joint_child,
            self.joint_type,
            self.joint_axis,
            self.joint_limits,
            self.joint_origin,
            self.joint_child_offset,
        ]


def launch_pairwise(
    joints: JointArrays,
    pair_joint: wp.array,
    X_parent: wp.array,
    X_child: wp.array,
    sigma_t: float,
    sigma_r: float,
    log_psi_out: wp.array,
    q_out: wp.array,
    err_out: wp.array,
    device: str | wp.context.Device,
) -> None:
    """log psi, the nearest valid joint value q* and the errors of (joint, X_parent, X_child) triples.

    Args:
        joints: The scene's joint arrays.
        pair_joint: Global joint index of each triple, shape (n_pairs,), int32.
        X_parent: Parent part pose of each triple, shape (n_pairs,), transform.
        X_child: Child part pose of each triple, shape (n_pairs,), transform.
        sigma_t: Translation scale [m] of the error.
        sigma_r: Rotation scale [rad] of the error.
        log_psi_out: log psi per triple, shape (n_pairs,), float32.
        q_out: q* per triple [rad or m], shape (n_pairs,), float32.
        err_out: (d_t [m], d_r [rad]) per triple, shape (n_pairs,), vec2.
        device: Device to launch on.
    """
    wp.launch(
        pairwise_kernel,
        dim=pair_joint.shape[0],
        inputs=[
            joints.joint_type,
            joints.joint_axis,
            joints.joint_limits,
            joints.joint_origin,
            joints.joint_child_offset,
            pair_joint,
            X_parent,
            X_child,
            float(sigma_t),
            float(sigma_r),
        ],
        outputs=[log_psi_out, q_out, err_out],
        device=device,
    )


def launch_joint_state(
    joints: JointArrays,
    part_pose: wp.array,
    sigma_t: float,
    sigma_r: float,
    log_psi_out: wp.array,
    q_out: wp.array,
    device: str | wp.context.Device,
) -> None:
    """Per joint, log psi and the implied joint value q* of one pose per part (e.g. the estimate).

    Args:
        joints: The scene's joint arrays.
        part_pose: One pose per global part, shape (n_parts,), transform.
        sigma_t: Translation scale [m] of the error.
        sigma_r: Rotation scale [rad] of the error.
        log_psi_out: log psi per joint, shape (n_joints,), float32.
        q_out: q* per joint [rad or m], shape (n_joints,), float32.
        device: Device to launch on.
    """
    wp.launch(
        joint_state_kernel,
        dim=joints.n_joints,
        inputs=[*joints.model_inputs(), part_pose, float(sigma_t), float(sigma_r)],
        outputs=[log_psi_out, q_out],
        device=device,
    )


def launch_messages(
    joints: JointArrays,
    part_pose: wp.array,
    log_unary: wp.array,
    sigma_t: float,
    sigma_r: float,
    log_msg_out: wp.array,
    device: str | wp.context.Device,
    sender_idx: wp.array | None = None,
    tiled: bool | None = None,
    block_dim: int = DEFAULT_BLOCK_DIM,
    threads: int | None = None,
) -> None:
    """Compute every directed message at every receiver particle: log m_ts(X_s^i), shape (n_msgs, n_cap).

    Args:
        joints: The scene's joint arrays.
        part_pose: Particle poses, shape (n_parts, n_cap), transform.
        log_unary: log phi of every particle, shape (n_parts, n_cap), float32; entries <= -1e30 (-inf
            included) count as zero weight. Unused when ``sender_idx`` is given.
        sigma_t: Translation scale [m] of the pairwise error.
        sigma_r: Rotation scale [rad] of the pairwise error.
        log_msg_out: Message m = 2 j + d at receiver particle i, shape (n_msgs, n_cap), float32.
        device: Device to launch on.
        sender_idx: Optional (n_parts, M) int32 indices of M sender particles per part drawn by weight; the
            message then sums log psi over those M senders only.
        tiled: Split each receiver's sender loop over ``block_dim`` lanes (see kernels/messages.py). None
            picks it on CUDA and the one-thread-per-receiver shape on CPU.
        block_dim: Lanes per receiver particle of the tiled shape.
        threads: CPU, per-receiver shape: host threads, each launching a slice of the receivers (the same
            numbers as one launch); defaults to ``wbp.parallel.cpu_threads()``.
    """
    device = wp.get_device(device)
    if tiled is None:
        tiled = device.is_cuda
    kernel = make_message_kernel(sender_idx is not None, bool(tiled))
    n_cap = part_pose.shape[1]
    inputs = [*joints.model_inputs(), part_pose, log_unary, sender_idx, float(sigma_t), float(sigma_r)]
    if tiled:
        wp.launch_tiled(
            kernel,
            dim=(joints.n_msgs, n_cap),
            inputs=[*inputs, 0],
            outputs=[log_msg_out],
            block_dim=block_dim,
            device=device,
        )
        return
    ranges = cpu_ranges(device, n_cap, threads, kernel)

    def launch(i0: int, i1: int) -> None:
        wp.launch(
            kernel, dim=(joints.n_msgs, i1 - i0), inputs=[*inputs, i0], outputs=[log_msg_out], device=device
        )

    run_parallel(launch, ranges)


def launch_reweight(
    joints: JointArrays,
    log_unary: wp.array,
    log_msg: wp.array,
    log_w_out: wp.array,
    use_messages: bool,
    device: str | wp.context.Device,
) -> None:
    """log_w[s, i] = log_unary[s, i] + the sum of the messages into s at particle i.

    Args:
        joints: The scene's joint arrays.
        log_unary: log phi of every particle, shape (n_parts, n_cap), float32.
        log_msg: Messages from ``launch_messages``, shape (n_msgs, n_cap), float32.
        log_w_out: Log weights, shape (n_parts, n_cap), float32.
        use_messages: False gives log_w = log_unary (the Parts-PF baseline); ``log_msg`` is then not read.
        device: Device to launch on.
    """
    wp.launch(
        make_reweight_kernel(bool(use_messages)),
        dim=log_unary.shape,
        inputs=[joints.joint_child, joints.part_adj_start, joints.part_adj_joint, log_unary, log_msg],
        outputs=[log_w_out],
        device=device,
    )
