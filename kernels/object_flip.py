"""Object flip kernels: whole-object turns (by pi, and rolls) tested on the estimate, applied to particles.

A tool that lies turned over about one of its axes often explains the image almost as well as the right
pose, and per-part moves cannot reach it: a part turned alone no longer fits its neighbours, so the messages
kill it before it can prove itself. An object flip turns *every* part of an object by the same rigid motion
T (pi about an axis through a pivot), which leaves every joint as compatible as it was, so only the unary
decides. Turns per object: pi about each of the three axes of part q's frame, with the pivot at part q's
bounding-sphere centre, at part q's frame origin (where its joint sits for a pliers half) or at the
object's centre (the mean of its parts' centres, about the root part's axes), for every part q.

Turn t of an object with n parts (t = 0 the identity, then ``n_turns(n, roll)`` turns): for t >= 1, pivot
v = (t - 1) // 3 and axis k = (t - 1) % 3: v < n the centre of local part v, n <= v < 2 n the origin of
local part v - n, v = 2 n the object centre. With a roll angle r > 0 (``Config.object_flip_roll``) six more
turns follow: v = 2 n + 1 turns by +r, v = 2 n + 2 by -r, about axis k of the root part through the object
centre (a tool lying rolled about its long axis, which turns by pi do not reach), each only where bit k of
the object's ``roll_axes`` is set (an axis the object is nearly symmetric about is left out: a roll about
it cannot be told apart in the image, and taken on noise it moves the ADD); a left-out turn holds
``unscored_pose`` and takes no part in the choice.

The search has two stages. First every exact turn is scored (``flip_exact``, one column per turn, column
0 the estimate) and ``flip_top`` keeps each object's K best (``Config.object_flip_top``; 0, the default,
keeps every turn). Then the estimate and each of those turns come in ``jitter - 1`` more copies, each
followed by a random small rigid motion about the moved object's centre (std sigma_pos, sigma_rot;
``flip_jitter``), since a wrong mode is rarely an exact turn of the right pose; the estimate and its copies
are the "stay" track that the best turn must beat. A copy is candidate j = t jitter + m (copy m = 1 ..
jitter - 1 of turn t; j = t jitter is the exact turn) and its jitter is drawn from the device seed, the
object and j, so ``flip_tracks`` rebuilds the same motion from the chosen j alone (``flip_choose`` or,
after a coarse look, ``flip_rescore_choose`` chooses it). A K > 0 leaves out the copies
of the turns that score poorly unjittered, and those are often the turns that rescue a tool
(benchmarks/NOTES.md, session 10).

A coarse first look (``Config.object_flip_coarse_rays`` > 0) scores those candidates at a smaller ray cap
(about a third of the cost at 16 rays against 32), then ``flip_rescore_pick`` keeps each object's R best
turn candidates (``Config.object_flip_rescore``), ``flip_rescore_pose`` rebuilds them and the stay track
(the estimate and its copies) from their candidate indices, and they are scored again at the full cap
before ``flip_rescore_choose`` chooses: the ranking is coarse, the comparison that decides is not.

Refinement (``refine_candidates``, ``refine_choose``, a few rounds) searches both tracks alike: every round
draws M rigid motions about the moved object's centre around the best turn and M around the best stay
(halving the scale each round; drawn from the solver's device seed, so fresh at every call) and each track
keeps its best sample if it scores higher. A turn is taken only where the refined turn beats the refined
stay by more than the margin: comparing a turn picked from dozens of perturbed candidates and then
polished against the single unpolished estimate would favour the turn by the search alone, and did (a
hammer flipped back and forth between its two modes at every call). Where no turn is taken and
``settle`` is on, the refined stay moves the object's particles if it beats the estimate.

Layout: ``best_pose`` (n_parts,) is the estimate (maximum-weight particle) of every global part,
``part_object`` (n_parts,) its object, ``object_start`` / ``object_count`` (n_objects,) the global index of
each object's first part and its part count; exact-turn poses are (n_parts, 1 + T) with T the most turns of
an object, jittered poses (n_parts, (K + 1) (jitter - 1)), the stay track's copies first; refinement poses
are (n_parts, 2 M), the turn track's M samples first. A column that takes no part in an object's choice
(past its own turns, a left-out roll turn, an empty jitter slot) holds ``unscored_pose``, behind the camera,
where the unary casts no ray: in a scene of tools of different part counts the widths are the widest
object's, and these columns were a third of the candidates of the two-part tools.
"""

import warp as wp

from .common import perturb_quat, stage_rng

STAGE_OBJECT_FLIP = wp.constant(15)
"""Random stage (kernels/common.py stage_rng) of the jittered candidates."""
STAGE_OBJECT_REFINE = wp.constant(16)
"""Random stage of the refinement samples (drawn from the device seed, offset by 65537 per round)."""
UNSCORED_Z = wp.constant(-1.0e3)
"""Camera z [m] of ``unscored_pose``: every part's bounding sphere lies behind the unary's near plane."""


@wp.func
def unscored_pose() -> wp.transform:
    """The pose of a candidate column that no choice reads: 1 km behind the camera, so the unary's pixel box
    is empty and it casts no ray (its log unary is the nothing-visible value, never read)."""
    return wp.transform(wp.vec3(0.0, 0.0, UNSCORED_Z), wp.quat_identity())


@wp.func
def pivot_turn(axis: wp.vec3, angle: float, pivot: wp.vec3) -> wp.transform:
    """The turn by ``angle`` about the unit ``axis`` through ``pivot``: x -> R x + pivot - R pivot."""
    q = wp.quat_from_axis_angle(axis, angle)
    return wp.transform(pivot - wp.quat_rotate(q, pivot), q)


@wp.func
def pi_turn(axis: wp.vec3, pivot: wp.vec3) -> wp.transform:
    """The turn by pi about the unit ``axis`` through ``pivot``."""
    return pivot_turn(axis, wp.pi, pivot)


@wp.func
def candidate_turn(
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    start: int,
    count: int,
    j: int,
    roll: float,
) -> wp.transform:
    """The rigid motion of candidate j >= 1 of the object whose parts are start .. start + count - 1."""
    v = (j - 1) // 3
    k = (j - 1) - 3 * v
    e = wp.vec3(0.0)
    e[k] = 1.0
    if v > 2 * count:  # roll turns: +-roll about the root part's axes through the object centre
        centre = object_centre(best_pose, part_center, start, count)
        angle = roll
        if v == 2 * count + 2:
            angle = -roll
        return pivot_turn(wp.quat_rotate(wp.transform_get_rotation(best_pose[start]), e), angle, centre)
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
def n_object_turns(n: int, roll: float) -> int:
    """Turns of an object of n parts, the identity not counted: the 3 (2 n + 1) turns by pi and, with
    roll > 0, the 6 roll turns."""
    n_turns = 3 * (2 * n + 1)
    if roll > 0.0:
        n_turns = n_turns + 6
    return n_turns


@wp.func
def turn_used(t: int, n: int, roll: float, axes: int) -> bool:
    """Whether turn t (0 the identity) is one of an object of n parts (t up to its count) and, for a roll
    turn, about an axis in its ``roll_axes`` bits."""
    if t > n_object_turns(n, roll):
        return False
    if t == 0:
        return True
    v = (t - 1) // 3
    if v <= 2 * n:
        return True
    k = (t - 1) - 3 * v
    return ((axes >> k) & 1) != 0


@wp.func
def candidate_motion(
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    start: int,
    count: int,
    j: int,
    jitter: int,
    roll: float,
    seed: int,
    o: int,
    sigma_pos: float,
    sigma_rot: float,
) -> wp.transform:
    """Motion of candidate j: turn j // jitter (0 the identity), composed for copies j % jitter > 0 with a
    random rigid motion about the moved object's centre (seeded by seed, object and j)."""
    t = wp.transform_identity()
    if j >= jitter:
        t = candidate_turn(best_pose, part_center, start, count, j // jitter, roll)
    if j % jitter == 0:
        return t
    state = stage_rng(seed, STAGE_OBJECT_FLIP, o * 4096 + j)
    return perturbed(t, object_centre(best_pose, part_center, start, count), state, sigma_pos, sigma_rot)


@wp.kernel
def flip_exact(
    # Data in:
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    part_object: wp.array(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    roll_axes: wp.array(dtype=int),
    roll: float,
    # Data out:
    exact_pose_out: wp.array2d(dtype=wp.transform),
):
    """Pose of global part p under exact turn t of its object (column t; the estimate at t = 0;
    ``unscored_pose`` past the object's turns and for a left-out roll turn). Launch (n_parts, 1 + most turns
    of an object)."""
    p, t = wp.tid()
    o = part_object[p]
    n = object_count[o]
    x = best_pose[p]
    if t == 0:
        exact_pose_out[p, t] = x
        return
    if not turn_used(t, n, roll, roll_axes[o]):
        exact_pose_out[p, t] = unscored_pose()
        return
    turn = candidate_turn(best_pose, part_center, object_start[o], n, t, roll)
    exact_pose_out[p, t] = wp.transform_multiply(turn, x)


@wp.func
def object_log_unary(log_unary: wp.array2d(dtype=float), start: int, count: int, j: int) -> float:
    """Summed log phi of column j over the parts start .. start + count - 1 of one object."""
    s = float(0.0)
    for i in range(count):
        s = s + log_unary[start + i, j]
    return s


@wp.kernel
def flip_top(
    # Data in:
    exact_log_unary: wp.array2d(dtype=float),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    roll_axes: wp.array(dtype=int),
    roll: float,
    # Data out:
    top_turn_out: wp.array2d(dtype=int),
):
    """Per object, its K = top_turn_out.shape[1] used turns (t >= 1, left-out rolls never) of highest summed
    exact log unary, best first (the lower t on ties); where K is at least its used turns, all of them in
    turn order (no ranking needed); -1 in the slots past its used turns. Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    axes = roll_axes[o]
    K = top_turn_out.shape[1]
    n_used = int(0)
    for t in range(1, n_object_turns(n, roll) + 1):
        if turn_used(t, n, roll, axes):
            n_used += 1
    if n_used <= K:
        s = int(0)
        for t in range(1, n_object_turns(n, roll) + 1):
            if turn_used(t, n, roll, axes):
                top_turn_out[o, s] = t
                s += 1
        for r in range(s, K):
            top_turn_out[o, r] = -1
        return
    for s in range(K):
        best = float(-wp.inf)
        arg = int(-1)
        for t in range(1, n_object_turns(n, roll) + 1):
            if not turn_used(t, n, roll, axes):
                continue
            taken = bool(False)
            for r in range(s):
                if top_turn_out[o, r] == t:
                    taken = True
            if taken:
                continue
            v = object_log_unary(exact_log_unary, start, n, t)
            if arg < 0 or v > best:
                best = v
                arg = t
        top_turn_out[o, s] = arg


@wp.func
def jitter_candidate(top_turn: wp.array2d(dtype=int), o: int, c: int, jitter: int) -> int:
    """Candidate index j (``candidate_motion``) of jittered column c: slot c // (jitter - 1) (0 the stay
    track, s >= 1 the object's s-th best exact turn), copy c % (jitter - 1) + 1; -1 for an empty slot."""
    s = c // (jitter - 1)
    t = int(0)
    if s > 0:
        t = top_turn[o, s - 1]
    if t < 0:
        return -1
    return t * jitter + c % (jitter - 1) + 1


@wp.kernel
def flip_jitter(
    # Data in:
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    part_object: wp.array(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    top_turn: wp.array2d(dtype=int),
    jitter: int,
    roll: float,
    seed: wp.array(dtype=int),
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    jit_pose_out: wp.array2d(dtype=wp.transform),
):
    """Pose of global part p under jittered column c of its object (``jitter_candidate``; ``unscored_pose``
    for an empty slot). Launch (n_parts, (K + 1) (jitter - 1)), jitter >= 2."""
    p, c = wp.tid()
    o = part_object[p]
    j = jitter_candidate(top_turn, o, c, jitter)
    x = best_pose[p]
    if j < 0:
        jit_pose_out[p, c] = unscored_pose()
        return
    n = object_count[o]
    t = candidate_motion(
        best_pose, part_center, object_start[o], n, j, jitter, roll, seed[0], o, sigma_pos, sigma_rot
    )
    jit_pose_out[p, c] = wp.transform_multiply(t, x)


@wp.func
def decide(
    o: int,
    margin: float,
    settle: int,
    turn: wp.array(dtype=wp.transform),
    turn_score: wp.array(dtype=float),
    stay: wp.array(dtype=wp.transform),
    stay_score: wp.array(dtype=float),
    base: wp.array(dtype=float),
    flip_out: wp.array(dtype=wp.transform),
    flip_on_out: wp.array(dtype=int),
    flip_gain_out: wp.array(dtype=float),
):
    """Object o's decision from its two tracks: the turn (flip_on = 1) where it beats the stay by more than
    ``margin``, else with ``settle`` the stay (flip_on = 2) where it beats the estimate, else nothing."""
    gain = turn_score[o] - stay_score[o]
    flip_gain_out[o] = gain
    flip_on_out[o] = 0
    flip_out[o] = wp.transform_identity()
    if gain > margin:
        flip_on_out[o] = 1
        flip_out[o] = turn[o]
    elif settle != 0 and stay_score[o] > base[o]:
        flip_on_out[o] = 2
        flip_out[o] = stay[o]


@wp.func
def keep_best(
    j: int,
    v: float,
    split: int,
    best_a: float,
    arg_a: int,
    best_b: float,
    arg_b: int,
):
    """Two tracks' bests after candidate j scored v: candidates below ``split`` belong to track a, the rest
    to track b; a track keeps its first best on ties. Returns (best_a, arg_a, best_b, arg_b)."""
    if j < split:
        if v > best_a:
            best_a = v
            arg_a = j
    elif v > best_b:
        best_b = v
        arg_b = j
    return best_a, arg_a, best_b, arg_b


@wp.kernel
def flip_tracks(
    # Data in:
    turn_arg: wp.array(dtype=int),
    turn_score: wp.array(dtype=float),
    stay_arg: wp.array(dtype=int),
    stay_score: wp.array(dtype=float),
    base: wp.array(dtype=float),
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    margin: float,
    settle: int,
    jitter: int,
    roll: float,
    seed: wp.array(dtype=int),
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    turn_out: wp.array(dtype=wp.transform),
    stay_out: wp.array(dtype=wp.transform),
    flip_out: wp.array(dtype=wp.transform),
    flip_on_out: wp.array(dtype=int),
    flip_gain_out: wp.array(dtype=float),
):
    """Per object, the motions of the best turn and best stay candidates that ``flip_choose`` or
    ``flip_rescore_choose`` chose (turn_arg, stay_arg; rebuilt by ``candidate_motion``), then the decision
    (``decide``). Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    s = seed[0]
    turn_out[o] = candidate_motion(
        best_pose, part_center, start, n, turn_arg[o], jitter, roll, s, o, sigma_pos, sigma_rot
    )
    stay_out[o] = candidate_motion(
        best_pose, part_center, start, n, stay_arg[o], jitter, roll, s, o, sigma_pos, sigma_rot
    )
    decide(
        o,
        margin,
        settle,
        turn_out,
        turn_score,
        stay_out,
        stay_score,
        base,
        flip_out,
        flip_on_out,
        flip_gain_out,
    )


@wp.kernel
def flip_choose(
    # Data in:
    exact_log_unary: wp.array2d(dtype=float),
    jit_log_unary: wp.array2d(dtype=float),
    top_turn: wp.array2d(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    roll_axes: wp.array(dtype=int),
    jitter: int,
    roll: float,
    # Data out:
    turn_arg_out: wp.array(dtype=int),
    turn_score_out: wp.array(dtype=float),
    stay_arg_out: wp.array(dtype=int),
    stay_score_out: wp.array(dtype=float),
    base_out: wp.array(dtype=float),
):
    """Per object, the best candidate (highest summed log unary over its parts; exact columns first, then
    jittered, the first on ties) of the stay track (the estimate and its copies) and of the turns (the
    exact turns used and the copies of the best K): their candidate indices j and scores, and the
    estimate's score (``base``); ``flip_tracks`` decides. The pairwise terms are the same for every
    candidate (one rigid motion for all parts), so they need no comparing. ``jit_log_unary`` has (K + 1)
    (jitter - 1) columns (none for jitter 1). Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    axes = roll_axes[o]
    base = object_log_unary(exact_log_unary, start, n, 0)
    base_out[o] = base
    best_stay = base
    best_turn = float(-wp.inf)
    arg_stay = int(0)
    arg_turn = int(jitter)
    for t in range(1, n_object_turns(n, roll) + 1):
        if turn_used(t, n, roll, axes):
            v = object_log_unary(exact_log_unary, start, n, t)
            if v > best_turn:
                best_turn = v
                arg_turn = t * jitter
    for c in range(jit_log_unary.shape[1]):
        j = jitter_candidate(top_turn, o, c, jitter)
        if j < 0:
            continue
        v = object_log_unary(jit_log_unary, start, n, c)
        best_stay, arg_stay, best_turn, arg_turn = keep_best(
            j, v, jitter, best_stay, arg_stay, best_turn, arg_turn
        )
    turn_arg_out[o] = arg_turn
    turn_score_out[o] = best_turn
    stay_arg_out[o] = arg_stay
    stay_score_out[o] = best_stay


@wp.kernel
def flip_rescore_pick(
    # Data in:
    exact_log_unary: wp.array2d(dtype=float),
    jit_log_unary: wp.array2d(dtype=float),
    top_turn: wp.array2d(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    roll_axes: wp.array(dtype=int),
    jitter: int,
    roll: float,
    # Data out:
    rescore_turn_out: wp.array2d(dtype=int),
):
    """Per object, the candidate indices j of its R = rescore_turn_out.shape[1] turn candidates (the exact
    turns used and the jittered copies of the top turns, as ``flip_choose`` reads them) of highest summed log
    unary on the first, coarse look, best first (the one ``flip_choose`` reads first on ties); -1 past its
    candidates. ``jit_log_unary`` has (K + 1) (jitter - 1) columns (none for jitter 1). Launch
    (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    axes = roll_axes[o]
    n_exact = n_object_turns(n, roll)
    R = rescore_turn_out.shape[1]
    for r in range(R):
        best = float(-wp.inf)
        arg = int(-1)
        # exact columns t = 1 .. n_exact, then jittered columns; the copies of the estimate are not turns
        for k in range(n_exact + jit_log_unary.shape[1]):
            j = int(-1)
            v = float(0.0)
            if k < n_exact:
                if turn_used(k + 1, n, roll, axes):
                    j = (k + 1) * jitter
                    v = object_log_unary(exact_log_unary, start, n, k + 1)
            else:
                c = k - n_exact
                j = jitter_candidate(top_turn, o, c, jitter)
                if j >= jitter:
                    v = object_log_unary(jit_log_unary, start, n, c)
                else:
                    j = -1
            if j < 0:
                continue
            taken = bool(False)
            for q in range(r):
                if rescore_turn_out[o, q] == j:
                    taken = True
            if taken:
                continue
            if arg < 0 or v > best:
                best = v
                arg = j
        rescore_turn_out[o, r] = arg


@wp.func
def rescore_candidate(rescore_turn: wp.array2d(dtype=int), o: int, c: int, jitter: int) -> int:
    """Candidate index j of rescored column c: the stay track's j = c for c < jitter (the estimate and its
    copies), then the object's picked turn candidates (-1: none)."""
    if c < jitter:
        return c
    return rescore_turn[o, c - jitter]


@wp.kernel
def flip_rescore_pose(
    # Data in:
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    part_object: wp.array(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    rescore_turn: wp.array2d(dtype=int),
    jitter: int,
    roll: float,
    seed: wp.array(dtype=int),
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    rescore_pose_out: wp.array2d(dtype=wp.transform),
):
    """Pose of global part p under rescored column c of its object (``rescore_candidate``; the motion of
    ``candidate_motion``, so the same pose as its column of the first look; ``unscored_pose`` for none).
    Launch (n_parts, jitter + R)."""
    p, c = wp.tid()
    o = part_object[p]
    j = rescore_candidate(rescore_turn, o, c, jitter)
    if j < 0:
        rescore_pose_out[p, c] = unscored_pose()
        return
    start = object_start[o]
    n = object_count[o]
    t = candidate_motion(best_pose, part_center, start, n, j, jitter, roll, seed[0], o, sigma_pos, sigma_rot)
    rescore_pose_out[p, c] = wp.transform_multiply(t, best_pose[p])


@wp.kernel
def flip_rescore_choose(
    # Data in:
    rescore_log_unary: wp.array2d(dtype=float),
    rescore_turn: wp.array2d(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    jitter: int,
    # Data out:
    turn_arg_out: wp.array(dtype=int),
    turn_score_out: wp.array(dtype=float),
    stay_arg_out: wp.array(dtype=int),
    stay_score_out: wp.array(dtype=float),
    base_out: wp.array(dtype=float),
):
    """``flip_choose`` on the rescored columns (the full ray cap): the best of the stay track (column 0 the
    estimate, whose score is ``base``) and the best of the picked turn candidates (the first on ties), as
    candidate indices j and scores; ``flip_tracks`` decides. Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    base = object_log_unary(rescore_log_unary, start, n, 0)
    base_out[o] = base
    best_stay = base
    best_turn = float(-wp.inf)
    arg_stay = int(0)
    arg_turn = int(jitter)
    for c in range(1, rescore_log_unary.shape[1]):
        j = rescore_candidate(rescore_turn, o, c, jitter)
        if j < 0:
            continue
        v = object_log_unary(rescore_log_unary, start, n, c)
        best_stay, arg_stay, best_turn, arg_turn = keep_best(
            j, v, jitter, best_stay, arg_stay, best_turn, arg_turn
        )
    turn_arg_out[o] = arg_turn
    turn_score_out[o] = best_turn
    stay_arg_out[o] = arg_stay
    stay_score_out[o] = best_stay


@wp.func
def refine_motion(
    start: wp.transform, centre: wp.vec3, seed: int, o: int, m: int, sigma_pos: float, sigma_rot: float
) -> wp.transform:
    """Sample m of a refinement round: ``start`` followed by a random rigid motion about the moved centre."""
    state = stage_rng(seed, STAGE_OBJECT_REFINE, o * 4096 + m)
    return perturbed(start, centre, state, sigma_pos, sigma_rot)


@wp.kernel
def refine_candidates(
    # Data in:
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    part_object: wp.array(dtype=int),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    turn: wp.array(dtype=wp.transform),
    stay: wp.array(dtype=wp.transform),
    seed: wp.array(dtype=int),
    round_index: int,
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    ref_pose_out: wp.array2d(dtype=wp.transform),
):
    """Pose of part p under refinement sample m of its object: around the best turn for m < M, around the
    best stay for m >= M (M = half the columns). Launch (n_parts, 2 M)."""
    p, m = wp.tid()
    o = part_object[p]
    c = object_centre(best_pose, part_center, object_start[o], object_count[o])
    around = turn[o]
    if m >= ref_pose_out.shape[1] // 2:
        around = stay[o]
    t = refine_motion(around, c, seed[0] + 65537 * round_index, o, m, sigma_pos, sigma_rot)
    ref_pose_out[p, m] = wp.transform_multiply(t, best_pose[p])


@wp.kernel
def refine_choose(
    # Data in:
    ref_log_unary: wp.array2d(dtype=float),
    best_pose: wp.array(dtype=wp.transform),
    part_center: wp.array(dtype=wp.vec3),
    object_start: wp.array(dtype=int),
    object_count: wp.array(dtype=int),
    base: wp.array(dtype=float),
    margin: float,
    settle: int,
    seed: wp.array(dtype=int),
    round_index: int,
    sigma_pos: float,
    sigma_rot: float,
    # Data in and out:
    turn: wp.array(dtype=wp.transform),
    turn_score: wp.array(dtype=float),
    stay: wp.array(dtype=wp.transform),
    stay_score: wp.array(dtype=float),
    # Data out:
    flip_out: wp.array(dtype=wp.transform),
    flip_on_out: wp.array(dtype=int),
    flip_gain_out: wp.array(dtype=float),
):
    """Each track of each object keeps its best refinement sample where it scores above the track's current
    best, then the decision (``decide``). Launch (n_objects,)."""
    o = wp.tid()
    start = object_start[o]
    n = object_count[o]
    M = ref_log_unary.shape[1] // 2
    c = object_centre(best_pose, part_center, start, n)
    s0 = seed[0] + 65537 * round_index
    best_turn = turn_score[o]
    best_stay = stay_score[o]
    arg_turn = int(-1)
    arg_stay = int(-1)
    for m in range(2 * M):  # the turn track's samples first
        s = object_log_unary(ref_log_unary, start, n, m)
        best_turn, arg_turn, best_stay, arg_stay = keep_best(
            m, s, M, best_turn, arg_turn, best_stay, arg_stay
        )
    if arg_turn >= 0:
        turn[o] = refine_motion(turn[o], c, s0, o, arg_turn, sigma_pos, sigma_rot)
        turn_score[o] = best_turn
    if arg_stay >= 0:
        stay[o] = refine_motion(stay[o], c, s0, o, arg_stay, sigma_pos, sigma_rot)
        stay_score[o] = best_stay
    decide(o, margin, settle, turn, turn_score, stay, stay_score, base, flip_out, flip_on_out, flip_gain_out)


@wp.func
def moved(motion: wp.transform, x: wp.transform) -> wp.transform:
    """motion * x with its rotation renormalised (the flips compose many motions over a run)."""
    y = wp.transform_multiply(motion, x)
    return wp.transform(wp.transform_get_translation(y), wp.normalize(wp.transform_get_rotation(y)))


@wp.kernel
def flip_apply(
    # Data in:
    part_object: wp.array(dtype=int),
    flip: wp.array(dtype=wp.transform),
    flip_on: wp.array(dtype=int),
    # Data in and out:
    poses: wp.array2d(dtype=wp.transform),
    best_pose: wp.array(dtype=wp.transform),
):
    """poses[p, i] <- flip[o] * poses[p, i] for the parts of every object that takes a motion (flip_on > 0),
    and best_pose[p] with them (thread i = 0), so the estimate stays where its particles are.

    Launch (n_parts, n_keep)."""
    p, i = wp.tid()
    o = part_object[p]
    if flip_on[o] == 0:
        return
    poses[p, i] = moved(flip[o], poses[p, i])
    if i == 0:
        best_pose[p] = moved(flip[o], best_pose[p])
