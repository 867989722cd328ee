"""Fused NBP message kernel and the reweight kernel.

Directed messages: message m = 2 j + d for joint j; d = 0 runs parent -> child (receiver s = child), d = 1
child -> parent (receiver s = parent). For every receiver particle i,

    log m_ts(X_s^i) = logsumexp_k (log psi(X_s^i, X_t^k) + log phi_t(X_t^k))

over the sender particles k, evaluated pair by pair with a streaming (online) log-sum-exp: the N x N matrix
is never formed, so memory stays O(n_msgs N) for any N. Subsampled messages (``sender_idx``, M senders per
part drawn by weight) sum log psi alone over the M drawn particles, the draw having accounted for phi_t.

Two launch shapes of the same loop (a static choice in ``make_message_kernel``):

- per-receiver (``tiled=False``, ``wp.launch(dim=(n_msgs, n_cap))``): one thread loops over every sender.
  Used on CPU, where Warp runs one thread per block anyway, split into receiver slices launched from
  several host threads at once (``receiver_offset``; tile-free, so the launches may overlap).
- split-sender (``tiled=True``, ``wp.launch_tiled(dim=(n_msgs, n_cap), block_dim=B)``): the B lanes of a
  block share one receiver particle, lane l takes senders l, l + B, ..., and the per-lane (max, sum) pairs
  are combined by two block reductions (``tile_max``, then ``tile_sum`` of the rescaled sums). This is the
  CUDA default: at the paper's N = 300..450 the per-receiver shape has only n_msgs N ~ 2,000 threads for a
  GPU that holds ~250,000, each running a serial loop of N pairs, while split-sender gives n_msgs N B
  threads with N / B pairs each. At large N both shapes fill the GPU and the reduction (once per N / B
  pairs) is negligible; consecutive lanes read consecutive senders (coalesced), and every block of a
  message reads the same sender array, which stays in L2.

Per pair work is kept small: the receiver's share of the relative transform is hoisted out of the loop and
the joint's constant transforms are folded into it by a rotation conjugation (``receiver_setup``), so a
pair costs one quaternion product, one or two vector rotations, the projection (two atan2) and one exp.
A shared-memory tile of pre-transformed sender poses (the n-body pattern) would save at most one vector
rotation per pair and needs several receivers per block, which brings back the small-N occupancy problem;
it is not done.

Empty senders: a sender particle with log phi <= ``LOG_ZERO`` (e.g. -inf, or NaN) contributes nothing, in
both modes; when every sender of a message is empty, the message is 0 (uninformative) rather than -inf, so
the receiver keeps its unary weights instead of losing every particle. (A draw by weight picks an empty
sender only where the whole part is empty, drawn uniformly then: ``resample.normalize_weights``; skipping it
keeps the subsampled message equal to the full one there, 0.) log psi itself is always finite.
"""

import functools

import warp as wp

from .pairwise import joint_project_relative, log_psi_from_error

LOG_ZERO = wp.constant(-1.0e30)
"""Log weights at or below this count as zero weight (-inf included)."""


@wp.func
def receiver_setup(
    d: int, origin: wp.transform, child_offset: wp.transform, axis: wp.vec3, X_r: wp.transform
):
    """The receiver's share of T_rel, hoisted out of the sender loop. Returns (qa, pa, pb, axis_g).

    The errors (and q*) are unchanged when T_rel is conjugated by a pure rotation G and the axis rotated by
    G, so T' = G T_rel G^-1 is formed instead, with G chosen to absorb the joint's constant factor next to
    the sender: one quaternion product and one or two vector rotations per pair.

    - d = 0 (receiver = child, F = X_r * child_offset^-1): T_rel = origin^-1 * X_t^-1 * F; G = R_origin
      gives q' = conj(q_t) * qa and t' = R_t^T (pa - t_t) - pb, with qa = q_F * conj(q_origin), pa = t_F,
      pb = t_origin.
    - d = 1 (receiver = parent, L = (X_r * origin)^-1): T_rel = L * X_t * child_offset^-1;
      G = R_offset^T gives q' = qa * q_t and t' = R_qa (R_t pa + t_t) + pb, with qa = conj(q_offset) * q_L,
      pa = -R_offset^T t_offset, pb = R_offset^T t_L.
    """
    q_o = wp.transform_get_rotation(origin)
    q_c = wp.transform_get_rotation(child_offset)
    if d == 0:
        F = X_r * wp.transform_inverse(child_offset)
        qa = wp.transform_get_rotation(F) * wp.quat_inverse(q_o)
        return (
            qa,
            wp.transform_get_translation(F),
            wp.transform_get_translation(origin),
            wp.quat_rotate(q_o, axis),
        )
    L = wp.transform_inverse(X_r * origin)
    qa = wp.quat_inverse(q_c) * wp.transform_get_rotation(L)
    pa = -wp.quat_rotate_inv(q_c, wp.transform_get_translation(child_offset))
    pb = wp.quat_rotate_inv(q_c, wp.transform_get_translation(L))
    return qa, pa, pb, wp.quat_rotate_inv(q_c, axis)


@wp.func
def pair_log_psi(
    d: int,
    joint_type: int,
    axis_g: wp.vec3,
    lower: float,
    upper: float,
    qa: wp.quat,
    pa: wp.vec3,
    pb: wp.vec3,
    X_t: wp.transform,
    sigma_t: float,
    sigma_r: float,
) -> float:
    """log psi between the receiver (given by its ``receiver_setup``) and a sender pose X_t."""
    q_t = wp.transform_get_rotation(X_t)
    t_t = wp.transform_get_translation(X_t)
    q_rel = qa
    t_rel = pb
    if d == 0:
        q_rel = wp.quat_inverse(q_t) * qa
        t_rel = wp.quat_rotate_inv(q_t, pa - t_t) - pb
    else:
        q_rel = qa * q_t
        t_rel = wp.quat_rotate(qa, wp.quat_rotate(q_t, pa) + t_t) + pb
    q_star, d_t, d_r = joint_project_relative(joint_type, axis_g, lower, upper, t_rel, q_rel)
    return log_psi_from_error(d_t, d_r, sigma_t, sigma_r)


@wp.func
def lse_push(m: float, s: float, v: float):
    """Online log-sum-exp: fold v into the running (max m, sum s of exp(x - m)). Returns (m, s)."""
    if v > m:
        return v, s * wp.exp(m - v) + 1.0
    return m, s + wp.exp(v - m)


@wp.func
def lse_value(m: float, s: float) -> float:
    """log-sum-exp of a running (max, sum) pair; 0 (an uninformative message) when nothing was summed."""
    if s > 0.0:
        return m + wp.log(s)
    return 0.0


@functools.cache
def make_message_kernel(subsampled: bool, tiled: bool) -> wp.Kernel:
    """The message kernel, specialised on the sender set and the launch shape.

    Args:
        subsampled: True sums log psi over the M senders of ``sender_idx`` (n_parts, M); False sums
            log psi + log phi_t over all n_cap senders.
        tiled: True for the split-sender shape (``wp.launch_tiled(dim=(n_msgs, n_cap), block_dim=B)``),
            False for one thread per receiver particle (``wp.launch(dim=(n_msgs, n_cap))``).

    Returns:
        A kernel with inputs (joint_parent, joint_child, joint_type, joint_axis, joint_limits, joint_origin,
        joint_child_offset, part_pose (n_parts, n_cap), log_unary (n_parts, n_cap), sender_idx (n_parts, M),
        sigma_t, sigma_r, receiver_offset) and output log_msg_out (n_msgs, n_cap). A launch of dim
        (n_msgs, n) computes receivers receiver_offset .. receiver_offset + n - 1 (host threads each take a
        slice on CPU, ``wbp.parallel``).
    """

    @wp.kernel(enable_backward=False, module="unique")
    def message_kernel(
        # Model:
        joint_parent: wp.array(dtype=int),
        joint_child: wp.array(dtype=int),
        joint_type: wp.array(dtype=int),
        joint_axis: wp.array(dtype=wp.vec3),
        joint_limits: wp.array(dtype=wp.vec2),
        joint_origin: wp.array(dtype=wp.transform),
        joint_child_offset: wp.array(dtype=wp.transform),
        # Data in:
        part_pose: wp.array2d(dtype=wp.transform),
        log_unary: wp.array2d(dtype=float),
        sender_idx: wp.array2d(dtype=int),
        sigma_t: float,
        sigma_r: float,
        receiver_offset: int,
        # Data out:
        log_msg_out: wp.array2d(dtype=float),
    ):
        if wp.static(tiled):
            m, i, lane = wp.tid()
            stride = wp.block_dim()
        else:
            m, i = wp.tid()
            lane = int(0)
            stride = int(1)
        i += receiver_offset

        j = m // 2
        d = m - 2 * j
        receiver = joint_child[j]
        sender = joint_parent[j]
        if d == 1:
            receiver = joint_parent[j]
            sender = joint_child[j]
        jtype = joint_type[j]
        lim = joint_limits[j]
        qa, pa, pb, axis_g = receiver_setup(
            d, joint_origin[j], joint_child_offset[j], joint_axis[j], part_pose[receiver, i]
        )

        mx = float(LOG_ZERO)
        s = float(0.0)
        if wp.static(subsampled):
            for k in range(lane, sender_idx.shape[1], stride):
                kk = sender_idx[sender, k]
                # A draw by weight never picks an empty sender but where all are (drawn uniformly then).
                if log_unary[sender, kk] > LOG_ZERO:
                    X_t = part_pose[sender, kk]
                    v = pair_log_psi(d, jtype, axis_g, lim[0], lim[1], qa, pa, pb, X_t, sigma_t, sigma_r)
                    mx, s = lse_push(mx, s, v)
        else:
            for k in range(lane, part_pose.shape[1], stride):
                log_phi = log_unary[sender, k]
                if log_phi > LOG_ZERO:
                    X_t = part_pose[sender, k]
                    v = log_phi + pair_log_psi(
                        d, jtype, axis_g, lim[0], lim[1], qa, pa, pb, X_t, sigma_t, sigma_r
                    )
                    mx, s = lse_push(mx, s, v)

        if wp.static(tiled):
            # Combine the lanes' (max, sum) pairs: the block max, then the sums rescaled to it.
            g = wp.tile_max(wp.tile(mx))[0]
            scaled = float(0.0)
            if s > 0.0:
                scaled = s * wp.exp(mx - g)
            total = wp.tile_sum(wp.tile(scaled))[0]
            if lane == 0:
                log_msg_out[m, i] = lse_value(g, total)
        else:
            log_msg_out[m, i] = lse_value(mx, s)

    return message_kernel


@functools.cache
def make_reweight_kernel(use_messages: bool) -> wp.Kernel:
    """The reweight kernel: log_w[s, i] = log_unary[s, i] (+ the incoming messages when ``use_messages``).

    Args:
        use_messages: False gives log_w = log_unary (the Parts-PF baseline).

    Returns:
        A kernel with inputs (joint_child, part_adj_start (n_parts + 1), part_adj_joint, log_unary
        (n_parts, n_cap), log_msg (n_msgs, n_cap)) and output log_w_out (n_parts, n_cap).
        Launch (n_parts, n_cap).
    """

    @wp.kernel(enable_backward=False, module="unique")
    def reweight_kernel(
        # Model:
        joint_child: wp.array(dtype=int),
        part_adj_start: wp.array(dtype=int),
        part_adj_joint: wp.array(dtype=int),
        # Data in:
        log_unary: wp.array2d(dtype=float),
        log_msg: wp.array2d(dtype=float),
        # Data out:
        log_w_out: wp.array2d(dtype=float),
    ):
        p, i = wp.tid()
        lw = log_unary[p, i]
        if wp.static(use_messages):
            for a in range(part_adj_start[p], part_adj_start[p + 1]):
                j = part_adj_joint[a]
                # The message into p along joint j: parent -> child (2 j) when p is the child, else 2 j + 1.
                m = 2 * j + 1
                if joint_child[j] == p:
                    m = 2 * j
                lw += log_msg[m, i]
        log_w_out[p, i] = lw

    return reweight_kernel
