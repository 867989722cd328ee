"""Tests of weight normalisation, systematic resampling, sender subsampling, diffusion and annealing
(kernels/resample.py through wbp/resample.py)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from wbp import resample as R
from wbp.kernels import resample as res_k
from wbp.kernels.common import advance_seed


def reference_weights(log_w: np.ndarray) -> np.ndarray:
    """Float64 reference of the unnormalised weights exp(log_w - max) with the documented degenerate rules."""
    lw = np.where(np.isnan(log_w), -np.inf, log_w.astype(np.float64))
    out = np.empty_like(lw)
    for p, row in enumerate(lw):
        m = row.max()
        if m == -np.inf:
            out[p] = 1.0
        elif m == np.inf:
            out[p] = (row == np.inf).astype(np.float64)
        else:
            out[p] = np.exp(row - m)
    return out


def random_poses(rng: np.random.Generator, n_parts: int, n: int) -> np.ndarray:
    """(n_parts, n, 7) random poses (position, xyzw unit quaternion), float32."""
    pos = rng.normal(size=(n_parts, n, 3))
    quat = Rotation.random(n_parts * n, random_state=rng.integers(2**31)).as_quat().reshape(n_parts, n, 4)
    return np.concatenate([pos, quat], axis=-1).astype(np.float32)


def run_resample(
    log_w: np.ndarray, n_keep: int, seed_value: int, device: str, poses: np.ndarray | None = None
):
    """Resample once; returns (buffers, poses_out as numpy)."""
    n_parts, n_cap = log_w.shape
    buf = R.ResampleBuffers.allocate(n_parts, n_cap, n_keep, device)
    if poses is None:
        poses = np.zeros((n_parts, n_cap, 7), np.float32)
        poses[..., 6] = 1.0
    poses_in = wp.array(poses, dtype=wp.transform, device=device)
    poses_out = wp.zeros((n_parts, n_cap), dtype=wp.transform, device=device)
    seed = wp.array([seed_value], dtype=int, device=device)
    R.resample(poses_in, wp.array(log_w, dtype=float, device=device), seed, buf, poses_out, device)
    return buf, poses_out.numpy()


def test_cdf_large_rows_vs_cumsum(device, rng):
    """The chunked per-part cdf matches np.cumsum in float64 to 1e-5 relative for 100,000 particles."""
    n = 100_000
    log_w = (rng.normal(size=(2, n)) * 3.0).astype(np.float32)
    log_w[1, rng.integers(n, size=1000)] = -np.inf
    buf = R.ResampleBuffers.allocate(2, n, 10, device)
    R.normalize_weights(wp.array(log_w, dtype=float, device=device), buf, device)
    want = np.cumsum(reference_weights(log_w), axis=1)
    np.testing.assert_allclose(buf.cdf.numpy(), want, rtol=1e-5)
    w = reference_weights(log_w)
    wn = w / w.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(buf.ess.numpy(), 1.0 / np.sum(wn**2, axis=1), rtol=1e-5)
    np.testing.assert_array_equal(buf.best_idx.numpy(), np.argmax(log_w, axis=1))


def test_argmax_and_ess_vs_numpy(device, rng):
    """Row max, first argmax (ties, NaN, -inf present) and ESS match NumPy; the estimate pose is gathered."""
    n_parts, n_cap = 7, 450
    log_w = (rng.normal(size=(n_parts, n_cap)) * 2.0).astype(np.float32)
    log_w[1, rng.integers(n_cap, size=50)] = np.nan
    log_w[2, rng.integers(n_cap, size=50)] = -np.inf
    top = rng.choice(n_cap, size=3, replace=False)
    log_w[3, top] = 10.0  # tie: the lowest index wins
    log_w[4, 129] = 50.0  # inside the third chunk
    poses = random_poses(rng, n_parts, n_cap)
    buf, _ = run_resample(log_w, 300, 0, device, poses)
    ref = np.where(np.isnan(log_w), -np.inf, log_w)
    want_idx = np.argmax(ref, axis=1)
    assert want_idx[3] == top.min() and want_idx[4] == 129
    np.testing.assert_array_equal(buf.best_idx.numpy(), want_idx)
    np.testing.assert_array_equal(buf.best_logw.numpy(), ref.max(axis=1))
    np.testing.assert_array_equal(buf.best_pose.numpy(), poses[np.arange(n_parts), want_idx])
    w = reference_weights(log_w)
    wn = w / w.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(buf.ess.numpy(), 1.0 / np.sum(wn**2, axis=1), rtol=1e-5)
    np.testing.assert_allclose(buf.cdf.numpy(), np.cumsum(w, axis=1), rtol=1e-5)


def test_systematic_counts_floor_or_ceil(device, rng):
    """Per draw, every index is picked floor(N w_i) or ceil(N w_i) times, and the picks are sorted."""
    n_parts, n_cap, n_keep = 6, 450, 300
    log_w = (rng.normal(size=(n_parts, n_cap)) * 1.5).astype(np.float32)
    log_w[0, : n_cap // 2] = -np.inf  # half the particles without weight
    w = reference_weights(log_w)
    expected = n_keep * w / w.sum(axis=1, keepdims=True)
    for seed_value in range(5):
        buf, _ = run_resample(log_w, n_keep, seed_value, device)
        idx = buf.idx.numpy()
        assert (np.diff(idx, axis=1) >= 0).all()
        for p in range(n_parts):
            counts = np.bincount(idx[p], minlength=n_cap)
            assert np.all(counts >= np.floor(expected[p] - 1e-4))
            assert np.all(counts <= np.ceil(expected[p] + 1e-4))
        assert (idx[0] >= n_cap // 2).all()


def assert_systematic_counts(counts: np.ndarray, draws: int, log_w: np.ndarray, m: int) -> None:
    """Mean counts over ``draws`` systematic draws of ``m`` indices match m * w, index by index.

    Per draw the count of an index is floor(m w) + Bernoulli(frac(m w)): the mean over draws has std
    sqrt(frac (1 - frac) / draws). (Counts of neighbouring indices are strongly correlated, so a chi-square
    sum over indices is not chi-square distributed; a per-index z bound is.)
    """
    w = reference_weights(log_w[None])[0]
    expected = m * w / w.sum()
    frac = expected - np.floor(expected)
    sd = np.sqrt(frac * (1 - frac) / draws) + 1e-9
    z = (counts / draws - expected) / sd
    assert np.abs(z).max() < 5.0, z


def test_systematic_counts_match_weights_statistically(device, rng):
    """Over many parts and seeds (advance_seed), the mean count of each index is N w_i (unbiased offsets)."""
    n_rows, n_cap, n_keep, n_iter = 64, 40, 30, 12
    row = (rng.normal(size=n_cap) * 1.0).astype(np.float32)
    log_w = np.tile(row, (n_rows, 1))
    buf = R.ResampleBuffers.allocate(n_rows, n_cap, n_keep, device)
    poses = wp.zeros((n_rows, n_cap), dtype=wp.transform, device=device)
    poses_out = wp.zeros((n_rows, n_cap), dtype=wp.transform, device=device)
    seed = wp.array([123], dtype=int, device=device)
    lw = wp.array(log_w, dtype=float, device=device)
    counts = np.zeros(n_cap)
    for _ in range(n_iter):
        R.resample(poses, lw, seed, buf, poses_out, device)
        wp.launch(advance_seed, dim=1, inputs=[seed], device=device)
        idx = buf.idx.numpy()
        counts += np.stack([np.bincount(r, minlength=n_cap) for r in idx]).sum(axis=0)
    assert_systematic_counts(counts, n_rows * n_iter, log_w[0], n_keep)


def test_degenerate_weights(device):
    """One particle with all the mass is always picked; all -inf or NaN rows resample uniformly; no NaN."""
    n_cap, n_keep = 150, 100
    log_w = np.full((5, n_cap), -np.inf, np.float32)
    log_w[0, 77] = -3.0  # all the mass on one particle
    log_w[2] = np.nan  # all NaN
    log_w[3, :] = np.nan
    log_w[3, 5] = -1e30  # finite but tiny: still the only candidate
    log_w[4, [10, 20]] = np.inf  # +inf shares the mass
    buf, _ = run_resample(log_w, n_keep, 3, device)
    idx = buf.idx.numpy()
    assert (idx[0] == 77).all()
    assert (idx[3] == 5).all()
    for p in (1, 2):
        counts = np.bincount(idx[p], minlength=n_cap)
        assert set(np.unique(counts)) <= {0, 1}
        assert counts.sum() == n_keep
    np.testing.assert_array_equal(np.bincount(idx[4], minlength=n_cap)[[10, 20]], [50, 50])
    for arr in (buf.cdf, buf.ess):
        assert np.isfinite(arr.numpy()).all()
    np.testing.assert_allclose(buf.ess.numpy(), [1.0, n_cap, n_cap, 1.0, 2.0], rtol=1e-6)
    np.testing.assert_array_equal(buf.best_idx.numpy(), [77, 0, 0, 5, 10])


def test_gather_into_first_slots(device, rng):
    """poses_out[:, :N] are the chosen particles; the augmented slots N.. are left untouched."""
    n_parts, n_cap, n_keep = 3, 90, 60
    log_w = rng.normal(size=(n_parts, n_cap)).astype(np.float32)
    poses = random_poses(rng, n_parts, n_cap)
    buf, out = run_resample(log_w, n_keep, 8, device, poses)
    idx = buf.idx.numpy()
    np.testing.assert_array_equal(out[:, :n_keep], np.take_along_axis(poses, idx[..., None], axis=1))
    np.testing.assert_array_equal(out[:, n_keep:], 0.0)


def test_sample_senders(device, rng):
    """Sender subsampling draws M indices per part with the systematic floor/ceil property on the unary."""
    n_parts, n_cap, m = 4, 300, 37
    log_u = (rng.normal(size=(n_parts, n_cap)) * 2.0).astype(np.float32)
    buf = R.ResampleBuffers.allocate(n_parts, n_cap, n_cap, device)
    out = wp.zeros((n_parts, m), dtype=int, device=device)
    seed = wp.array([4], dtype=int, device=device)
    R.sample_senders(wp.array(log_u, dtype=float, device=device), seed, buf, out, device)
    idx = out.numpy()
    w = reference_weights(log_u)
    expected = m * w / w.sum(axis=1, keepdims=True)
    for p in range(n_parts):
        counts = np.bincount(idx[p], minlength=n_cap)
        assert np.all(counts >= np.floor(expected[p] - 1e-4)) and np.all(
            counts <= np.ceil(expected[p] + 1e-4)
        )
    # The heaviest particle of every part is among the senders.
    assert all(np.argmax(log_u[p]) in idx[p] for p in range(n_parts))

    def draw(seed_value: int, stage: int | None = None, n_draws: int = m) -> np.ndarray:
        out = wp.zeros((n_parts, n_draws), dtype=int, device=device)
        kw = {} if stage is None else {"stage": stage}
        seed = wp.array([seed_value], dtype=int, device=device)
        R.sample_senders(wp.array(log_u, dtype=float, device=device), seed, buf, out, device, **kw)
        return out.numpy()

    # The same seed and stage reproduce the draw; another seed or another stage draws another offset.
    np.testing.assert_array_equal(draw(4), idx)
    np.testing.assert_array_equal(draw(4, int(res_k.STAGE_SENDERS)), idx)
    assert not np.array_equal(draw(5), idx)
    assert not np.array_equal(draw(4, int(res_k.STAGE_SENDERS) + 100), idx)
    # Known answer: at the resampling stage, M = N senders are exactly the particles resample picks.
    resampled, _ = run_resample(log_u, n_cap, 4, device)
    np.testing.assert_array_equal(draw(4, int(res_k.STAGE_RESAMPLE), n_cap), resampled.idx.numpy())
    assert not np.array_equal(draw(4, n_draws=n_cap), resampled.idx.numpy())


def test_sender_counts_match_weights_statistically(device, rng):
    """Over many parts and seeds (advance_seed), the mean sender count of each index is M w_i."""
    n_rows, n_cap, m, n_iter = 64, 40, 30, 12
    row = rng.normal(size=n_cap).astype(np.float32)
    log_u = np.tile(row, (n_rows, 1))
    buf = R.ResampleBuffers.allocate(n_rows, n_cap, n_cap, device)
    out = wp.zeros((n_rows, m), dtype=int, device=device)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    lu = wp.array(log_u, dtype=float, device=device)
    counts = np.zeros(n_cap)
    for _ in range(n_iter):
        R.sample_senders(lu, seed, buf, out, device)
        wp.launch(advance_seed, dim=1, inputs=[seed], device=device)
        counts += np.stack([np.bincount(r, minlength=n_cap) for r in out.numpy()]).sum(axis=0)
    assert_systematic_counts(counts, n_rows * n_iter, log_u[0], m)


def test_diffusion_noise(device, rng):
    """Diffusion keeps unit quaternions; the part's centre moves with std sigma_pos * noise_scale and the
    rotation noise has std sigma_rot * noise_scale (10%), about the centre: a part whose frame lies 0.3 m
    from its centre (the first) moves its centre no more than one whose frame is at it (the second)."""
    n_parts, n_cap, n_keep = 2, 6000, 5000
    sigma_pos, sigma_rot, scale = 0.02, 0.15, 0.5
    poses0 = random_poses(rng, n_parts, n_cap)
    poses = wp.array(poses0, dtype=wp.transform, device=device)
    seed = wp.array([17], dtype=int, device=device)
    noise_scale = wp.array([scale], dtype=float, device=device)
    centres = np.array([[0.3, -0.1, 0.2], [0.0, 0.0, 0.0]])
    centre = wp.array(centres.astype(np.float32), dtype=wp.vec3, device=device)
    R.diffuse(poses, seed, noise_scale, centre, sigma_pos, sigma_rot, n_keep, device)
    out = poses.numpy().astype(np.float64)
    np.testing.assert_array_equal(out[:, n_keep:], poses0[:, n_keep:])
    np.testing.assert_allclose(np.linalg.norm(out[..., 3:], axis=-1), 1.0, atol=1e-5)
    r0 = Rotation.from_quat(poses0[:, :n_keep, 3:].reshape(-1, 4).astype(np.float64))
    r1 = Rotation.from_quat(out[:, :n_keep, 3:].reshape(-1, 4))
    c = np.repeat(centres, n_keep, axis=0)
    posed0 = poses0[:, :n_keep, :3].reshape(-1, 3) + r0.apply(c)
    dp = out[:, :n_keep, :3].reshape(-1, 3) + r1.apply(c) - posed0  # the centre's move
    dr = (r0.inv() * r1).as_rotvec()  # right-multiplied noise: the part-frame axis-angle
    np.testing.assert_allclose(dp.std(axis=0), sigma_pos * scale, rtol=0.1)
    np.testing.assert_allclose(dr.std(axis=0), sigma_rot * scale, rtol=0.1)
    np.testing.assert_allclose(dp.mean(axis=0), 0.0, atol=0.1 * sigma_pos * scale)
    np.testing.assert_allclose(dr.mean(axis=0), 0.0, atol=0.1 * sigma_rot * scale)


def test_anneal(device):
    """The annealing kernel multiplies the scale by the factor down to its floor."""
    noise_scale = wp.array([1.0], dtype=float, device=device)
    got = []
    for _ in range(80):
        R.anneal(noise_scale, 0.97, 0.1, device)
        got.append(noise_scale.numpy()[0])
    want = np.maximum(0.97 ** np.arange(1, 81), 0.1)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got[-1] == np.float32(0.1)


def test_same_seed_same_draws(device, rng):
    """The same seed value reproduces resampling and diffusion; advance_seed changes them."""
    n_parts, n_cap, n_keep = 3, 120, 80
    log_w = rng.normal(size=(n_parts, n_cap)).astype(np.float32)
    poses0 = random_poses(rng, n_parts, n_cap)

    def run(seed: wp.array):
        buf = R.ResampleBuffers.allocate(n_parts, n_cap, n_keep, device)
        poses_out = wp.zeros((n_parts, n_cap), dtype=wp.transform, device=device)
        poses = wp.array(poses0, dtype=wp.transform, device=device)
        R.resample(poses, wp.array(log_w, dtype=float, device=device), seed, buf, poses_out, device)
        centre = wp.zeros(n_parts, dtype=wp.vec3, device=device)
        R.diffuse(
            poses_out, seed, wp.array([1.0], dtype=float, device=device), centre, 0.01, 0.1, n_keep, device
        )
        return buf.idx.numpy(), poses_out.numpy()

    a = run(wp.array([42], dtype=int, device=device))
    b = run(wp.array([42], dtype=int, device=device))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    seed = wp.array([42], dtype=int, device=device)
    wp.launch(advance_seed, dim=1, inputs=[seed], device=device)
    c = run(seed)
    assert not np.array_equal(a[0], c[0])
    assert not np.allclose(a[1][:, :n_keep], c[1][:, :n_keep])


def test_buffers_reject_bad_sizes():
    """ResampleBuffers.allocate refuses N > n_cap."""
    with pytest.raises(ValueError, match="n_keep"):
        R.ResampleBuffers.allocate(2, 10, 11, "cpu")


def test_flip_turns_by_pi_about_part_axis_in_place(device, rng):
    """A mirror move turns a particle by pi about a part axis, keeps its centre, at the rate flip_prob."""
    n_parts, n = 2, 4000
    pq = np.concatenate(
        [
            rng.normal(size=(n_parts, n, 3)),
            Rotation.random(n_parts * n, random_state=1).as_quat().reshape(n_parts, n, 4),
        ],
        axis=-1,
    ).astype(np.float32)
    centers = rng.normal(scale=0.05, size=(n_parts, 3)).astype(np.float32)
    poses = wp.array(pq, dtype=wp.transform, device=device)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    c_dev = wp.array(centers, dtype=wp.vec3, device=device)
    R.flip(poses, seed, c_dev, 0.1, n, device)
    out = poses.numpy().astype(np.float64)
    r0 = Rotation.from_quat(pq[..., 3:].reshape(-1, 4).astype(np.float64))
    r1 = Rotation.from_quat(out[..., 3:].reshape(-1, 4))
    rel = (r0.inv() * r1).as_rotvec().reshape(n_parts, n, 3)
    angle = np.linalg.norm(rel, axis=-1)
    flipped = angle > 1e-3
    assert abs(flipped.mean() - 0.1) < 0.02
    np.testing.assert_allclose(angle[flipped], np.pi, atol=1e-3)
    # the rotation axis is a part-frame axis
    axes = np.abs(rel[flipped]) / angle[flipped][:, None]
    np.testing.assert_allclose(np.sort(axes, axis=1)[:, -1], 1.0, atol=1e-3)
    # each of x, y, z a third of the time: Binomial(n_flipped, 1/3), 6-sigma bound
    counts = np.bincount(axes.argmax(axis=1), minlength=3)
    assert np.all(np.abs(counts - flipped.sum() / 3) < 6 * np.sqrt(flipped.sum() * 2 / 9)), counts
    # the bounding-sphere centre stays where it was; unflipped particles are untouched
    c = np.broadcast_to(centers[:, None, :], (n_parts, n, 3)).reshape(-1, 3)
    before = r0.apply(c) + pq[..., :3].reshape(-1, 3)
    after = r1.apply(c) + out[..., :3].reshape(-1, 3)
    np.testing.assert_allclose(after, before, atol=1e-5)
    np.testing.assert_array_equal(out[~flipped], pq[~flipped].astype(np.float64))


def test_flip_axes_uniform(device, rng):
    """At flip_prob 1 every particle turns by pi about the part x, y or z axis, each a third of the time."""
    n_parts, n = 2, 4000
    pq = np.concatenate(
        [
            rng.normal(size=(n_parts, n, 3)),
            Rotation.random(n_parts * n, random_state=rng.integers(2**31)).as_quat().reshape(n_parts, n, 4),
        ],
        axis=-1,
    ).astype(np.float32)
    poses = wp.array(pq, dtype=wp.transform, device=device)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    centers = wp.zeros(n_parts, dtype=wp.vec3, device=device)
    R.flip(poses, seed, centers, 1.0, n, device)
    r0 = Rotation.from_quat(pq[..., 3:].reshape(-1, 4).astype(np.float64))
    r1 = Rotation.from_quat(poses.numpy()[..., 3:].reshape(-1, 4).astype(np.float64))
    rel = (r0.inv() * r1).as_rotvec()
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), np.pi, atol=1e-3)
    np.testing.assert_allclose(np.abs(rel).max(axis=1), np.pi, atol=1e-3)
    counts = np.bincount(np.abs(rel).argmax(axis=1), minlength=3)
    # Binomial(n_total, 1/3) per axis: a 6-sigma bound (fails by chance with probability ~1e-8).
    n_total = n_parts * n
    sd = np.sqrt(n_total * (1 / 3) * (2 / 3))
    assert np.all(np.abs(counts - n_total / 3) < 6 * sd), counts


@wp.kernel
def _systematic_of(cdf: wp.array2d(dtype=float), n_draws: int, u0: float, out: wp.array(dtype=int)):
    i = wp.tid()
    out[i] = res_k.systematic_index(cdf, 0, i, n_draws, u0)


def test_systematic_draw_on_a_cdf_value_skips_zero_weights(device):
    """Offset 0 puts the draws exactly on cdf values: weights (0, 0, 1, 0, 1) give particles 2 and 4, never
    a zero-weight one (the half-open intervals [cdf[k-1], cdf[k]); a random offset never lands there)."""
    cdf = wp.array(np.array([[0.0, 0.0, 1.0, 1.0, 2.0]], dtype=np.float32), dtype=float, device=device)
    out = wp.zeros(2, dtype=int, device=device)
    wp.launch(_systematic_of, dim=2, inputs=[cdf, 2, 0.0], outputs=[out], device=device)
    assert out.numpy().tolist() == [2, 4]


def test_row_max_in_the_last_slot_of_a_chunk(device):
    """A row's only maximum in the last slot of a scan chunk (63, 127) or of the row is found, and the cdf
    normalised by it (random rows put their maximum there in about one seed of four)."""
    n_parts, n_cap = 3, 200
    log_w = np.zeros((n_parts, n_cap), dtype=np.float32)
    log_w[0, 63] = log_w[1, 127] = log_w[2, n_cap - 1] = 5.0
    buf = R.ResampleBuffers.allocate(n_parts, n_cap, 10, device)
    R.normalize_weights(wp.array(log_w, dtype=float, device=device), buf, device)
    assert buf.best_idx.numpy().tolist() == [63, 127, n_cap - 1]
    np.testing.assert_array_equal(buf.best_logw.numpy(), 5.0)
    np.testing.assert_allclose(buf.cdf.numpy()[:, -1], 1.0 + (n_cap - 1) * np.exp(-5.0), rtol=1e-5)


def test_pixel_cdf_weighs_heat_strictly_above_the_threshold():
    """Pixels at heat exactly the threshold get no proposal weight: the cdf steps only at the one above."""
    heat = np.zeros((1, 4, 4), dtype=np.float32)
    heat[0, 0, :2] = 0.5
    heat[0, 1, 1] = 0.75
    cdf, ok = R.build_pixel_cdf(heat, np.ones((4, 4), np.float32), 0.5)
    assert ok[0]
    np.testing.assert_array_equal(np.flatnonzero(np.diff(np.concatenate([[0.0], cdf[0]]))), [5])
