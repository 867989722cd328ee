"""Pairwise joint potential psi_st: how compatible a (parent, child) pair of part poses is with their joint.

The relative transform of a pair, T_rel = (X_parent * origin)^-1 * X_child * child_offset^-1, equals
motion(q) for some in-limit joint value q exactly when the pair is a valid configuration. Otherwise it is
projected onto the nearest valid configuration T_valid = motion(q*):

- revolute: q* is the twist angle of R_rel about the axis (swing-twist decomposition), moved to the
  nearest in-limit value *on the circle* (an angle past the upper limit by more than half the gap between
  the limits is nearer the lower limit, going round); T_valid has no translation;
- continuous: q* is the twist angle itself, in [-pi, pi];
- prismatic: q* = dot(t_rel, axis) clamped to the limits; T_valid has no rotation;
- fixed: T_valid is the identity, q* = 0.

The error is d_t = |t_rel - t_valid| [m] and d_r = the rotation angle of R_valid^-1 R_rel [rad, 0..pi], and
log psi = -(d_t / sigma_t + d_r / sigma_r): 0 for a valid pair, finite (never -inf) for any pair.

Float32 round-off: composing camera-frame poses about a metre away leaves errors of ~1e-6 m and ~1e-6 rad
on pairs that are exactly valid. Errors below ``EPS_T`` / ``EPS_R`` are therefore treated as exact
(set to 0), so a valid configuration scores log psi == 0. The thresholds are far below any pose
difference the solver can resolve (its diffusion noise is millimetres and milliradians).
"""

import warp as wp

from .common import JOINT_CONTINUOUS, JOINT_PRISMATIC, JOINT_REVOLUTE

EPS_T = wp.constant(1.0e-5)
"""Translation error [m] below which a pair counts as exactly valid (float32 round-off)."""
EPS_R = wp.constant(1.0e-5)
"""Rotation error [rad] below which a pair counts as exactly valid (float32 round-off)."""

TWO_PI = wp.constant(6.283185307179586)


@wp.func
def nearest_angle_in_limits(theta: float, lower: float, upper: float) -> float:
    """The value in [lower, upper] nearest to the angle theta on the circle, over all theta + 2 pi k.

    Inside the limits the smallest in-limit representative is returned; outside them the nearer limit,
    measured round the circle.
    """
    d = wp.mod(theta - lower, TWO_PI)
    if d < 0.0:
        d = d + TWO_PI
    x = lower + d
    if x <= upper:
        return x
    if x - upper <= lower + TWO_PI - x:
        return upper
    return lower


@wp.func
def joint_project_relative(
    joint_type: int, axis: wp.vec3, lower: float, upper: float, t_rel: wp.vec3, q_rel: wp.quat
):
    """Project a relative transform onto the joint's valid configurations.

    Args:
        joint_type: Joint type code (kernels/common.py).
        axis: Unit joint axis in the joint frame.
        lower: Lower limit [rad or m].
        upper: Upper limit [rad or m].
        t_rel: Translation of T_rel.
        q_rel: Rotation of T_rel (need not be exactly unit: only ratios of its components are used).

    Returns:
        (q*, d_t, d_r): the nearest valid joint value, the translation error [m] and the rotation error [rad].
    """
    v = wp.vec3(q_rel[0], q_rel[1], q_rel[2])
    w = q_rel[3]
    q_star = float(0.0)
    d_t = float(0.0)
    d_r = float(0.0)
    if joint_type == JOINT_REVOLUTE or joint_type == JOINT_CONTINUOUS:
        # Swing-twist about the axis: q_rel = (v, w) with p = v . axis. The twist angle is 2 atan2(p, w)
        # (taking w >= 0 picks the representative in [-pi, pi]). Against the twist by q*, the relative
        # rotation has scalar part r cos(delta / 2) and vector norm sqrt(|v_perp|^2 + r^2 sin^2(delta / 2)),
        # with r = |(p, w)| and delta = theta - q*: closed form, no trigonometry when in the limits.
        if w < 0.0:
            v = -v
            w = -w
        p = wp.dot(v, axis)
        v_perp = v - axis * p
        theta = 2.0 * wp.atan2(p, w)
        q_star = theta
        if joint_type == JOINT_REVOLUTE:
            q_star = nearest_angle_in_limits(theta, lower, upper)
        sin_sq = wp.length_sq(v_perp)
        cos_h = wp.sqrt(p * p + w * w)
        if q_star != theta:
            r = cos_h
            half = 0.5 * (theta - q_star)
            s = r * wp.sin(half)
            sin_sq = sin_sq + s * s
            cos_h = wp.abs(r * wp.cos(half))
        d_r = 2.0 * wp.atan2(wp.sqrt(sin_sq), cos_h)
        d_t = wp.length(t_rel)
    else:
        d_r = 2.0 * wp.atan2(wp.length(v), wp.abs(w))
        if joint_type == JOINT_PRISMATIC:
            q_star = wp.clamp(wp.dot(t_rel, axis), lower, upper)
            d_t = wp.length(t_rel - axis * q_star)
        else:
            d_t = wp.length(t_rel)
    if d_t < EPS_T:
        d_t = 0.0
    if d_r < EPS_R:
        d_r = 0.0
    return q_star, d_t, d_r


@wp.func
def joint_relative(
    origin: wp.transform, child_offset: wp.transform, X_parent: wp.transform, X_child: wp.transform
):
    """T_rel = (X_parent * origin)^-1 * X_child * child_offset^-1: motion(q) when the pair is valid."""
    return wp.transform_inverse(X_parent * origin) * X_child * wp.transform_inverse(child_offset)


@wp.func
def joint_projection(
    joint_type: int,
    axis: wp.vec3,
    lower: float,
    upper: float,
    origin: wp.transform,
    child_offset: wp.transform,
    X_parent: wp.transform,
    X_child: wp.transform,
):
    """Project a (parent, child) pose pair onto the joint. Returns (q*, d_t [m], d_r [rad])."""
    T = joint_relative(origin, child_offset, X_parent, X_child)
    return joint_project_relative(
        joint_type, axis, lower, upper, wp.transform_get_translation(T), wp.transform_get_rotation(T)
    )


@wp.func
def log_psi_from_error(d_t: float, d_r: float, sigma_t: float, sigma_r: float) -> float:
    """log psi = -(d_t / sigma_t + d_r / sigma_r)."""
    return -(d_t / sigma_t + d_r / sigma_r)


@wp.kernel(enable_backward=False)
def pairwise_kernel(
    # Model:
    joint_type: wp.array(dtype=int),
    joint_axis: wp.array(dtype=wp.vec3),
    joint_limits: wp.array(dtype=wp.vec2),
    joint_origin: wp.array(dtype=wp.transform),
    joint_child_offset: wp.array(dtype=wp.transform),
    # Data in:
    pair_joint: wp.array(dtype=int),
    X_parent: wp.array(dtype=wp.transform),
    X_child: wp.array(dtype=wp.transform),
    sigma_t: float,
    sigma_r: float,
    # Data out:
    log_psi_out: wp.array(dtype=float),
    q_out: wp.array(dtype=float),
    err_out: wp.array(dtype=wp.vec2),
):
    """log psi, q* and (d_t, d_r) of (joint, X_parent, X_child) triples. Launch (n_pairs,)."""
    k = wp.tid()
    j = pair_joint[k]
    lim = joint_limits[j]
    q_star, d_t, d_r = joint_projection(
        joint_type[j],
        joint_axis[j],
        lim[0],
        lim[1],
        joint_origin[j],
        joint_child_offset[j],
        X_parent[k],
        X_child[k],
    )
    log_psi_out[k] = log_psi_from_error(d_t, d_r, sigma_t, sigma_r)
    q_out[k] = q_star
    err_out[k] = wp.vec2(d_t, d_r)


@wp.kernel(enable_backward=False)
def joint_state_kernel(
    # Model:
    joint_parent: wp.array(dtype=int),
    joint_child: wp.array(dtype=int),
    joint_type: wp.array(dtype=int),
    joint_axis: wp.array(dtype=wp.vec3),
    joint_limits: wp.array(dtype=wp.vec2),
    joint_origin: wp.array(dtype=wp.transform),
    joint_child_offset: wp.array(dtype=wp.transform),
    # Data in:
    part_pose: wp.array(dtype=wp.transform),
    sigma_t: float,
    sigma_r: float,
    # Data out:
    log_psi_out: wp.array(dtype=float),
    q_out: wp.array(dtype=float),
):
    """Per joint, log psi and q* of one pose per part (e.g. the estimate). Launch (n_joints,)."""
    j = wp.tid()
    lim = joint_limits[j]
    q_star, d_t, d_r = joint_projection(
        joint_type[j],
        joint_axis[j],
        lim[0],
        lim[1],
        joint_origin[j],
        joint_child_offset[j],
        part_pose[joint_parent[j]],
        part_pose[joint_child[j]],
    )
    log_psi_out[j] = log_psi_from_error(d_t, d_r, sigma_t, sigma_r)
    q_out[j] = q_star
