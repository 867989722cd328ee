"""Augmentation and initialisation kernels: unary (heat pixel + depth), pairwise (a neighbour's particle
pushed through the joint) and random (Gaussian around a current particle) pose proposals, and the paper's
schedule.

Layout: ``poses`` (n_parts, n_cap) camera-from-part; slots 0..N-1 hold the current particles, slots
N..n_cap-1 the augmented ones. Joints are global arrays (parent, child, type, axis, limits, origin,
child_offset) with a per-part CSR list of incident joints (``part_adj_start`` (n_parts + 1),
``part_adj_joint``). Pixel CDFs are (n_parts, H*W), normalised cumulative (last entry 1 for a part with
valid pixels), built on the host once per frame.
"""

import warp as wp

from .common import (
    JOINT_CONTINUOUS,
    JOINT_FIXED,
    joint_motion,
    perturb_quat,
    random_unit_quat,
    stage_rng,
)

# Proposal kinds written to kind_out (traces and tests).
AUG_UNARY = wp.constant(0)
AUG_PAIR = wp.constant(1)
AUG_RANDOM = wp.constant(2)

# Distinct random stages (kernels/common.py stage_rng): kernels/resample.py uses 11..14,
# kernels/object_flip.py 15..16, this module 21..23.
STAGE_AUGMENT = wp.constant(21)
STAGE_INIT_UNARY = wp.constant(22)
STAGE_INIT_NEIGHBOURS = wp.constant(23)


@wp.kernel
def aug_schedule_kernel(
    # Data in:
    iteration: wp.array(dtype=int),
    unary: float,
    pair_step: float,
    pair_every: int,
    pair_max: float,
    # Data out:
    aug_frac_out: wp.array(dtype=wp.vec3),
):
    """One-thread kernel: the paper's (unary, pairwise, random) mix at iteration[0] (Config.aug_fractions)."""
    it = iteration[0]
    pair = wp.min(pair_max, pair_step * float(it / wp.max(1, pair_every)))
    pair = wp.min(pair, 1.0 - unary)
    aug_frac_out[0] = wp.vec3(unary, pair, wp.max(0.0, 1.0 - unary - pair))


@wp.kernel
def advance_iteration(iteration: wp.array(dtype=int)):
    """One-thread kernel: move the device-side iteration index to the next iteration."""
    iteration[0] = iteration[0] + 1


@wp.func
def sample_joint_value(joint_type: int, limits: wp.vec2, state: wp.uint32):
    """Joint value ~ U[lower, upper] (continuous: U[-pi, pi]; fixed: 0). Returns (q, advanced state)."""
    u = wp.randf(state)
    q = wp.float32(0.0)
    if joint_type == JOINT_CONTINUOUS:
        q = -wp.pi + 2.0 * wp.pi * u
    elif joint_type != JOINT_FIXED:
        q = limits[0] + (limits[1] - limits[0]) * u
    return q, state


@wp.func
def through_joint(
    x_other: wp.transform,
    part_is_child: bool,
    joint_type: int,
    axis: wp.vec3,
    origin: wp.transform,
    child_offset: wp.transform,
    q: float,
) -> wp.transform:
    """Pose of a part given its neighbour's pose across a joint at value q.

    Child: X = X_parent * origin * motion(q) * child_offset. Parent: X = X_child * child_offset^-1 *
    motion(q)^-1 * origin^-1.
    """
    m = joint_motion(joint_type, axis, q)
    if part_is_child:
        return x_other * origin * m * child_offset
    return (
        x_other * wp.transform_inverse(child_offset) * wp.transform_inverse(m) * wp.transform_inverse(origin)
    )


@wp.func
def pixel_from_cdf(pixel_cdf: wp.array2d(dtype=float), p: int, u: float) -> int:
    """First pixel of row p whose normalised cumulative weight exceeds u in [0, 1), never a weightless one."""
    lo = wp.int32(0)
    hi = pixel_cdf.shape[1] - 1
    while lo < hi:
        mid = (lo + hi) / 2
        if pixel_cdf[p, mid] > u:
            hi = mid
        else:
            lo = mid + 1
    return lo


@wp.func
def heat_point(
    pixel_cdf: wp.array2d(dtype=float),
    depth: wp.array2d(dtype=float),
    p: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    state: wp.uint32,
):
    """A pixel drawn from part p's CDF, back-projected through its centre at its depth.
    Returns (camera-frame point, pixel index, advanced state)."""
    pix = pixel_from_cdf(pixel_cdf, p, wp.randf(state))
    width = depth.shape[1]
    v = pix / width
    u = pix - v * width
    z = depth[v, u]
    return wp.vec3((float(u) + 0.5 - cx) / fx * z, (float(v) + 0.5 - cy) / fy * z, z), pix, state


@wp.func
def axis_proposal(
    point: wp.vec3,
    heat_centre: wp.vec3,
    heat_axis: wp.vec3,
    model_axis: wp.vec3,
    model_centre: wp.vec3,
    state: wp.uint32,
):
    """A pose that lays the part's long axis along the observed one: the model axis turned onto +-heat_axis
    (even odds), then a uniform roll about it; the part's point centroid goes to the heat point ``point``
    moved onto the observed axis line (heat_centre + s heat_axis). Returns (pose, state)."""
    target = heat_axis
    if wp.randf(state) < 0.5:
        target = -heat_axis
    align = quat_between_units(model_axis, target)
    roll = wp.quat_from_axis_angle(heat_axis, 2.0 * wp.pi * wp.randf(state))
    rot = wp.normalize(roll * align)
    on_line = heat_centre + heat_axis * wp.dot(point - heat_centre, heat_axis)
    return wp.transform(on_line - wp.quat_rotate(rot, model_centre), rot), state


@wp.func
def quat_between_units(a: wp.vec3, b: wp.vec3) -> wp.quat:
    """The shortest rotation taking unit a onto unit b (where b = -a: a half turn about a normal of a)."""
    c = wp.cross(a, b)
    w = 1.0 + wp.dot(a, b)
    if w < 1.0e-6:
        n = wp.cross(a, wp.vec3(1.0, 0.0, 0.0))
        if wp.length(n) < 1.0e-3:
            n = wp.cross(a, wp.vec3(0.0, 1.0, 0.0))
        return wp.quat_from_axis_angle(wp.normalize(n), wp.pi)
    return wp.normalize(wp.quat(c[0], c[1], c[2], w))


@wp.func
def heat_proposal(
    pixel_cdf: wp.array2d(dtype=float),
    depth: wp.array2d(dtype=float),
    p: int,
    center: wp.vec3,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    axis_frac: float,
    heat_centre: wp.vec3,
    heat_axis: wp.vec3,
    model_axis: wp.vec3,
    model_centre: wp.vec3,
    state: wp.uint32,
):
    """A pose at a heat pixel of part p drawn from its CDF and back-projected with its depth: with probability
    axis_frac, where the part and its heat points both have a long axis (non-zero model_axis and heat_axis),
    an ``axis_proposal``; else the paper's unary proposal, a uniform orientation with the bounding-sphere
    centre on the point (position point - R * center). axis_frac = 0 (or no axes) draws exactly the paper's
    stream. Returns (pose, pixel index, advanced state)."""
    use_axis = False
    if axis_frac > 0.0 and wp.length_sq(heat_axis) > 0.0 and wp.length_sq(model_axis) > 0.0:
        use_axis = wp.randf(state) < axis_frac
    point, pix, state = heat_point(pixel_cdf, depth, p, fx, fy, cx, cy, state)
    if use_axis:
        x, state = axis_proposal(point, heat_centre, heat_axis, model_axis, model_centre, state)
        return x, pix, state
    rot, state = random_unit_quat(state)
    return wp.transform(point - wp.quat_rotate(rot, center), rot), pix, state


@wp.func
def random_proposal(x: wp.transform, sigma_pos: float, sigma_rot: float, state: wp.uint32):
    """x with position + N(0, sigma_pos^2 I) and rotation perturbed by sigma_rot. Returns (pose, state)."""
    dp = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * sigma_pos
    q, state = perturb_quat(wp.transform_get_rotation(x), sigma_rot, state)
    return wp.transform(wp.transform_get_translation(x) + dp, q), state


@wp.kernel
def augment_kernel(
    # Data in:
    n_keep: int,
    seed: wp.array(dtype=int),
    aug_frac: wp.array(dtype=wp.vec3),
    rand_pos: float,
    rand_rot: float,
    # Joints in:
    joint_parent: wp.array(dtype=int),
    joint_child: wp.array(dtype=int),
    joint_type: wp.array(dtype=int),
    joint_axis: wp.array(dtype=wp.vec3),
    joint_limits: wp.array(dtype=wp.vec2),
    joint_origin: wp.array(dtype=wp.transform),
    joint_child_offset: wp.array(dtype=wp.transform),
    part_adj_start: wp.array(dtype=int),
    part_adj_joint: wp.array(dtype=int),
    # Observation in:
    pixel_cdf: wp.array2d(dtype=float),
    pixel_valid: wp.array(dtype=int),
    depth: wp.array2d(dtype=float),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    part_center: wp.array(dtype=wp.vec3),
    axis_frac: float,
    heat_centre: wp.array(dtype=wp.vec3),
    heat_axis: wp.array(dtype=wp.vec3),
    model_axis: wp.array(dtype=wp.vec3),
    model_centre: wp.array(dtype=wp.vec3),
    # Data out:
    poses_out: wp.array2d(dtype=wp.transform),
    kind_out: wp.array2d(dtype=int),
    src_out: wp.array2d(dtype=int),
    joint_out: wp.array2d(dtype=int),
):
    """Fill slots n_keep..n_cap-1 of every part with proposals; reads slots < n_keep of poses_out.

    Of the n_aug = n_cap - n_keep augmented slots, the first round(f_u * n_aug) are unary, the next
    round(f_p * n_aug) pairwise, the rest random, with (f_u, f_p, f_r) = aug_frac[0]. A unary slot is a
    ``heat_proposal`` (an axis proposal with probability axis_frac where the part has axes). A pairwise slot
    of a part without joints, or a unary slot of a part without valid pixels, falls back to random. Per slot:
    kind_out (AUG_*), src_out (the source particle index, or the pixel index for unary) and joint_out (the
    joint of a pairwise proposal, else -1). Launch (n_parts, n_aug).
    """
    p, k = wp.tid()
    n_cap = poses_out.shape[1]
    n_aug = n_cap - n_keep
    slot = n_keep + k
    state = stage_rng(seed[0], STAGE_AUGMENT, p * n_cap + slot)

    frac = aug_frac[0]
    n_unary = wp.min(int(wp.round(frac[0] * float(n_aug))), n_aug)
    n_pair = wp.min(int(wp.round(frac[1] * float(n_aug))), n_aug - n_unary)
    kind = AUG_RANDOM
    if k < n_unary:
        kind = AUG_UNARY
    elif k < n_unary + n_pair:
        kind = AUG_PAIR
    adj_begin = part_adj_start[p]
    n_adj = part_adj_start[p + 1] - adj_begin
    if kind == AUG_UNARY and pixel_valid[p] == 0:
        kind = AUG_RANDOM
    if kind == AUG_PAIR and n_adj == 0:
        kind = AUG_RANDOM

    x = wp.transform_identity()
    src = wp.int32(-1)
    joint = wp.int32(-1)
    if kind == AUG_UNARY:
        x, src, state = heat_proposal(
            pixel_cdf,
            depth,
            p,
            part_center[p],
            fx,
            fy,
            cx,
            cy,
            axis_frac,
            heat_centre[p],
            heat_axis[p],
            model_axis[p],
            model_centre[p],
            state,
        )
    elif kind == AUG_PAIR:
        joint = part_adj_joint[adj_begin + wp.randi(state, 0, n_adj)]
        is_child = joint_child[joint] == p
        other = joint_parent[joint]
        if not is_child:
            other = joint_child[joint]
        src = wp.randi(state, 0, n_keep)
        q, state = sample_joint_value(joint_type[joint], joint_limits[joint], state)
        x = through_joint(
            poses_out[other, src],
            is_child,
            joint_type[joint],
            joint_axis[joint],
            joint_origin[joint],
            joint_child_offset[joint],
            q,
        )
    else:
        src = wp.randi(state, 0, n_keep)
        x, state = random_proposal(poses_out[p, src], rand_pos, rand_rot, state)
    poses_out[p, slot] = x
    kind_out[p, slot] = kind
    src_out[p, slot] = src
    joint_out[p, slot] = joint


@wp.kernel
def init_unary_kernel(
    # Data in:
    seed: wp.array(dtype=int),
    pixel_cdf: wp.array2d(dtype=float),
    pixel_valid: wp.array(dtype=int),
    depth: wp.array2d(dtype=float),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    part_center: wp.array(dtype=wp.vec3),
    fallback_point: wp.vec3,
    fallback_std: float,
    axis_frac: float,
    heat_centre: wp.array(dtype=wp.vec3),
    heat_axis: wp.array(dtype=wp.vec3),
    model_axis: wp.array(dtype=wp.vec3),
    model_centre: wp.array(dtype=wp.vec3),
    # Data out:
    poses_out: wp.array2d(dtype=wp.transform),
    kind_out: wp.array2d(dtype=int),
    src_out: wp.array2d(dtype=int),
    joint_out: wp.array2d(dtype=int),
):
    """The paper's initialisation: every slot of every part a unary proposal (uniform orientation), except
    that with probability axis_frac a slot of a part with an observed and a model long axis (non-zero
    heat_axis and model_axis) is an axis proposal (``axis_proposal`` at its heat point; kind AUG_UNARY and
    src its pixel too). axis_frac = 0 draws exactly the paper's proposals.

    A part without valid pixels gets its centre at fallback_point + N(0, fallback_std^2 I), orientation
    uniform (kind AUG_RANDOM, src -1). joint_out is -1 everywhere. Launch (n_parts, n_cap).
    """
    p, i = wp.tid()
    n_cap = poses_out.shape[1]
    state = stage_rng(seed[0], STAGE_INIT_UNARY, p * n_cap + i)
    center = part_center[p]
    joint_out[p, i] = -1
    if pixel_valid[p] != 0:
        x, pix, state = heat_proposal(
            pixel_cdf,
            depth,
            p,
            center,
            fx,
            fy,
            cx,
            cy,
            axis_frac,
            heat_centre[p],
            heat_axis[p],
            model_axis[p],
            model_centre[p],
            state,
        )
        poses_out[p, i] = x
        kind_out[p, i] = AUG_UNARY
        src_out[p, i] = pix
    else:
        rot, state = random_unit_quat(state)
        point = fallback_point + wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * fallback_std
        poses_out[p, i] = wp.transform(point - wp.quat_rotate(rot, center), rot)
        kind_out[p, i] = AUG_RANDOM
        src_out[p, i] = -1


@wp.kernel
def init_from_neighbours(
    # Data in:
    seed: wp.array(dtype=int),
    has_heat: wp.array(dtype=int),
    n_src: int,
    # Joints in:
    joint_parent: wp.array(dtype=int),
    joint_child: wp.array(dtype=int),
    joint_type: wp.array(dtype=int),
    joint_axis: wp.array(dtype=wp.vec3),
    joint_limits: wp.array(dtype=wp.vec2),
    joint_origin: wp.array(dtype=wp.transform),
    joint_child_offset: wp.array(dtype=wp.transform),
    part_adj_start: wp.array(dtype=int),
    part_adj_joint: wp.array(dtype=int),
    # Data out:
    poses_out: wp.array2d(dtype=wp.transform),
    kind_out: wp.array2d(dtype=int),
    src_out: wp.array2d(dtype=int),
    joint_out: wp.array2d(dtype=int),
):
    """Second init pass: a part without heat takes pairwise proposals from its neighbours with heat.

    Every slot of such a part picks one of its joints whose other part has heat (uniformly), one of that
    neighbour's first ``n_src`` particles (uniformly; the solver passes n_keep, the slots the first
    augmentation keeps) and a joint value within the limits. Parts with heat, and parts
    none of whose neighbours has heat, are left as they are (see wbp.resample.init_from_neighbours). Reads
    only parts with heat and writes only parts without, so there is no race. Launch (n_parts, n_cap).
    """
    p, i = wp.tid()
    if has_heat[p] != 0:
        return
    adj_begin = part_adj_start[p]
    adj_end = part_adj_start[p + 1]
    n_ok = wp.int32(0)
    for a in range(adj_begin, adj_end):
        j = part_adj_joint[a]
        other = joint_parent[j]
        if other == p:
            other = joint_child[j]
        if has_heat[other] != 0:
            n_ok += 1
    if n_ok == 0:
        return
    n_cap = poses_out.shape[1]
    state = stage_rng(seed[0], STAGE_INIT_NEIGHBOURS, p * n_cap + i)
    pick = wp.randi(state, 0, n_ok)
    joint = wp.int32(-1)
    n_seen = wp.int32(0)
    for a in range(adj_begin, adj_end):
        j = part_adj_joint[a]
        other = joint_parent[j]
        if other == p:
            other = joint_child[j]
        if has_heat[other] != 0:
            if n_seen == pick:
                joint = j
            n_seen += 1
    is_child = joint_child[joint] == p
    other = joint_parent[joint]
    if not is_child:
        other = joint_child[joint]
    src = wp.randi(state, 0, n_src)
    q, state = sample_joint_value(joint_type[joint], joint_limits[joint], state)
    poses_out[p, i] = through_joint(
        poses_out[other, src],
        is_child,
        joint_type[joint],
        joint_axis[joint],
        joint_origin[joint],
        joint_child_offset[joint],
        q,
    )
    kind_out[p, i] = AUG_PAIR
    src_out[p, i] = src
    joint_out[p, i] = joint
