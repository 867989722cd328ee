"""Object flip kernels: whole-object turns by pi, tested on the estimate, applied to every particle.

A tool that lies turned over about one of its axes often explains the image almost as well as the right
pose, and per-part moves cannot reach it: a part turned alone no longer fits its neighbours, so the messages
kill it before it can prove itself. An object flip turns *every* part of an object by the same rigid motion
T (pi about an axis through a pivot), which leaves every joint as compatible as it was, so only the unary
decides. Candidates per object: pi about each of the three axes of part q's frame, with the pivot at part
q's bounding-sphere centre, at part q's frame origin (where its joint sits for a pliers half) or at the
object's centre (the mean of its parts' centres, about the root part's axes), for every part q.

Each turn comes in ``jitter`` copies: the exact turn, then the turn followed by a random small rigid motion
about the turned object's centre (std sigma_pos, sigma_rot; drawn from the device seed, the object and the
candidate index, so the choosing kernel rebuilds the same motion), since a wrong mode is rarely an exact
turn of the right pose.

Candidate j of an object with n parts (``n_candidates(n, jitter) = 1 + jitter 3 (2 n + 1)``): j = 0 is the
estimate itself; for j >= 1, turn t = (j - 1) // jitter + 1 (copy (j - 1) % jitter, 0 the exact one) with
pivot v = (t - 1) // 3 and axis k = (t - 1) % 3: v < n the centre of local part v, n <= v < 2 n the origin
of local part v - n, v = 2 n the object centre.

Refinement (``refine_candidates``, ``refine_choose``, a few rounds): for the same reason each object's best
turn is improved by local search before it is compared with the estimate: every round draws M rigid motions
about the turned object's centre (halving the scale each round; drawn from the solver's device seed, so
fresh at every call) and keeps the best if it scores higher.

Layout: ``best_pose`` (n_parts,) is the estimate (maximum-weight particle) of every global part,
``part_object`` (n_parts,) its object, ``object_start`` / ``object_count`` (n_objects,) the global index of
each object's first part and its part count; candidate poses are (n_parts, n_cand) with n_cand the largest
object's candidate count (columns past an object's own count repeat the estimate).
"""

import warp as wp

from .common import perturb_quat, stage_rng

STAGE_OBJECT_FLIP = wp.constant(15)
"""Random stage (kernels/common.py stage_rng) of the jittered candidates."""
STAGE_OBJECT_REFINE = wp.constant(16)
"""Random stage of the refinement samples (drawn from the device seed, offset by 65537 per round)."""


@wp.func
def pi_turn(axis: wp.vec3, pivot: wp.vec3) -> wp.transform:
    """The turn by pi about the unit ``axis`` through ``pivot``: x -> R x + pivot - R pivot."""
    q = wp.quat_from_axis_angle(axis, wp.pi)
    return wp.transform(pivot - wp.quat_rotate(q, pivot), q)


@wp.func
def candidate_turn(
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    start: int,
    count: int,
    j: int,
) -> wp.transform:
    """The rigid motion of candidate j >= 1 of the object whose parts are start .. start + count - 1."""
    v = (j - 1) // 3
    k = (j - 1) - 3 * v
    e = wp.vec3(0.0)
    e[k] = 1.0
    if v < 2 * count:
        local = v
        if v >= count:
            local = v - count
        x = best_pose[start + local]
        pivot = wp.transform_get_translation(x)
        if v < count:
            pivot = wp.transform_point(x, part_center[start + local])
        return pi_turn(wp.quat_rotate(wp.transform_get_rotation(x), e), pivot)
    centre = object_centre(best_pose, part_center, start, count)
    return pi_turn(wp.quat_rotate(wp.transform_get_rotation(best_pose[start]), e), centre)


@wp.func
def object_centre(
    best_pose: wp.array(dtype=wp.transform), part_center: wp.array(dtype=wp.vec3), start: int, count: int
) -> wp.vec3:
    """Mean of the bounding-sphere centres of the object's parts at their estimates (camera frame)."""
    centre = wp.vec3(0.0)
    for i in range(count):
        centre = centre + wp.transform_point(best_pose[start + i], part_center[start + i])
    return centre / float(count)


@wp.func
def perturbed(t: wp.transform, centre: wp.vec3, state: wp.uint32, sigma_pos: float, sigma_rot: float):
    """``t`` followed by a random rigid motion about t(centre): a Gaussian axis-angle turn (std sigma_rot
    per component) and a Gaussian shift (std sigma_pos per axis)."""
    dq, state = perturb_quat(wp.quat_identity(), sigma_rot, state)
    dt = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * sigma_pos
    c = wp.transform_point(t, centre)
    return wp.transform_multiply(wp.transform(c - wp.quat_rotate(dq, c) + dt, dq), t)


@wp.func
def candidate_motion(
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    start: int,
    count: int,
    j: int,
    jitter: int,
    seed: int,
    o: int,
    sigma_pos: float,
    sigma_rot: float,
) -> wp.transform:
    """Motion of candidate j >= 1: turn (j - 1) // jitter + 1, composed for (j - 1) % jitter > 0 with a
    random rigid motion about the turned object's centre (seeded by seed, object and j)."""
    t = candidate_turn(best_pose, part_center, start, count, (j - 1) // jitter + 1)
    if (j - 1) % jitter == 0:
        return t
    state = stage_rng(seed, STAGE_OBJECT_FLIP, o * 4096 + j)
    return perturbed(t, object_centre(best_pose, part_center, start, count), state, sigma_pos, sigma_rot)


@wp.kernel
def flip_candidates(
    # Data in:
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    part_object: wp.array(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    jitter: int,
    seed: wp.array(dtype=int),
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    cand_pose_out: wp.array2d(dtype=wp.transform),
):
    """Pose of global part p under candidate j of its object (the estimate where j is 0 or past the object's
    candidates). Launch (n_parts, n_cand)."""
    p, j = wp.tid()
    o = part_object[p]
    n = object_count[o]
    x = best_pose[p]
    if j == 0 or j >= 1 + jitter * 3 * (2 * n + 1):
        cand_pose_out[p, j] = x
        return
    t = candidate_motion(
        best_pose, part_center, object_start[o], n, j, jitter, seed[0], o, sigma_pos, sigma_rot
    )
    cand_pose_out[p, j] = wp.transform_multiply(t, x)


@wp.kernel
def flip_choose(
    # Data in:
    cand_log_unary: wp.array2d(dtype=float),
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    margin: float,
    jitter: int,
    seed: wp.array(dtype=int),
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    flip_out: wp.array(dtype=wp.transform),
    flip_on_out: wp.array(dtype=int),
    flip_gain_out: wp.array(dtype=float),
    flip_base_out: wp.array(dtype=float),
):
    """Per object, the turn (j >= 1) with the highest summed log unary over its parts (first on ties); it is
    taken (flip_on = 1, flip = its motion) only if it beats the estimate by more than ``margin`` (a negative
    margin takes turns that score a little worse). ``flip_gain`` is its score minus the estimate's. The
    pairwise terms are the same for every candidate (one rigid motion for all parts), so they need no
    comparing. Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    n_cand = 1 + jitter * 3 * (2 * n + 1)
    base = float(0.0)
    for i in range(n):
        base = base + cand_log_unary[start + i, 0]
    best = float(-wp.inf)
    arg = int(1)
    for j in range(1, n_cand):
        s = float(0.0)
        for i in range(n):
            s = s + cand_log_unary[start + i, j]
        if s > best:
            best = s
            arg = j
    flip_gain_out[o] = best - base
    flip_base_out[o] = base
    flip_out[o] = candidate_motion(
        best_pose, part_center, start, n, arg, jitter, seed[0], o, sigma_pos, sigma_rot
    )
    if best - base > margin:
        flip_on_out[o] = 1
    else:
        flip_on_out[o] = 0


@wp.func
def refine_motion(
    flip: wp.transform, centre: wp.vec3, seed: int, o: int, m: int, sigma_pos: float, sigma_rot: float
) -> wp.transform:
    """Sample m of a refinement round: ``flip`` followed by a random rigid motion about the turned centre."""
    state = stage_rng(seed, STAGE_OBJECT_REFINE, o * 4096 + m)
    return perturbed(flip, centre, state, sigma_pos, sigma_rot)


@wp.kernel
def refine_candidates(
    # Data in:
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    part_object: wp.array(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    flip: wp.array(dtype=wp.transform),
    seed: wp.array(dtype=int),
    round_index: int,
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    ref_pose_out: wp.array2d(dtype=wp.transform),
):
    """Pose of part p under refinement sample m of its object's current best turn. Launch (n_parts, M)."""
    p, m = wp.tid()
    o = part_object[p]
    c = object_centre(best_pose, part_center, object_start[o], object_count[o])
    t = refine_motion(flip[o], c, seed[0] + 65537 * round_index, o, m, sigma_pos, sigma_rot)
    ref_pose_out[p, m] = wp.transform_multiply(t, best_pose[p])


@wp.kernel
def refine_choose(
    # Data in:
    ref_log_unary: wp.array2d(dtype=float),
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    flip_base: wp.array(dtype=float),
    margin: float,
    seed: wp.array(dtype=int),
    round_index: int,
    sigma_pos: float,
    sigma_rot: float,
    # Data in and out:
    flip: wp.array(dtype=wp.transform),
    flip_on: wp.array(dtype=int),
    flip_gain: wp.array(dtype=float),
):
    """Keep the best refinement sample of each object if it scores above its current best turn; then
    flip_on = 1 where the (refined) turn beats the estimate by more than ``margin``. Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    best = flip_base[o] + flip_gain[o]
    arg = int(-1)
    for m in range(ref_log_unary.shape[1]):
        s = float(0.0)
        for i in range(n):
            s = s + ref_log_unary[start + i, m]
        if s > best:
            best = s
            arg = m
    if arg >= 0:
        c = object_centre(best_pose, part_center, start, n)
        flip[o] = refine_motion(flip[o], c, seed[0] + 65537 * round_index, o, arg, sigma_pos, sigma_rot)
        flip_gain[o] = best - flip_base[o]
    if flip_gain[o] > margin:
        flip_on[o] = 1
    else:
        flip_on[o] = 0


@wp.kernel
def flip_apply(
    # Data in:
    part_object: wp.array(dtype=int),
    flip: wp.array(dtype=wp.transform),
    flip_on: wp.array(dtype=int),
    # Data out:
    poses_out: wp.array2d(dtype=wp.transform),
):
    """poses[p, i] <- flip[o] * poses[p, i] for the parts of every object whose flip was taken.

    Launch (n_parts, n_keep)."""
    p, i = wp.tid()
    o = part_object[p]
    if flip_on[o] == 0:
        return
    x = wp.transform_multiply(flip[o], poses_out[p, i])
    poses_out[p, i] = wp.transform(
        wp.transform_get_translation(x), wp.normalize(wp.transform_get_rotation(x))
    )
