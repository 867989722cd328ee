"""Tests of the object flips (kernels/object_flip.py through wbp/object_flip.py and the solver)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
import warp as wp
from scipy.spatial.transform import Rotation
from test_solver import CONFIG, make_frame

from wbp import metrics
from wbp.geometry import matrix_to_pq, pq_to_matrix
from wbp.kernels import object_flip as flip_k
from wbp.localize import format_profile
from wbp.model import Joint, ObjectModel, Part, axis_angle_matrix
from wbp.object_flip import ObjectFlipBuffers, n_candidates, n_top, n_turns, roll_axes_of, roll_symmetry
from wbp.render import build_warp_mesh
from wbp.solver import STAGES, Solver
from wbp.synth import tool_model
from wbp.types import Config, JointType


def random_pq(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random poses (position, xyzw quaternion) of the given leading shape, float32."""
    n = int(np.prod(shape))
    quat = Rotation.random(n, random_state=int(rng.integers(2**31))).as_quat()
    return (
        np.concatenate([rng.normal(scale=0.3, size=(n, 3)), quat], axis=1)
        .reshape(*shape, 7)
        .astype(np.float32)
    )


def reference_turns(
    best: np.ndarray, centers: np.ndarray, start: int, count: int, roll: float = 0.0
) -> list[np.ndarray]:
    """Float64 reference of the candidate motions 1.. of one object (module docstring's order), as 4x4."""
    X = pq_to_matrix(best.astype(np.float64))
    world_c = [X[start + i, :3, :3] @ centers[start + i] + X[start + i, :3, 3] for i in range(count)]
    pivots = [(X[start + i, :3, :3], world_c[i]) for i in range(count)]
    pivots += [(X[start + i, :3, :3], X[start + i, :3, 3]) for i in range(count)]
    pivots += [(X[start, :3, :3], np.mean(world_c, axis=0))]
    out = []
    for axes, c in pivots:
        for k in range(3):
            a = axes[:, k]
            R = 2.0 * np.outer(a, a) - np.eye(3)  # rotation by pi about the unit axis a
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, c - R @ c
            out.append(T)
    if roll > 0:  # +-roll about the root part's axes through the object centre
        axes, c = pivots[-1]
        for angle in (roll, -roll):
            for k in range(3):
                R = Rotation.from_rotvec(axes[:, k] * angle).as_matrix()
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, c - R @ c
                out.append(T)
    return out


def layout(counts: list[int]) -> np.ndarray:
    return np.repeat(np.arange(len(counts)), counts).astype(np.int32)


def assert_same_pose(a: np.ndarray, b: np.ndarray, atol: float = 1e-4) -> None:
    """Pose arrays (..., 4, 4) agree (rotation and translation)."""
    np.testing.assert_allclose(a, b, atol=atol)


def part_inputs(buf, best, centers, device) -> list:
    """The first inputs of the per-part candidate kernels: estimates, centres and the object layout."""
    return [
        wp.array(best, dtype=wp.transform, device=device),
        wp.array(centers, dtype=wp.vec3, device=device),
        buf.part_object,
        buf.object_start,
        buf.object_count,
    ]


def launch_exact(buf, best, centers, device, roll=0.0):
    """Run flip_exact; returns the exact-turn poses as (n_parts, 1 + T, 4, 4) float64."""
    wp.launch(
        flip_k.flip_exact,
        dim=buf.exact_pose.shape,
        inputs=[*part_inputs(buf, best, centers, device), buf.roll_axes, roll],
        outputs=[buf.exact_pose],
        device=device,
    )
    return pq_to_matrix(buf.exact_pose.numpy().astype(np.float64))


def launch_top(buf, lu_exact, device, roll=0.0):
    """Run flip_top on the exact turns' log unaries; returns the top turns (n_objects, K)."""
    wp.launch(
        flip_k.flip_top,
        dim=buf.top_turn.shape[0],
        inputs=[
            wp.array(lu_exact, dtype=float, device=device),
            buf.object_start,
            buf.object_count,
            buf.roll_axes,
            roll,
        ],
        outputs=[buf.top_turn],
        device=device,
    )
    return buf.top_turn.numpy()


def launch_jitter(buf, best, centers, jitter, seed, device, roll=0.0, sigma_pos=0.01, sigma_rot=0.15):
    """Run flip_jitter on ``buf.top_turn``; the jittered poses: (n_parts, (K + 1) (jitter - 1), 4, 4)."""
    wp.launch(
        flip_k.flip_jitter,
        dim=buf.jit_pose.shape,
        inputs=[
            *part_inputs(buf, best, centers, device),
            buf.top_turn,
            jitter,
            roll,
            seed,
            sigma_pos,
            sigma_rot,
        ],
        outputs=[buf.jit_pose],
        device=device,
    )
    return pq_to_matrix(buf.jit_pose.numpy().astype(np.float64))


def choice_outputs(buf) -> list:
    """The outputs of the choosing kernels: each track's best candidate and score, and the base."""
    return [buf.turn_arg, buf.turn_score, buf.stay_arg, buf.stay_score, buf.flip_base]


def launch_tracks(buf, best, centers, margin, settle, jitter, roll, seed, device):
    """Run flip_tracks on the choice in ``buf``: the two tracks' motions and the decision land in ``buf``."""
    wp.launch(
        flip_k.flip_tracks,
        dim=buf.flip.shape[0],
        inputs=[
            *choice_outputs(buf),
            wp.array(best, dtype=wp.transform, device=device),
            wp.array(centers, dtype=wp.vec3, device=device),
            buf.object_start,
            buf.object_count,
            float(margin),
            int(settle),
            jitter,
            float(roll),
            seed,
            0.01,
            0.15,
        ],
        outputs=[buf.turn, buf.stay, buf.flip, buf.flip_on, buf.flip_gain],
        device=device,
    )


def launch_choose(buf, lu_exact, lu_jit, best, centers, margin, settle, jitter, roll, seed, device):
    """Run flip_choose on the log unaries of the exact turns and of the jittered copies (``buf.top_turn``'s),
    then flip_tracks; results land in ``buf``."""
    wp.launch(
        flip_k.flip_choose,
        dim=buf.flip.shape[0],
        inputs=[
            wp.array(lu_exact, dtype=float, device=device),
            wp.array(lu_jit, dtype=float, device=device),
            buf.top_turn,
            buf.object_start,
            buf.object_count,
            buf.roll_axes,
            jitter,
            float(roll),
        ],
        outputs=choice_outputs(buf),
        device=device,
    )
    launch_tracks(buf, best, centers, margin, settle, jitter, roll, seed, device)


def is_left_out(t: int, count: int, axes: int) -> bool:
    """Whether turn t (0 the identity) of an object of count parts is a roll turn about an axis not in the
    bits ``axes``."""
    k = (t - 1) % 3
    return t > 3 * (2 * count + 1) and not (axes >> k) & 1


def assert_unscored(poses: np.ndarray) -> None:
    """Candidate poses (..., 4, 4) are the unscored pose: identity rotation, 1 km behind the camera."""
    want = np.eye(4)
    want[2, 3] = flip_k.UNSCORED_Z
    for X in poses.reshape(-1, 4, 4):
        assert_same_pose(X, want)


def object_motions(poses: np.ndarray, Xb: np.ndarray, start: int, count: int, column: int) -> np.ndarray:
    """The rigid motion of column ``column`` of one object's candidate poses (n_parts, C, 4, 4), checked to
    be one motion for all of its parts."""
    motions = [poses[p, column] @ np.linalg.inv(Xb[p]) for p in range(start, start + count)]
    for M in motions[1:]:
        assert_same_pose(M, motions[0])
    return motions[0]


def rotation_angle(M: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(M[:3, :3]).as_rotvec()))


@pytest.mark.parametrize(("roll", "roll_axes"), [(0.0, None), (0.5, None), (0.5, [5, 2, 6])])
def test_exact_turns_match_reference(device, rng, roll, roll_axes):
    """Exact-turn column t holds, per part, reference turn t (with roll > 0 the roll turns too) applied to
    the estimate, one rigid motion for all parts of an object (joints stay as they were); column 0 holds
    the estimate; the columns past an object's own turns and a roll turn about an axis left out of its
    ``roll_axes`` hold the unscored pose (behind the camera)."""
    counts = [2, 4, 1]
    part_object = layout(counts)
    P = part_object.size
    best = random_pq(rng, (P,))
    centers = rng.normal(scale=0.05, size=(P, 3)).astype(np.float32)
    buf = ObjectFlipBuffers.allocate(part_object, device, 4, roll=roll, roll_axes=roll_axes)
    axes = [7] * len(counts) if roll_axes is None else roll_axes
    got = launch_exact(buf, best, centers, device, roll)
    assert got.shape[1] == 1 + n_turns(max(counts), roll)
    Xb = pq_to_matrix(best.astype(np.float64))
    start, n_left_out = 0, 0
    for o, count in enumerate(counts):
        turns = [np.eye(4)] + reference_turns(best, centers, start, count, roll)
        assert len(turns) == 1 + n_turns(count, roll)
        for t in range(got.shape[1]):
            if t >= len(turns) or is_left_out(t, count, axes[o]):
                n_left_out += t < len(turns)
                assert_unscored(got[start : start + count, t])
            else:
                assert_same_pose(object_motions(got, Xb, start, count, t), turns[t])
        start += count
    # each left-out axis takes its +roll and -roll turn
    assert n_left_out == 2 * sum(3 - bin(a).count("1") for a in axes) * (roll > 0)


@pytest.mark.parametrize(
    ("top", "roll", "roll_axes"), [(4, 0.0, None), (3, 0.5, [6, 6]), (9, 0.0, None), (0, 0.5, [3, 7])]
)
def test_top_turns_match_reference(device, rng, top, roll, roll_axes):
    """Each object's top slots hold its used turns (t >= 1, left-out rolls never) of highest summed exact
    log unary (float64 reference), best first, the lower turn first on ties; an object with no more used
    turns than slots (every object for top 0) holds all of them in turn order; -1 past its used turns."""
    counts = [1, 3]
    part_object = layout(counts)
    P = part_object.size
    buf = ObjectFlipBuffers.allocate(part_object, device, 3, roll=roll, roll_axes=roll_axes, top=top)
    T = n_turns(max(counts), roll)
    K = n_top(T, top)
    assert buf.top_turn.shape == (len(counts), K) and K == (T if top == 0 else min(top, T))
    lu = rng.normal(size=(P, 1 + T)).astype(np.float32)
    lu[:, 0] += 100.0  # the estimate is not a turn
    lu[1:4, 2] = lu[1:4, 5] = 7.0  # a tie in object 1: turn 2 before turn 5
    if roll > 0:  # object 1's +roll turn about axis 0 scores best: left out with bits 6, first with 7
        lu[1:4, 1 + 3 * (2 * 3 + 1)] += 50.0
    got = launch_top(buf, lu, device, roll)
    start = 0
    for o, count in enumerate(counts):
        axes = 7 if roll_axes is None else roll_axes[o]
        rows = lu[start : start + count].astype(np.float64).sum(axis=0)
        used = [t for t in range(1, 1 + n_turns(count, roll)) if not is_left_out(t, count, axes)]
        want = used if len(used) <= K else sorted(used, key=lambda t: (-rows[t], t))[:K]
        assert got[o].tolist() == want + [-1] * (K - len(want))
        start += count
    if top == 4:
        assert got[1, :2].tolist() == [2, 5]
    # every turn jittered (top 0): every copy of every turn, jitter (1 + T) candidates (272 for the clamp)
    assert n_candidates(4, 8, 0.5, 0) == 8 * (1 + n_turns(4, 0.5)) == 272


@pytest.mark.parametrize(("jitter", "roll"), [(2, 0.0), (4, 0.5)])
def test_jittered_copies_match_reference(device, rng, jitter, roll):
    """Jittered column c is copy c % (jitter - 1) + 1 of the estimate (slot 0) or of the object's slot-th top
    turn: that turn's reference motion followed by one small rigid motion (0 < angle < 1 rad) shared by all
    parts, a different one per copy; an empty slot (-1) holds the unscored pose."""
    counts = [2, 3]
    part_object = layout(counts)
    P = part_object.size
    best = random_pq(rng, (P,))
    centers = rng.normal(scale=0.05, size=(P, 3)).astype(np.float32)
    top = 3
    buf = ObjectFlipBuffers.allocate(part_object, device, jitter, roll=roll, top=top)
    tops = np.array([[4, 1, -1], [n_turns(3, roll), 9, 2]], np.int32)
    buf.top_turn.assign(tops)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    got = launch_jitter(buf, best, centers, jitter, seed, device, roll)
    assert got.shape[1] == (top + 1) * (jitter - 1)
    assert (
        buf.n_candidates
        == n_candidates(max(counts), jitter, roll, top)
        == 1 + n_turns(3, roll) + got.shape[1]
    )
    Xb = pq_to_matrix(best.astype(np.float64))
    start = 0
    for o, count in enumerate(counts):
        turns = [np.eye(4)] + reference_turns(best, centers, start, count, roll)
        seen = []
        for c in range(got.shape[1]):
            slot = c // (jitter - 1)
            t = 0 if slot == 0 else int(tops[o, slot - 1])
            if t < 0:
                assert_unscored(got[start : start + count, c])
                continue
            M = object_motions(got, Xb, start, count, c)
            assert 1e-4 < rotation_angle(M @ np.linalg.inv(turns[t])) < 1.0
            assert all(np.abs(M - S).max() > 1e-4 for S in seen)
            seen.append(M)
        start += count


@pytest.mark.parametrize("settle", [False, True])
def test_choose_and_apply_match_reference(device, rng, settle):
    """Each object compares its best turn (highest summed log unary over its exact turns and the jittered
    copies of its top turns) with its best stay (the estimate and its copies): the turn is taken when it
    wins by more than the margin, else with settle the stay when it beats the estimate; the motion taken
    (rebuilt from the candidate index) is the winning column's, and it moves the first n_keep particles of
    all of the object's parts (and their estimates) and nothing else."""
    counts = [2, 3, 2, 1, 2]
    jitter, top = 3, 2
    part_object = layout(counts)
    P, n_keep, n_cap = part_object.size, 50, 60
    best = random_pq(rng, (P,))
    centers = rng.normal(scale=0.05, size=(P, 3)).astype(np.float32)
    buf = ObjectFlipBuffers.allocate(part_object, device, jitter, top=top)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    exact = launch_exact(buf, best, centers, device)
    lu_e = rng.normal(scale=0.1, size=(P, exact.shape[1])).astype(np.float32)
    lu_e[0:2, 4] += 1.0  # object 0's top turns 4 and 7
    lu_e[0:2, 7] += 0.5  # apart by 1.0 in the sum, 5 noise standard deviations
    tops = launch_top(buf, lu_e, device)
    assert tops[0].tolist() == [4, 7]
    jit = launch_jitter(buf, best, centers, jitter, seed, device)
    lu_j = rng.normal(scale=0.1, size=(P, jit.shape[1])).astype(np.float32)
    # object 0: a jittered copy of its second top turn wins; object 1: the exact estimate beats every other
    # candidate; object 2: an exact turn that wins by less than the margin; object 3: a jittered stay wins;
    # object 4: an exact turn wins by far
    lu_j[0:2, 2 * (jitter - 1) + 1] += 10.0
    lu_e[2:5, 0] += 10.0
    lu_e[5:7, :] = lu_j[5:7, :] = 0.0
    lu_e[5:7, 1] = 0.1
    lu_j[7, 1] += 10.0
    lu_e[8:10, 9] += 10.0
    tops = launch_top(buf, lu_e, device)
    margin = 0.5
    launch_choose(buf, lu_e, lu_j, best, centers, margin, settle, jitter, 0.0, seed, device)
    particles = random_pq(rng, (P, n_cap))
    poses = wp.array(particles, dtype=wp.transform, device=device)
    best_dev = wp.array(best, dtype=wp.transform, device=device)
    wp.launch(
        flip_k.flip_apply,
        dim=(P, n_keep),
        inputs=[buf.part_object, buf.flip, buf.flip_on],
        outputs=[poses, best_dev],
        device=device,
    )
    on, gain = buf.flip_on.numpy(), buf.flip_gain.numpy()
    X = pq_to_matrix(particles.astype(np.float64))
    Xb = pq_to_matrix(best.astype(np.float64))
    got = pq_to_matrix(poses.numpy().astype(np.float64))
    got_best = pq_to_matrix(best_dev.numpy().astype(np.float64))
    start = 0
    for o, count in enumerate(counts):
        rows_e = lu_e[start : start + count].astype(np.float64).sum(axis=0)
        rows_j = lu_j[start : start + count].astype(np.float64).sum(axis=0)
        # candidates as (score, motion): exact columns first, then jittered, the first on ties
        stay = [(rows_e[0], np.eye(4))]
        turns = [
            (rows_e[t], object_motions(exact, Xb, start, count, t)) for t in range(1, 1 + n_turns(count))
        ]
        for c in range(jit.shape[1]):
            slot = c // (jitter - 1)
            if slot > 0 and tops[o, slot - 1] < 0:
                continue
            (turns if slot else stay).append((rows_j[c], object_motions(jit, Xb, start, count, c)))
        s_stay, M_stay = stay[int(np.argmax([v for v, _ in stay]))]
        s_turn, M_turn = turns[int(np.argmax([v for v, _ in turns]))]
        np.testing.assert_allclose(buf.flip_base.numpy()[o], rows_e[0], atol=1e-4)
        np.testing.assert_allclose(buf.stay_score.numpy()[o], s_stay, atol=1e-4)
        np.testing.assert_allclose(buf.turn_score.numpy()[o], s_turn, atol=1e-4)
        np.testing.assert_allclose(gain[o], s_turn - s_stay, atol=1e-4)
        assert_same_pose(pq_to_matrix(buf.turn.numpy()[o].astype(np.float64)), M_turn)
        assert_same_pose(pq_to_matrix(buf.stay.numpy()[o].astype(np.float64)), M_stay)
        if s_turn - s_stay > margin:
            want, T = 1, M_turn
        elif settle and s_stay > rows_e[0]:
            want, T = 2, M_stay
        else:
            want, T = 0, np.eye(4)
        assert on[o] == want
        for p in range(start, start + count):
            assert_same_pose(got[p, :n_keep], np.einsum("ij,njk->nik", T, X[p, :n_keep]))
            assert_same_pose(got[p, n_keep:], X[p, n_keep:])
            assert_same_pose(got_best[p], T @ Xb[p])  # the estimate moves with its particles
        start += count
    assert on.tolist() == [1, 0, 0, 2 if settle else 0, 1]


def test_choose_skips_left_out_roll_turns(device, rng):
    """A roll turn about an axis left out of an object's ``roll_axes`` is never chosen, however well it
    scores, neither exact nor as a top turn's copy; the same turn about an axis kept is chosen."""
    counts = [2, 2]
    jitter, roll = 2, 0.5
    part_object = layout(counts)
    P = part_object.size
    best = random_pq(rng, (P,))
    centers = rng.normal(scale=0.05, size=(P, 3)).astype(np.float32)
    axes = [6, 7]  # object 0 leaves out axis 0
    buf = ObjectFlipBuffers.allocate(part_object, device, jitter, roll=roll, roll_axes=axes, top=4)
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    exact = launch_exact(buf, best, centers, device, roll)
    lu_e = rng.normal(scale=0.1, size=(P, exact.shape[1])).astype(np.float32)
    t_roll = 1 + 3 * (2 * 2 + 1)  # the +roll turn about axis 0
    lu_e[:, t_roll] += 10.0
    tops = launch_top(buf, lu_e, device, roll)
    assert t_roll not in tops[0] and tops[1, 0] == t_roll
    jit = launch_jitter(buf, best, centers, jitter, seed, device, roll)
    lu_j = rng.normal(scale=0.1, size=(P, jit.shape[1])).astype(np.float32)
    launch_choose(buf, lu_e, lu_j, best, centers, 0.0, False, jitter, roll, seed, device)
    Xb = pq_to_matrix(best.astype(np.float64))
    got_turn = pq_to_matrix(buf.turn.numpy().astype(np.float64))
    assert_unscored(exact[0:2, t_roll])  # left out: no candidate there
    assert_same_pose(got_turn[1], object_motions(exact, Xb, 2, 2, t_roll))
    # object 0: the best of the candidates used (float64), the left-out roll's +20 never among them
    rows_e, rows_j = (lu[0:2].astype(np.float64).sum(axis=0) for lu in (lu_e, lu_j))
    turns = [
        (rows_e[t], object_motions(exact, Xb, 0, 2, t))
        for t in range(1, 1 + n_turns(2, roll))
        if not is_left_out(t, 2, axes[0])
    ]
    for c in range(jitter - 1, jit.shape[1]):  # the copies of the top turns (slot 0 is the stay's)
        if tops[0, c // (jitter - 1) - 1] >= 0:
            turns.append((rows_j[c], object_motions(jit, Xb, 0, 2, c)))
    score, motion = max(turns, key=lambda x: x[0])
    assert score < 10.0
    np.testing.assert_allclose(buf.turn_score.numpy()[0], score, atol=1e-4)
    assert_same_pose(got_turn[0], motion)


def turn_candidates(lu_e, lu_j, tops, start, count, jitter, roll, axes) -> list[tuple[int, float, str, int]]:
    """The turn candidates of one object in the order the choosing kernels read them, as (j, summed score
    (float64), array "exact" | "jit", column): the exact turns used, then the copies of its top turns."""
    rows_e = lu_e[start : start + count].astype(np.float64).sum(axis=0)
    rows_j = lu_j[start : start + count].astype(np.float64).sum(axis=0)
    out = [
        (t * jitter, rows_e[t], "exact", t)
        for t in range(1, 1 + n_turns(count, roll))
        if not is_left_out(t, count, axes)
    ]
    for c in range(lu_j.shape[1]):
        slot = c // (jitter - 1)
        if slot > 0 and tops[slot - 1] >= 0:
            out.append((int(tops[slot - 1]) * jitter + c % (jitter - 1) + 1, rows_j[c], "jit", c))
    return out


def rescore_setup(device, rng, top, rescore, roll=0.5, axes=(6, 7, 7)):
    """Buffers, estimates, first-look scores and poses of three objects (1, 3 and 2 parts) with a tie."""
    counts = [1, 3, 2]
    jitter = 3
    part_object = layout(counts)
    P = part_object.size
    best = random_pq(rng, (P,))
    centers = rng.normal(scale=0.05, size=(P, 3)).astype(np.float32)
    buf = ObjectFlipBuffers.allocate(
        part_object, device, jitter, roll=roll, roll_axes=list(axes), top=top, rescore=rescore
    )
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    exact = launch_exact(buf, best, centers, device, roll)
    lu_e = rng.normal(size=(P, exact.shape[1])).astype(np.float32)
    lu_e[1:4, 2] = lu_e[1:4, 5] = 9.0  # a tie in object 1: exact turn 2 before exact turn 5
    tops = launch_top(buf, lu_e, device, roll)
    jit = launch_jitter(buf, best, centers, jitter, seed, device, roll)
    lu_j = rng.normal(size=(P, jit.shape[1])).astype(np.float32)
    return counts, jitter, roll, list(axes), buf, best, centers, seed, exact, jit, lu_e, lu_j, tops


def launch_rescore_pick(buf, lu_e, lu_j, jitter, roll, device):
    wp.launch(
        flip_k.flip_rescore_pick,
        dim=buf.rescore_turn.shape[0],
        inputs=[
            wp.array(lu_e, dtype=float, device=device),
            wp.array(lu_j, dtype=float, device=device),
            buf.top_turn,
            buf.object_start,
            buf.object_count,
            buf.roll_axes,
            jitter,
            roll,
        ],
        outputs=[buf.rescore_turn],
        device=device,
    )
    return buf.rescore_turn.numpy()


@pytest.mark.parametrize(("top", "rescore"), [(0, 5), (4, 3), (2, 40)])
def test_rescore_pick_matches_reference(device, rng, top, rescore):
    """Each object's rescore slots hold the candidate indices of its turn candidates (exact turns used,
    copies of its top turns; never a copy of the estimate nor a left-out roll) of highest summed first-look
    log unary (float64 reference), best first, the one read first on ties; -1 past its candidates."""
    counts, jitter, roll, axes, buf, _, _, _, _, _, lu_e, lu_j, tops = rescore_setup(
        device, rng, top, rescore
    )
    got = launch_rescore_pick(buf, lu_e, lu_j, jitter, roll, device)
    assert got.shape == (len(counts), rescore)
    start = 0
    for o, count in enumerate(counts):
        cands = turn_candidates(lu_e, lu_j, tops[o], start, count, jitter, roll, axes[o])
        order = sorted(range(len(cands)), key=lambda i: (-cands[i][1], i))[:rescore]
        want = [cands[i][0] for i in order]
        assert got[o].tolist() == want + [-1] * (rescore - len(want))
        if o == 1:  # the tie: exact turn 2 first
            assert got[o, :2].tolist() == [2 * jitter, 5 * jitter]
        start += count


def test_rescore_poses_are_the_first_looks(device, rng):
    """Rescored column c holds, for every part, the pose its candidate had on the first look: the estimate
    (c = 0), the estimate's copies (jittered slot 0), then the picked turn candidates' exact or jittered
    columns; an empty pick holds the unscored pose."""
    counts, jitter, roll, _, buf, best, centers, seed, exact, jit, lu_e, lu_j, tops = rescore_setup(
        device, rng, 0, 40
    )
    picks = launch_rescore_pick(buf, lu_e, lu_j, jitter, roll, device)
    assert (picks[0] < 0).any()  # the one-part object has fewer than 40 turn candidates
    wp.launch(
        flip_k.flip_rescore_pose,
        dim=buf.rescore_pose.shape,
        inputs=[
            *part_inputs(buf, best, centers, device),
            buf.rescore_turn,
            jitter,
            roll,
            seed,
            0.01,
            0.15,
        ],
        outputs=[buf.rescore_pose],
        device=device,
    )
    got = pq_to_matrix(buf.rescore_pose.numpy().astype(np.float64))
    start = 0
    for o, count in enumerate(counts):
        rows = slice(start, start + count)
        first = {0: exact[rows, 0]} | {j: jit[rows, j - 1] for j in range(1, jitter)}
        for t in range(1, exact.shape[1]):
            first[t * jitter] = exact[rows, t]
        for c in range(jit.shape[1]):
            slot = c // (jitter - 1)
            if slot > 0 and tops[o, slot - 1] >= 0:
                first[int(tops[o, slot - 1]) * jitter + c % (jitter - 1) + 1] = jit[rows, c]
        for c in range(got.shape[1]):
            j = c if c < jitter else int(picks[o, c - jitter])
            if j < 0:
                assert_unscored(got[rows, c])
            else:
                assert_same_pose(got[rows, c], first[j])
        start += count


@pytest.mark.parametrize("settle", [False, True])
def test_rescore_choose_matches_reference(device, rng, settle):
    """On the rescored scores each object compares its best picked turn candidate with its best stay (the
    estimate, column 0, is the base): the turn is taken when it wins by more than the margin, else with
    settle the stay when it beats the estimate; the motions are the winning candidates'."""
    counts, jitter, roll, _, buf, best, centers, seed, _, _, lu_e, lu_j, _ = rescore_setup(device, rng, 0, 4)
    picks = launch_rescore_pick(buf, lu_e, lu_j, jitter, roll, device)
    P = best.shape[0]
    lu_r = rng.normal(scale=0.1, size=(P, jitter + picks.shape[1])).astype(np.float32)
    lu_r[0, 0] += 10.0  # object 0: the estimate beats everything
    lu_r[1:4, jitter + 2] += 2.0  # object 1: its third pick wins by far
    lu_r[4:6, jitter - 1] += 2.0  # object 2: a copy of the estimate wins (the last)
    wp.launch(
        flip_k.flip_rescore_pose,
        dim=buf.rescore_pose.shape,
        inputs=[*part_inputs(buf, best, centers, device), buf.rescore_turn, jitter, roll, seed, 0.01, 0.15],
        outputs=[buf.rescore_pose],
        device=device,
    )
    poses = pq_to_matrix(buf.rescore_pose.numpy().astype(np.float64))
    margin = 0.5
    wp.launch(
        flip_k.flip_rescore_choose,
        dim=buf.flip.shape[0],
        inputs=[
            wp.array(lu_r, dtype=float, device=device),
            buf.rescore_turn,
            buf.object_start,
            buf.object_count,
            jitter,
        ],
        outputs=choice_outputs(buf),
        device=device,
    )
    launch_tracks(buf, best, centers, margin, settle, jitter, roll, seed, device)
    Xb = pq_to_matrix(best.astype(np.float64))
    on = buf.flip_on.numpy()
    start = 0
    for o, count in enumerate(counts):
        rows = lu_r[start : start + count].astype(np.float64).sum(axis=0)
        stay = [(rows[c], c) for c in range(jitter)]
        turns = [(rows[jitter + r], jitter + r) for r in range(picks.shape[1]) if picks[o, r] >= 0]
        s_stay, c_stay = stay[int(np.argmax([v for v, _ in stay]))]
        s_turn, c_turn = turns[int(np.argmax([v for v, _ in turns]))]
        assert buf.stay_arg.numpy()[o] == c_stay  # the stay columns are the candidates j < jitter
        assert buf.turn_arg.numpy()[o] == picks[o, c_turn - jitter]
        np.testing.assert_allclose(buf.flip_base.numpy()[o], rows[0], atol=1e-4)
        np.testing.assert_allclose(buf.stay_score.numpy()[o], s_stay, atol=1e-4)
        np.testing.assert_allclose(buf.turn_score.numpy()[o], s_turn, atol=1e-4)
        turn = pq_to_matrix(buf.turn.numpy()[o].astype(np.float64))
        assert_same_pose(turn, object_motions(poses, Xb, start, count, c_turn))
        assert_same_pose(
            pq_to_matrix(buf.stay.numpy()[o].astype(np.float64)),
            object_motions(poses, Xb, start, count, c_stay),
        )
        if s_turn - s_stay > margin:
            want = 1
        elif settle and s_stay > rows[0]:
            want = 2
        else:
            want = 0
        assert on[o] == want
        start += count
    assert on.tolist() == [0, 1, 2 if settle else 0]


def cylinder_part(name: str, length: float, radius: float, rng: np.random.Generator) -> Part:
    """A part of a cylinder along its frame's x axis, centred on the origin (64 sides)."""
    mesh = trimesh.creation.cylinder(radius=radius, height=length, sections=64)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    points, _ = trimesh.sample.sample_surface(mesh, 600, seed=int(rng.integers(1 << 30)))
    return Part(name, mesh, points, np.zeros(3), float(np.linalg.norm(mesh.extents) / 2), mesh.bounds.copy())


def test_roll_symmetry_of_known_shapes(device, rng):
    """A two-part cylinder along x (a fixed joint between its halves, turned about x) maps onto itself when
    rolled about x (ratio ~0) and not about y or z; a flat box with three different sides is symmetric about
    no axis by a roll of 0.5 rad; ``roll_axes_of`` keeps exactly the axes at or above the threshold."""
    joint = np.eye(4)
    joint[:3, :3] = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), 0.7)
    joint[:3, 3] = (0.06, 0.0, 0.0)
    rod = ObjectModel(
        name="rod",
        parts=[cylinder_part("a", 0.06, 0.012, rng), cylinder_part("b", 0.06, 0.012, rng)],
        joints=[Joint("weld", JointType.FIXED, 0, 1, joint, np.array([1.0, 0.0, 0.0]), 0.0, 0.0)],
    )
    box_mesh = trimesh.creation.box(extents=(0.08, 0.03, 0.012))
    box_points, _ = trimesh.sample.sample_surface(box_mesh, 600, seed=int(rng.integers(1 << 30)))
    box = ObjectModel(
        name="box",
        parts=[Part("box", box_mesh, box_points, np.zeros(3), 0.045, box_mesh.bounds.copy())],
        joints=[],
    )
    meshes = [build_warp_mesh(p.mesh, device) for m in (rod, box) for p in m.parts]
    rod_ratio = roll_symmetry(rod, meshes[:2], 0.5, device)
    box_ratio = roll_symmetry(box, meshes[2:], 0.5, device)
    assert rod_ratio[0] < 0.05
    assert rod_ratio[1] > 0.6 and rod_ratio[2] > 0.6
    assert box_ratio.min() > 0.6  # the turn in its plane too: the faces keep most points, not the outline
    assert roll_axes_of([rod, box], meshes, 0.5, 0.5, device).tolist() == [6, 7]
    assert roll_axes_of([rod, box], meshes, 0.0, 0.5, device).tolist() == [0, 0]
    assert roll_axes_of([rod, box], meshes, 0.5, 0.0, device).tolist() == [7, 7]


def turned_over(model, gt: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The tool turned by pi about its root part's long (x) axis through the root's bounding-sphere centre."""
    root = model.parts[model.root]
    X = gt[root.name]
    c = X[:3, :3] @ root.center + X[:3, 3]
    a = X[:3, 0]
    T = np.eye(4)
    T[:3, :3] = 2.0 * np.outer(a, a) - np.eye(3)
    T[:3, 3] = c - T[:3, :3] @ c
    return {k: T @ v for k, v in gt.items()}


def set_particles(solver: Solver, poses: dict[str, np.ndarray], names: list[str]) -> None:
    """Every particle and the estimate of each part at the given pose."""
    pq = matrix_to_pq(np.stack([poses[n] for n in names])).astype(np.float32)
    solver.poses.assign(np.repeat(pq[:, None], solver.n_cap, axis=1))
    solver.res.best_pose.assign(pq)


def test_flip_brings_turned_over_hammer_back(device):
    """A hammer whose every particle sits turned over about its handle is turned back onto the ground truth
    by one object flip (ADD 4+ cm -> < 3 mm); a hammer already at the ground truth is not turned: left
    exactly as it was without settling, moved by less than 3 mm with it."""
    model, frame, gt, _ = make_frame("hammer", seed=3, device=device)
    names = [p.name for p in model.parts]
    twin = turned_over(model, gt)
    assert metrics.object_errors(model, gt, twin)["object"]["add"] > 0.04
    for settle in (False, True):
        cfg = dataclasses.replace(CONFIG, object_flip_jitter=1, object_flip_settle=settle)
        solver = Solver([model], frame, cfg, device)
        set_particles(solver, twin, names)
        solver._object_flip()
        assert solver.flip_buffers.flip_on.numpy().tolist() == [1]
        after = pq_to_matrix(solver.poses.numpy()[:, 0].astype(np.float64))
        err = metrics.object_errors(model, gt, dict(zip(names, after, strict=True)))
        assert err["object"]["add"] < 0.003, err
        estimate = pq_to_matrix(solver.res.best_pose.numpy().astype(np.float64))
        assert_same_pose(estimate, after)  # the estimate follows its particles
        set_particles(solver, gt, names)
        solver._object_flip()
        assert solver.flip_buffers.flip_on.numpy()[0] in ((0, 2) if settle else (0,))
        after = pq_to_matrix(solver.poses.numpy()[:, 0].astype(np.float64))
        err = metrics.object_errors(model, gt, dict(zip(names, after, strict=True)))
        assert err["object"]["add"] < (0.003 if settle else 1e-5), err


def test_flips_captured_as_a_graph_replay_as_launched(device, monkeypatch):
    """The object flips' launches captured once as a graph (a CUDA graph; on the CPU Warp's recorded
    launches, one host thread) and replayed give what eager launches give: the same turn of a turned-over
    hammer, the same scores and particles; the replay reads the particles set after the capture."""
    monkeypatch.setenv("WBP_CPU_THREADS", "1")  # a capture records the launches of its own thread only
    model, frame, gt, _ = make_frame("hammer", seed=3, device=device)
    names = [p.name for p in model.parts]
    cfg = dataclasses.replace(CONFIG, object_flip_jitter=4)
    eager, replayed = (Solver([model], frame, cfg, device, use_graph=False) for _ in range(2))
    with wp.ScopedCapture(device=device) as capture:
        replayed._object_flip()
    for solver in (eager, replayed):
        set_particles(solver, turned_over(model, gt), names)
        solver.flip_buffers.turn_score.zero_()
    eager._object_flip()
    wp.capture_launch(capture.graph)
    for solver in (eager, replayed):
        assert solver.flip_buffers.flip_on.numpy().tolist() == [1]
    np.testing.assert_array_equal(
        replayed.flip_buffers.turn_score.numpy(), eager.flip_buffers.turn_score.numpy()
    )
    np.testing.assert_array_equal(replayed.poses.numpy(), eager.poses.numpy())
    after = pq_to_matrix(replayed.poses.numpy()[:, 0].astype(np.float64))
    assert metrics.object_errors(model, gt, dict(zip(names, after, strict=True)))["object"]["add"] < 0.003


@pytest.mark.parametrize("top", [0, 2])
def test_flip_with_jittered_copies_brings_the_hammer_back(device, top):
    """Through the solver with both stages (jittered copies, of every turn or of the best two, and three
    refinement rounds): the turned-over hammer is turned back (ADD 4+ cm -> < 3 mm), and the turns jittered
    are the object's used turns (every one for top 0, in order)."""
    model, frame, gt, _ = make_frame("hammer", seed=3, device=device)
    names = [p.name for p in model.parts]
    cfg = dataclasses.replace(CONFIG, object_flip_jitter=4, object_flip_top=top)
    solver = Solver([model], frame, cfg, device)
    set_particles(solver, turned_over(model, gt), names)
    solver._object_flip()
    b = solver.flip_buffers
    assert b.n_candidates == n_candidates(len(names), 4, cfg.object_flip_roll, top)
    T = n_turns(len(names), cfg.object_flip_roll)
    tops = b.top_turn.numpy()[0]
    assert len(tops) == n_top(T, top) and set(tops) <= set(range(1, T + 1))
    if top == 0:  # the hammer leaves no roll axis out: every turn, in order
        assert tops.tolist() == list(range(1, T + 1))
    assert b.flip_on.numpy().tolist() == [1]
    after = pq_to_matrix(solver.poses.numpy()[:, 0].astype(np.float64))
    err = metrics.object_errors(model, gt, dict(zip(names, after, strict=True)))
    assert err["object"]["add"] < 0.003, err


def test_unscored_columns_cast_no_rays(device):
    """Through the solver on a screwdriver (round about its long axis, so its two rolls about it are left
    out): the exact columns of the left-out rolls and the jittered columns of the empty slots hold the
    unscored pose and the unary cast no ray there (zero mask area), while every column that is scored sees
    the tool."""
    model, frame, gt, _ = make_frame("screwdriver", seed=3, device=device)
    names = [p.name for p in model.parts]
    jitter = 3
    cfg = dataclasses.replace(CONFIG, object_flip_jitter=jitter, object_flip_top=0)
    solver = Solver([model], frame, cfg, device)
    set_particles(solver, gt, names)
    solver._object_flip()
    b = solver.flip_buffers
    axes = int(b.roll_axes.numpy()[0])
    T = n_turns(len(names), cfg.object_flip_roll)
    left_out = [t for t in range(1, T + 1) if is_left_out(t, len(names), axes)]
    assert axes == 6 and len(left_out) == 2
    exact_pose = pq_to_matrix(b.exact_pose.numpy().astype(np.float64))
    area = b.exact_stats.numpy()[..., 0].sum(axis=0)  # over the parts
    for t in range(1 + T):
        if t in left_out:
            assert_unscored(exact_pose[:, t])
            assert area[t] == 0.0
        else:
            assert area[t] > 0.0, t
    tops = b.top_turn.numpy()[0]
    assert (tops < 0).sum() == len(left_out)
    jit_pose = pq_to_matrix(b.jit_pose.numpy().astype(np.float64))
    jit_area = b.jit_stats.numpy()[..., 0].sum(axis=0)
    for c in range(jit_pose.shape[1]):
        slot = c // (jitter - 1)
        if slot > 0 and tops[slot - 1] < 0:
            assert_unscored(jit_pose[:, c])
            assert jit_area[c] == 0.0
        else:
            assert jit_area[c] > 0.0, c


def test_flip_with_a_coarse_first_look_brings_the_hammer_back(device):
    """Through the solver with a coarse first look (8 rays) and the best 3 turn candidates rescored at the
    full cap: the turned-over hammer is turned back (ADD 4+ cm -> < 3 mm); the rescored columns are the
    stay track and three distinct turn candidates, and the decision's base is the estimate's full-cap
    score (the first column rescored), not its coarse one."""
    model, frame, gt, _ = make_frame("hammer", seed=3, device=device)
    names = [p.name for p in model.parts]
    cfg = dataclasses.replace(
        CONFIG, object_flip_jitter=4, object_flip_coarse_rays=8, object_flip_rescore=3, max_rays=32
    )
    solver = Solver([model], frame, cfg, device)
    set_particles(solver, turned_over(model, gt), names)
    solver._object_flip()
    b = solver.flip_buffers
    assert b.n_rescore == 3 and b.rescore_pose.shape[1] == 4 + 3
    picks = b.rescore_turn.numpy()[0]
    assert len(set(picks.tolist())) == 3 and picks.min() >= 4  # turn candidates j >= jitter
    full = b.rescore_log_unary.numpy()[:, 0].astype(np.float64).sum()
    coarse = b.exact_log_unary.numpy()[:, 0].astype(np.float64).sum()
    assert b.flip_base.numpy()[0] == pytest.approx(full, abs=1e-4) and abs(full - coarse) > 1e-4
    assert b.flip_on.numpy().tolist() == [1]
    after = pq_to_matrix(solver.poses.numpy()[:, 0].astype(np.float64))
    err = metrics.object_errors(model, gt, dict(zip(names, after, strict=True)))
    assert err["object"]["add"] < 0.003, err


def rolled(model, gt: dict[str, np.ndarray], angle: float) -> dict[str, np.ndarray]:
    """The tool turned by ``angle`` about part 0's x axis through the mean of its parts' sphere centres."""
    X = gt[model.parts[0].name]
    c = np.mean([gt[p.name][:3, :3] @ p.center + gt[p.name][:3, 3] for p in model.parts], axis=0)
    T = np.eye(4)
    T[:3, :3] = axis_angle_matrix(X[:3, 0], angle)[:3, :3]
    T[:3, 3] = c - T[:3, :3] @ c
    return {k: T @ v for k, v in gt.items()}


def test_roll_turn_brings_rolled_pliers_back(device):
    """A lineman pliers whose every particle sits rolled by 0.8 rad about its long axis (ADD ~1.9 cm) is
    rolled back onto the ground truth by one object flip with roll turns of 0.8 (ADD < 1 mm); without roll
    turns the flip cannot reach it (ADD stays over 1.5 cm)."""
    model, frame, gt, _ = make_frame("lineman_pliers_a", seed=3, device=device)
    names = [p.name for p in model.parts]
    twin = rolled(model, gt, 0.8)
    assert metrics.object_errors(model, gt, twin)["object"]["add"] > 0.015
    for roll in (0.8, 0.0):
        cfg = dataclasses.replace(
            CONFIG, object_flip_jitter=1, object_flip_settle=False, object_flip_roll=roll
        )
        solver = Solver([model], frame, cfg, device)
        set_particles(solver, twin, names)
        solver._object_flip()
        after = pq_to_matrix(solver.poses.numpy()[:, 0].astype(np.float64))
        err = metrics.object_errors(model, gt, dict(zip(names, after, strict=True)))["object"]["add"]
        if roll > 0:
            assert solver.flip_buffers.flip_on.numpy().tolist() == [1]
            assert err < 0.001, err
        else:
            assert err > 0.015, err


def test_flips_run_on_schedule_and_off_for_parts_pf(device):
    """Flips follow every object_flip_every-th iteration; with 0, or without messages, none are allocated and
    asking for them is an error."""
    model, frame, _, _ = make_frame("hammer", seed=3, device=device)
    cfg = dataclasses.replace(CONFIG, n_iterations=4, object_flip_every=2)
    s = Solver([model], frame, cfg, device)
    assert [s._flip_due(i) for i in range(1, 5)] == [False, True, False, True]
    assert s.last_flip() is None
    s.run(3)
    flip = s.last_flip()
    assert flip["iteration"] == 2 and flip["gain"].shape == (1,) and flip["taken"].dtype == bool
    assert Solver([model], frame, dataclasses.replace(cfg, object_flip_every=0), device).flip_buffers is None
    pf = Solver([model], frame, dataclasses.replace(cfg, use_messages=False), device)
    assert pf.flip_buffers is None
    with pytest.raises(RuntimeError, match="no object flips"):
        pf.object_flips()


@pytest.mark.parametrize("settle", [False, True])
def test_refinement_keeps_a_better_sample_only(device, rng, settle):
    """Refinement samples move all parts of an object by one rigid motion near its current best turn (the
    first M) or its best stay (the last M); each track takes its best sample only when it scores above the
    track's current best, and the decision follows the margin between the two tracks."""
    counts = [2, 3, 1]
    part_object = layout(counts)
    P, M = part_object.size, 6
    best = random_pq(rng, (P,))
    centers = rng.normal(scale=0.05, size=(P, 3)).astype(np.float32)
    buf = ObjectFlipBuffers.allocate(part_object, device, 1, M)
    assert buf.ref_pose.shape == (P, 2 * M)
    turn, stay = random_pq(rng, (3,)), random_pq(rng, (3,))
    buf.turn.assign(turn)
    buf.stay.assign(stay)
    buf.flip_base.assign(np.array([-3.0, -3.0, -3.0], np.float32))
    buf.turn_score.assign(np.array([-4.0, -2.5, -4.0], np.float32))
    buf.stay_score.assign(np.array([-3.0, -3.0, -3.0], np.float32))
    seed = wp.array([int(rng.integers(1 << 20))], dtype=int, device=device)
    geometry = [
        wp.array(best, dtype=wp.transform, device=device),
        wp.array(centers, dtype=wp.vec3, device=device),
    ]
    inputs = [*geometry, buf.part_object, buf.object_start, buf.object_count, buf.turn, buf.stay, seed, 1]
    wp.launch(
        flip_k.refine_candidates,
        dim=(P, 2 * M),
        inputs=[*inputs, 0.01, 0.15],
        outputs=[buf.ref_pose],
        device=device,
    )
    ref = pq_to_matrix(buf.ref_pose.numpy().astype(np.float64))
    Xb = pq_to_matrix(best.astype(np.float64))
    T = {0: pq_to_matrix(turn.astype(np.float64)), 1: pq_to_matrix(stay.astype(np.float64))}
    motions = {}
    start = 0
    for o, count in enumerate(counts):
        for m in range(2 * M):
            ms = [ref[p, m] @ np.linalg.inv(Xb[p]) for p in range(start, start + count)]
            for A in ms[1:]:
                assert_same_pose(A, ms[0])
            D = ms[0] @ np.linalg.inv(T[m // M][o])
            assert 1e-4 < np.linalg.norm(Rotation.from_matrix(D[:3, :3]).as_rotvec()) < 1.0
            motions[o, m] = ms[0]
        start += count
    lu = np.full((P, 2 * M), -10.0, np.float32)
    lu[0:2, 3] = -0.5  # object 0: turn sample 3 scores -1 > -4: taken, and beats the stay by 1.8 > margin
    lu[0:2, M] = -1.4  # after the stay took its first sample (-2.8 > -3)
    lu[2:5, :M] = -2.0  # object 1: turn samples -6 < -2.5 keep the turn; stay sample M + 4 scores
    lu[2:5, M + 4] = -0.8  # -2.4 > -3 and beats the turn by 0.1: no turn, the stay settles
    lu[5, M + 1] = -1.0  # object 2: the stay improves to -1, the turn to -3.5 by its last sample
    lu[5, M - 1] = -3.5
    margin = 1.0
    wp.launch(
        flip_k.refine_choose,
        dim=3,
        inputs=[
            wp.array(lu, dtype=float, device=device),
            *geometry,
            buf.object_start,
            buf.object_count,
            buf.flip_base,
            margin,
            int(settle),
            seed,
            1,
            0.01,
            0.15,
        ],
        outputs=[buf.turn, buf.turn_score, buf.stay, buf.stay_score, buf.flip, buf.flip_on, buf.flip_gain],
        device=device,
    )
    got_turn = pq_to_matrix(buf.turn.numpy().astype(np.float64))
    got_stay = pq_to_matrix(buf.stay.numpy().astype(np.float64))
    assert_same_pose(got_turn[0], motions[0, 3])
    assert_same_pose(got_stay[0], motions[0, M])
    assert_same_pose(got_turn[1], T[0][1])
    assert_same_pose(got_stay[1], motions[1, M + 4])
    assert_same_pose(got_turn[2], motions[2, M - 1])
    assert_same_pose(got_stay[2], motions[2, M + 1])
    np.testing.assert_allclose(buf.turn_score.numpy(), [-1.0, -2.5, -3.5], atol=1e-5)
    np.testing.assert_allclose(buf.stay_score.numpy(), [-2.8, -2.4, -1.0], atol=1e-5)
    np.testing.assert_allclose(buf.flip_gain.numpy(), [1.8, -0.1, -2.5], atol=1e-5)
    assert buf.flip_on.numpy().tolist() == ([1, 2, 2] if settle else [1, 0, 0])
    flip = pq_to_matrix(buf.flip.numpy().astype(np.float64))
    assert_same_pose(flip[0], motions[0, 3])
    if settle:
        assert_same_pose(flip[1], motions[1, M + 4])
        assert_same_pose(flip[2], motions[2, M + 1])
    else:
        assert_same_pose(flip[1], np.eye(4))


def test_profiled_steps_are_the_steps_with_flips_timed_apart(device):
    """Solver.step_profiled runs the same iteration as step (the same particles, estimate and flip record
    after four iterations with flips every 2; bitwise on the CPU), times the flips apart under
    "object_flip" on the iterations they follow only, and "total" is the sum of the stages."""
    model, frame, _, _ = make_frame("hammer", seed=3, device=device)
    cfg = dataclasses.replace(CONFIG, n_iterations=4, object_flip_every=2)
    plain, profiled = Solver([model], frame, cfg, device), Solver([model], frame, cfg, device)
    rows = []
    for _ in range(4):
        plain.step()
        rows.append(profiled.step_profiled())
    assert ["object_flip" in r for r in rows] == [False, True, False, True]
    for r in rows:
        assert set(r) - {"object_flip"} == {*STAGES, "total"}
        assert r["total"] == pytest.approx(sum(r[s] for s in STAGES))
        assert all(v >= 0 for v in r.values())
    assert plain.iteration == profiled.iteration == 4
    assert plain.last_flip()["iteration"] == profiled.last_flip()["iteration"] == 4
    a, b = plain.poses.numpy(), profiled.poses.numpy()
    if wp.get_device(device).is_cpu:
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(plain.res.best_pose.numpy(), profiled.res.best_pose.numpy())
    else:
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_profile_text_amortises_the_flips():
    """format_profile: the stages' shares of the total, and the flips per call amortised over their
    period (total + flip / every)."""
    prof = {"augment": 0.0, "unary": 6.0, "messages": 3.0, "resample": 1.0, "total": 10.0, "object_flip": 9.0}
    text = format_profile(prof, n_parts=4, n_particles=300, flip_every=3)
    assert "unary          6.000   60.0%" in text and "messages       3.000   30.0%" in text
    assert "object flips 9.000 ms per call, every 3 iterations: 13.000 ms per iteration" in text
    assert "object flips" not in format_profile(
        {k: v for k, v in prof.items() if k != "object_flip"}, 4, 300, 3
    )
    # What it was timed on: extra iterations after the solve, not the solve's own (converged particles).
    head = format_profile(prof, 4, 300, 3, iterations=20, seconds=4.25).splitlines()[0]
    assert head == (
        "per-iteration profile (4 parts x 300 particles), median ms of 20 extra iterations after the solve, "
        "4.25 s, each stage synchronised:"
    )


def test_bundled_tools_leave_out_their_long_axis_where_round(device):
    """Of the bundled tools, the flashlight and the screwdriver (round about their root part's x) roll about
    y and z only; the lineman pliers and the hammer, about all three axes."""
    names = ["flashlight", "screwdriver", "lineman_pliers_a", "hammer"]
    models = [tool_model(n) for n in names]
    meshes = [build_warp_mesh(p.mesh, device) for m in models for p in m.parts]
    assert roll_axes_of(models, meshes, 0.5, Config.object_flip_roll_symmetry, device).tolist() == [
        6,
        6,
        7,
        7,
    ]


@wp.kernel
def _decide_of(
    margin: float,
    settle: int,
    turn: wp.array(dtype=wp.transform),
    turn_score: wp.array(dtype=float),
    stay: wp.array(dtype=wp.transform),
    stay_score: wp.array(dtype=float),
    base: wp.array(dtype=float),
    flip_out: wp.array(dtype=wp.transform),
    flip_on_out: wp.array(dtype=int),
    gain_out: wp.array(dtype=float),
):
    o = wp.tid()
    flip_k.decide(
        o, margin, settle, turn, turn_score, stay, stay_score, base, flip_out, flip_on_out, gain_out
    )


def test_a_tie_at_the_default_margin_turns_nothing(device):
    """At the default object_flip_margin (0), a turn that only ties the stay, and a stay that only ties the
    estimate, are not taken (an object out of view scores every candidate alike); one 1e-3 better is."""
    assert Config().object_flip_margin == 0.0
    t = wp.array(
        [wp.transform(wp.vec3(0.1, 0.0, 0.0), wp.quat_identity())], dtype=wp.transform, device=device
    )
    for turn, stay, base, want in ((-3.0, -3.0, -3.0, 0), (-2.999, -3.0, -3.0, 1), (-3.0, -3.0, -3.001, 2)):
        scores = [wp.array([v], dtype=float, device=device) for v in (turn, stay, base)]
        flip = wp.zeros(1, dtype=wp.transform, device=device)
        on = wp.full(1, 7, dtype=int, device=device)
        gain = wp.zeros(1, dtype=float, device=device)
        inputs = [0.0, 1, t, scores[0], t, scores[1], scores[2]]
        wp.launch(_decide_of, dim=1, inputs=inputs, outputs=[flip, on, gain], device=device)
        assert on.numpy()[0] == want, (turn, stay, base)
        assert gain.numpy()[0] == pytest.approx(turn - stay, abs=1e-6)
