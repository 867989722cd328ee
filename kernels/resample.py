"""Resampling kernels: per-part weight normalisation (max, argmax, cumulative sum, ESS), systematic
resampling, message sender subsampling, SE(3) diffusion and noise annealing.

Layout: ``log_w`` and ``poses`` are (n_parts, n_cap); every part's row is normalised over all its n_cap
columns. The per-part inclusive prefix sum is chunked so that no thread walks a whole row: each thread
scans one chunk of ``CHUNK`` weights (``chunk_scan``), one thread per part scans the chunk totals
(``part_scan``) and every element then adds its chunk's offset (``chunk_fixup``). Sums accumulate in float64
and are combined in a fixed order, so the result is deterministic (no float atomics).

Degenerate rows: NaN log weights count as -inf (weight 0); a row whose log weights are all -inf or NaN is
treated as uniform (every weight 1); +inf log weights share all the mass. Weights are exp(log_w - max), so the
heaviest particle has weight 1 and a row's total is >= 1.
"""

import warp as wp

from .common import perturb_quat, stage_rng

CHUNK = wp.constant(64)
"""Weights scanned by one thread in the chunked prefix sum."""

# Distinct random stages (kernels/common.py stage_rng) of the kernels of this module.
STAGE_RESAMPLE = wp.constant(11)
STAGE_SENDERS = wp.constant(12)
STAGE_DIFFUSE = wp.constant(13)
STAGE_FLIP = wp.constant(14)


@wp.func
def particle_weight(lw: float, lw_max: float) -> float:
    """Unnormalised weight exp(lw - lw_max) of a log weight given its row's max (see module docstring)."""
    if wp.isinf(lw_max) and lw_max < 0.0:
        return 1.0  # every log weight of the row is -inf or NaN: uniform
    if wp.isnan(lw):
        return 0.0
    if lw == lw_max:
        return 1.0  # also covers lw = lw_max = +inf
    return wp.exp(lw - lw_max)


@wp.kernel
def chunk_max(
    # Data in:
    log_w: wp.array2d(dtype=float),
    # Data out:
    chunk_max_out: wp.array2d(dtype=float),
    chunk_arg_out: wp.array2d(dtype=int),
):
    """Max and first argmax of each chunk of each row of log_w (NaN never wins).

    Launch (n_parts, n_chunks).
    """
    p, c = wp.tid()
    n = log_w.shape[1]
    begin = c * CHUNK
    end = wp.min(begin + CHUNK, n)
    best = float(-wp.inf)
    arg = begin
    for i in range(begin, end):
        v = log_w[p, i]
        if v > best:
            best = v
            arg = i
    chunk_max_out[p, c] = best
    chunk_arg_out[p, c] = arg


@wp.kernel
def part_max(
    # Data in:
    chunk_max: wp.array2d(dtype=float),
    chunk_arg: wp.array2d(dtype=int),
    # Data out:
    max_out: wp.array(dtype=float),
    arg_out: wp.array(dtype=int),
):
    """Row max and its first index from the chunk maxima (ties go to the lowest index). Launch (n_parts,)."""
    p = wp.tid()
    best = float(-wp.inf)
    arg = wp.int32(0)
    for c in range(chunk_max.shape[1]):
        v = chunk_max[p, c]
        if v > best:
            best = v
            arg = chunk_arg[p, c]
    max_out[p] = best
    arg_out[p] = arg


@wp.kernel
def chunk_scan(
    # Data in:
    log_w: wp.array2d(dtype=float),
    lw_max: wp.array(dtype=float),
    # Data out:
    cdf_out: wp.array2d(dtype=float),
    chunk_sum_out: wp.array2d(dtype=wp.float64),
    chunk_sq_out: wp.array2d(dtype=wp.float64),
):
    """Inclusive scan of the weights inside each chunk, with the chunk's sum and sum of squares.

    Launch (n_parts, n_chunks); ``chunk_fixup`` adds the chunk offsets afterwards.
    """
    p, c = wp.tid()
    n = log_w.shape[1]
    m = lw_max[p]
    begin = c * CHUNK
    end = wp.min(begin + CHUNK, n)
    acc = wp.float64(0.0)
    acc_sq = wp.float64(0.0)
    for i in range(begin, end):
        w = wp.float64(particle_weight(log_w[p, i], m))
        acc = acc + w
        acc_sq = acc_sq + w * w
        cdf_out[p, i] = float(acc)
    chunk_sum_out[p, c] = acc
    chunk_sq_out[p, c] = acc_sq


@wp.kernel
def part_scan(
    # Data in:
    chunk_sum: wp.array2d(dtype=wp.float64),
    chunk_sq: wp.array2d(dtype=wp.float64),
    # Data out:
    chunk_offset_out: wp.array2d(dtype=wp.float64),
    ess_out: wp.array(dtype=float),
):
    """Exclusive scan of the chunk sums of a row, and its effective sample size 1 / sum(w_norm^2).

    Launch (n_parts,).
    """
    p = wp.tid()
    acc = wp.float64(0.0)
    acc_sq = wp.float64(0.0)
    for c in range(chunk_sum.shape[1]):
        chunk_offset_out[p, c] = acc
        acc = acc + chunk_sum[p, c]
        acc_sq = acc_sq + chunk_sq[p, c]
    ess_out[p] = float(acc * acc / acc_sq)


@wp.kernel
def chunk_fixup(
    # Data in:
    chunk_offset: wp.array2d(dtype=wp.float64),
    # Data out:
    cdf_out: wp.array2d(dtype=float),
):
    """Add its chunk's offset to every local prefix sum, giving the row's inclusive cdf.

    Launch (n_parts, n_cap).
    """
    p, i = wp.tid()
    c = i / CHUNK
    if c > 0:
        cdf_out[p, i] = float(chunk_offset[p, c] + wp.float64(cdf_out[p, i]))


@wp.kernel
def gather_best(
    # Data in:
    poses: wp.array2d(dtype=wp.transform),
    arg: wp.array(dtype=int),
    # Data out:
    best_pose_out: wp.array(dtype=wp.transform),
):
    """Pose of each part's maximum-weight particle (the estimate). Launch (n_parts,)."""
    p = wp.tid()
    best_pose_out[p] = poses[p, arg[p]]


@wp.func
def first_above(cdf: wp.array2d(dtype=float), p: int, n: int, u: float) -> int:
    """First index i < n of row p with cdf[p, i] > u (n - 1 when there is none)."""
    lo = wp.int32(0)
    hi = n - 1
    while lo < hi:
        mid = (lo + hi) / 2
        if cdf[p, mid] > u:
            hi = mid
        else:
            lo = mid + 1
    return lo


@wp.func
def systematic_index(cdf: wp.array2d(dtype=float), p: int, i: int, n_draws: int, u0: float) -> int:
    """Index picked by draw i of n_draws of systematic resampling with offset u0 in [0, 1).

    Draw i takes the particle whose cdf interval [cdf[k-1], cdf[k]) contains (i + u0) / n_draws * total, so a
    zero-weight particle (an empty interval) is never picked.
    """
    n = cdf.shape[1]
    total = cdf[p, n - 1]
    # (i + u0) / n_draws < 1, but the product may round up to the total; keep u strictly below it (total >= 1:
    # the heaviest particle has weight 1) so that the first cdf above u always ends a non-empty interval.
    u = wp.min((float(i) + u0) / float(n_draws) * total, total * 0.99999988)
    return first_above(cdf, p, n, u)


@wp.kernel
def systematic_resample(
    # Data in:
    poses: wp.array2d(dtype=wp.transform),
    cdf: wp.array2d(dtype=float),
    seed: wp.array(dtype=int),
    # Data out:
    idx_out: wp.array2d(dtype=int),
    poses_out: wp.array2d(dtype=wp.transform),
):
    """Systematic resampling of idx_out.shape[1] particles per part, gathered into the first poses_out slots.

    One uniform offset per part (every thread of a part draws the same one). Launch (n_parts, n_draws).
    """
    p, i = wp.tid()
    n_draws = idx_out.shape[1]
    state = stage_rng(seed[0], STAGE_RESAMPLE, p)
    u0 = wp.randf(state)
    k = systematic_index(cdf, p, i, n_draws, u0)
    idx_out[p, i] = k
    poses_out[p, i] = poses[p, k]


@wp.kernel
def systematic_draw(
    # Data in:
    cdf: wp.array2d(dtype=float),
    seed: wp.array(dtype=int),
    stage: int,
    # Data out:
    idx_out: wp.array2d(dtype=int),
):
    """Systematic draw of idx_out.shape[1] indices per part (message senders). Launch (n_parts, n_draws)."""
    p, i = wp.tid()
    n_draws = idx_out.shape[1]
    state = stage_rng(seed[0], stage, p)
    u0 = wp.randf(state)
    idx_out[p, i] = systematic_index(cdf, p, i, n_draws, u0)


@wp.kernel
def diffuse(
    # Data in:
    seed: wp.array(dtype=int),
    noise_scale: wp.array(dtype=float),
    part_center: wp.array(dtype=wp.vec3),
    sigma_pos: float,
    sigma_rot: float,
    # Data out:
    poses_out: wp.array2d(dtype=wp.transform),
):
    """Gaussian diffusion in place: rotation q * exp(N(0, s_rot^2 I)) [rad] about the part's bounding-sphere
    centre, which moves by N(0, s_pos^2 I) [m].

    Turning about the centre keeps the noise on the part's geometry independent of where its URDF frame lies
    (a frame at a pliers' pivot, 2-7 cm off its jaw, turned rotation noise into translation). s_pos, s_rot
    are sigma_pos, sigma_rot times noise_scale[0]. Launch (n_parts, n) to diffuse the first n slots of each
    part.
    """
    p, i = wp.tid()
    state = stage_rng(seed[0], STAGE_DIFFUSE, p * poses_out.shape[1] + i)
    scale = noise_scale[0]
    x = poses_out[p, i]
    s_pos = sigma_pos * scale
    dp = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * s_pos
    q0 = wp.transform_get_rotation(x)
    q, state = perturb_quat(q0, sigma_rot * scale, state)
    c = part_center[p]
    t = wp.transform_get_translation(x) + dp + wp.quat_rotate(q0, c) - wp.quat_rotate(q, c)
    poses_out[p, i] = wp.transform(t, q)


@wp.kernel
def flip(
    # Data in:
    seed: wp.array(dtype=int),
    part_center: wp.array(dtype=wp.vec3),
    flip_prob: float,
    # Data out:
    poses_out: wp.array2d(dtype=wp.transform),
):
    """Mirror-symmetry moves in place: with probability flip_prob, turn a particle by pi about one of its part
    frame's axes (chosen uniformly) through the part's bounding-sphere centre, so the part stays where it is.

    Flat tools look nearly the same turned over, and diffusion alone cannot cross from one such mode to the
    other; the reweighting keeps whichever pose explains the observation better. Launch (n_parts, n).
    """
    p, i = wp.tid()
    state = stage_rng(seed[0], STAGE_FLIP, p * poses_out.shape[1] + i)
    if wp.randf(state) >= flip_prob:
        return
    k = wp.min(int(wp.randf(state) * 3.0), 2)
    axis = wp.vec3(0.0)
    axis[k] = 1.0
    x = poses_out[p, i]
    q = wp.transform_get_rotation(x)
    c = part_center[p]
    q_flip = q * wp.quat_from_axis_angle(axis, wp.pi)
    t = wp.transform_get_translation(x) + wp.quat_rotate(q, c) - wp.quat_rotate(q_flip, c)
    poses_out[p, i] = wp.transform(t, wp.normalize(q_flip))


@wp.kernel
def anneal_kernel(noise_scale: wp.array(dtype=float), factor: float, min_scale: float):
    """One-thread kernel: noise_scale[0] <- max(noise_scale[0] * factor, min_scale)."""
    noise_scale[0] = wp.max(noise_scale[0] * factor, min_scale)
