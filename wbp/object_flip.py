"""Object flips: whole-object turns by pi, and rolls, that let a tool's belief leave a turned-over or rolled
mode (kernels in ``wbp.kernels.object_flip``, which explains the candidates; ``roll_axes_of`` leaves out the
rolls about an axis a tool is round about).

Every ``Config.object_flip_every`` iterations the solver scores, for every object, every exact turn of its
estimate with the unary, then jittered copies of the estimate and of its turns (of the
``Config.object_flip_top`` best only, where that is set), refines the best turn and the best stay by
``Config.object_flip_refine`` rounds of local search and, where the refined turn beats the refined estimate,
applies that turn to every particle of every part of the object, and to its estimate. Allocation happens
once (``ObjectFlipBuffers.allocate``); ``object_flip`` only launches, so it runs between graph replays
without a host round trip.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import warp as wp

from .icp import closest_points
from .kernels import object_flip as flip_k
from .model import ObjectModel, axis_angle_matrix
from .types import Config

__all__ = [
    "ObjectFlipBuffers",
    "n_candidates",
    "n_top",
    "n_turns",
    "object_flip",
    "roll_axes_of",
    "roll_symmetry",
]


def n_turns(n_parts: int, roll: float = 0.0) -> int:
    """Turns of an object of n_parts parts, the identity not counted: 3 (2 n + 1), and 6 more with roll
    turns (roll > 0)."""
    return 3 * (2 * n_parts + 1) + (6 if roll > 0 else 0)


def n_top(n_turns: int, top: int) -> int:
    """Turns that get jittered copies, of an object with n_turns turns (``Config.object_flip_top``; 0 all)."""
    return n_turns if top <= 0 else min(top, n_turns)


def n_candidates(n_parts: int, jitter: int = 1, roll: float = 0.0, top: int = Config.object_flip_top) -> int:
    """Candidates scored per call for an object of n_parts parts: the estimate and every exact turn, then
    jitter - 1 copies of the estimate and of its ``top`` best turns (0: of every turn)."""
    T = n_turns(n_parts, roll)
    return 1 + T + (n_top(T, top) + 1) * (jitter - 1)


def roll_symmetry(model: ObjectModel, meshes: list[wp.Mesh], roll: float, device: str) -> np.ndarray:
    """How nearly ``model`` is symmetric under its roll turns: for each axis k of its root part (part 0), the
    90th percentile of the distances of its surface points, turned by ``roll`` about that axis through the
    object's centre (the mean of its parts' bounding-sphere centres), from its surface, over the mean
    distance they moved. 0: the turn maps the surface onto itself; about 1 for a generic turn (a high
    percentile, not the mean, since a flat part turned in its plane keeps most of its points on its faces
    while its outline moves). Joints at 0 (within limits).

    Args:
        model: The object.
        meshes: Warp mesh of each of its parts, in part order (``wbp.render.build_warp_mesh``).
        roll: Turn angle [rad], > 0.
        device: Warp device of the meshes.

    Returns:
        The ratio for each axis, shape (3,) float64.
    """
    poses = model.part_poses(np.eye(4))
    root_inv = np.linalg.inv(poses[model.parts[0].name])
    local = [root_inv @ poses[p.name] for p in model.parts]  # part-0-from-part
    pts = np.concatenate([p.points @ T[:3, :3].T + T[:3, 3] for p, T in zip(model.parts, local, strict=True)])
    centre = np.mean(
        [T[:3, :3] @ p.center + T[:3, 3] for p, T in zip(model.parts, local, strict=True)], axis=0
    )
    out = np.zeros(3)
    for k in range(3):
        R = axis_angle_matrix(np.eye(3)[k], roll)[:3, :3]
        turned = (pts - centre) @ R.T + centre
        dist = np.min(
            [closest_points(m, T[None], turned, device)[2][0] for m, T in zip(meshes, local, strict=True)],
            axis=0,
        )
        out[k] = float(np.percentile(dist, 90)) / float(np.mean(np.linalg.norm(turned - pts, axis=1)))
    return out


def roll_axes_of(
    models: list[ObjectModel], meshes: list[wp.Mesh], roll: float, symmetry: float, device: str
) -> np.ndarray:
    """``ObjectFlipBuffers.roll_axes`` of ``models``: bit k set where ``roll_symmetry`` about axis k is at
    least ``symmetry`` (an axis the object is nearly symmetric about is left out).

    Args:
        models: The objects, in order.
        meshes: Warp mesh of every part of every object, in the same (global part) order.
        roll: ``Config.object_flip_roll``; 0 gives no bits.
        symmetry: ``Config.object_flip_roll_symmetry``.
        device: Warp device of the meshes.
    """
    axes = np.zeros(len(models), np.int32)
    if roll <= 0.0:
        return axes
    start = 0
    for o, m in enumerate(models):
        ratio = roll_symmetry(m, meshes[start : start + len(m.parts)], roll, device)
        axes[o] = sum(1 << k for k in range(3) if ratio[k] >= symmetry)
        start += len(m.parts)
    return axes


@dataclasses.dataclass
class ObjectFlipBuffers:
    """The object layout and the scratch arrays of the object flips, allocated once."""

    part_object: wp.array
    """Object of each global part, (n_parts,) int32."""
    object_start: wp.array
    """Global index of each object's first part, (n_objects,) int32."""
    object_count: wp.array
    """Parts of each object, (n_objects,) int32."""
    roll_axes: wp.array
    """Root-part axes each object's roll turns are tried about, bit k for axis k, (n_objects,) int32."""
    exact_pose: wp.array2d
    """Part poses under every exact turn of their object (column 0 the estimate), (n_parts, 1 + T) transform
    (T the most turns of an object)."""
    exact_log_unary: wp.array2d
    """log phi of every exact-turn pose, (n_parts, 1 + T) float32."""
    exact_stats: wp.array2d
    """Unary statistics of the exact-turn poses, (n_parts, 1 + T) vec4 (unused, the unary writes them)."""
    top_turn: wp.array2d
    """The turns each object jittered at the last call (``flip_top``: its K best exact turns, best first, or
    all of its turns in order where K holds them; -1: none), (n_objects, K) int32."""
    jit_pose: wp.array2d
    """Part poses under the jittered copies of the estimate and of the K best turns, (n_parts,
    (K + 1) (jitter - 1)) transform."""
    jit_log_unary: wp.array2d
    """log phi of the jittered poses, (n_parts, (K + 1) (jitter - 1)) float32."""
    jit_stats: wp.array2d
    """Unary statistics of the jittered poses (unused)."""
    turn: wp.array
    """Best turn of each object at the last call, (n_objects,) transform."""
    turn_score: wp.array
    """Its summed log phi, (n_objects,) float32."""
    turn_arg: wp.array
    """Its candidate index among the scored columns (``flip_k.candidate_motion``'s j) before the refinement,
    (n_objects,) int32."""
    stay: wp.array
    """Best motion near the identity (the stay track) of each object at the last call, (n_objects,)."""
    stay_score: wp.array
    """Its summed log phi, (n_objects,) float32."""
    stay_arg: wp.array
    """Its candidate index before the refinement, (n_objects,) int32."""
    flip_base: wp.array
    """The estimate's summed log phi at the last call, (n_objects,) float32."""
    flip: wp.array
    """Motion applied to each object at the last call (identity where none was taken), (n_objects,)."""
    flip_on: wp.array
    """Per object at the last call: 1 turned, 2 settled (moved by its refined stay), 0 left, (n_objects,)."""
    flip_gain: wp.array
    """Best turn's summed log phi minus the best stay's at the last call, (n_objects,) float32."""
    ref_pose: wp.array2d
    """Part poses under the refinement samples, (n_parts, 2 M) transform (the turn track's M first)."""
    ref_log_unary: wp.array2d
    """log phi of the refinement samples, (n_parts, 2 M) float32."""
    ref_stats: wp.array2d
    """Unary statistics of the refinement samples, (n_parts, 2 M) vec4 (unused)."""
    rescore_turn: wp.array2d | None = None
    """With a coarse first look: each object's R turn candidates picked for rescoring (candidate indices,
    best first; -1: none), (n_objects, R) int32; None without."""
    rescore_pose: wp.array2d | None = None
    """Part poses of the rescored columns: the stay track's jitter columns, then the R picks, (n_parts,
    jitter + R) transform."""
    rescore_log_unary: wp.array2d | None = None
    """log phi of the rescored columns at the full ray cap, (n_parts, jitter + R) float32."""
    rescore_stats: wp.array2d | None = None
    """Unary statistics of the rescored columns (unused)."""
    jitter: int = 1
    """Copies of each turn (the first exact, the others jittered)."""
    roll: float = 0.0
    """Angle [rad] of the roll turns (``Config.object_flip_roll``); 0: none."""

    @property
    def n_candidates(self) -> int:
        """Candidate columns scored per call (exact turns and jittered copies), refinement and rescoring not
        counted."""
        return self.exact_pose.shape[1] + self.jit_pose.shape[1]

    @property
    def n_rescore(self) -> int:
        """Turn candidates rescored per object after a coarse first look (0: no coarse look)."""
        return 0 if self.rescore_turn is None else self.rescore_turn.shape[1]

    @classmethod
    def allocate(
        cls,
        part_object: np.ndarray,
        device: str,
        jitter: int = 1,
        refine_samples: int = 1,
        roll: float = 0.0,
        roll_axes: np.ndarray | None = None,
        top: int = Config.object_flip_top,
        rescore: int = 0,
    ) -> ObjectFlipBuffers:
        """Buffers for the objects of ``part_object`` (object index of each global part, objects contiguous);
        ``roll_axes`` (n_objects,) are the bits of ``ObjectFlipBuffers.roll_axes`` (default: all three axes
        of every object; ``roll_axes_of`` leaves out near-symmetries); the ``top`` best exact turns get
        jittered copies (``Config.object_flip_top``; 0: every turn); ``rescore`` > 0 allocates the rescoring
        of a coarse first look, that many turn candidates per object (``Config.object_flip_rescore``).

        Raises:
            ValueError: The parts of an object are not contiguous in ``part_object``, ``roll_axes`` is not
                one value in 0..7 per object, ``jitter`` is below 1 or ``top`` or ``rescore`` below 0.
        """
        part_object = np.asarray(part_object, dtype=np.int32)
        n_obj = int(part_object.max()) + 1 if part_object.size else 0
        counts = np.bincount(part_object, minlength=n_obj).astype(np.int32)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
        if not np.array_equal(part_object, np.repeat(np.arange(n_obj, dtype=np.int32), counts)):
            raise ValueError("the parts of each object must be contiguous and objects in order")
        axes = np.full(n_obj, 7, np.int32) if roll_axes is None else np.asarray(roll_axes, dtype=np.int32)
        if axes.shape != (n_obj,) or axes.min(initial=0) < 0 or axes.max(initial=0) > 7:
            raise ValueError(f"roll_axes must be one value in 0..7 per object ({n_obj}), got {axes.tolist()}")
        if jitter < 1 or top < 0 or rescore < 0:
            raise ValueError(f"jitter must be >= 1, top and rescore >= 0, got {jitter}, {top} and {rescore}")
        P = part_object.size
        T = n_turns(int(counts.max()), roll) if n_obj else 0
        K = max(1, n_top(T, int(top)))
        n_jit = (K + 1) * (jitter - 1)
        return cls(
            part_object=wp.array(part_object, dtype=int, device=device),
            object_start=wp.array(starts, dtype=int, device=device),
            object_count=wp.array(counts, dtype=int, device=device),
            roll_axes=wp.array(axes, dtype=int, device=device),
            exact_pose=wp.zeros((P, 1 + T), dtype=wp.transform, device=device),
            exact_log_unary=wp.zeros((P, 1 + T), dtype=float, device=device),
            exact_stats=wp.zeros((P, 1 + T), dtype=wp.vec4, device=device),
            top_turn=wp.full((n_obj, K), -1, dtype=int, device=device),
            jit_pose=wp.zeros((P, n_jit), dtype=wp.transform, device=device),
            jit_log_unary=wp.zeros((P, n_jit), dtype=float, device=device),
            jit_stats=wp.zeros((P, n_jit), dtype=wp.vec4, device=device),
            turn=wp.zeros(n_obj, dtype=wp.transform, device=device),
            turn_score=wp.zeros(n_obj, dtype=float, device=device),
            turn_arg=wp.zeros(n_obj, dtype=int, device=device),
            stay=wp.zeros(n_obj, dtype=wp.transform, device=device),
            stay_score=wp.zeros(n_obj, dtype=float, device=device),
            stay_arg=wp.zeros(n_obj, dtype=int, device=device),
            flip_base=wp.zeros(n_obj, dtype=float, device=device),
            flip=wp.zeros(n_obj, dtype=wp.transform, device=device),
            flip_on=wp.zeros(n_obj, dtype=int, device=device),
            flip_gain=wp.zeros(n_obj, dtype=float, device=device),
            ref_pose=wp.zeros((P, 2 * refine_samples), dtype=wp.transform, device=device),
            ref_log_unary=wp.zeros((P, 2 * refine_samples), dtype=float, device=device),
            ref_stats=wp.zeros((P, 2 * refine_samples), dtype=wp.vec4, device=device),
            jitter=int(jitter),
            roll=float(roll),
            **(cls._rescore_arrays(n_obj, P, int(jitter), int(rescore), device) if rescore > 0 else {}),
        )

    @staticmethod
    def _rescore_arrays(n_obj: int, P: int, jitter: int, rescore: int, device: str) -> dict[str, wp.array]:
        return {
            "rescore_turn": wp.full((n_obj, rescore), -1, dtype=int, device=device),
            "rescore_pose": wp.zeros((P, jitter + rescore), dtype=wp.transform, device=device),
            "rescore_log_unary": wp.zeros((P, jitter + rescore), dtype=float, device=device),
            "rescore_stats": wp.zeros((P, jitter + rescore), dtype=wp.vec4, device=device),
        }


def object_flip(
    best_pose: wp.array,
    part_center: wp.array,
    poses: wp.array2d,
    n_keep: int,
    unary: Callable[[wp.array2d, wp.array2d, wp.array2d], None],
    margin: float,
    seed: wp.array,
    sigma_pos: float,
    sigma_rot: float,
    buffers: ObjectFlipBuffers,
    device: str,
    refine_rounds: int = Config.object_flip_refine,
    settle: bool = Config.object_flip_settle,
    coarse_unary: Callable[[wp.array2d, wp.array2d, wp.array2d], None] | None = None,
) -> None:
    """Score every object's candidate turns and stays, refine the best of each, apply the decision.

    Args:
        best_pose: Estimate of every part (maximum-weight particle), (n_parts,) transform; a moved object's
            estimate is moved with its particles (so ``Solver.estimate`` after the last iteration's flips
            reports where the particles are).
        part_center: Bounding-sphere centre of each part in its frame, (n_parts,) vec3.
        poses: Particles, (n_parts, n_cap) transform; slots 0..n_keep-1 of a moved object's parts are
            moved in place.
        n_keep: Particles kept per part.
        unary: ``unary(poses, log_unary_out, stats_out)``, the solver's unary launch on any (n_parts, n)
            pose array.
        margin: A turn is taken only if its summed log phi beats the best stay's by more than this.
        seed: Device seed (1,) int32 of the jittered copies and the refinement samples (the solver's).
        sigma_pos: Position std [m] of the jitter (``Config.object_flip_jitter_pos``).
        sigma_rot: Rotation std [rad] of the jitter (``Config.object_flip_jitter_rot``).
        buffers: Layout and scratch (``ObjectFlipBuffers.allocate``).
        device: Warp device.
        refine_rounds: Rounds of local search on each object's best turn and best stay
            (``Config.object_flip_refine``), each with ``buffers.ref_pose.shape[1] // 2`` samples per track
            at half the previous round's scale.
        settle: Where no turn is taken, move the object by its best stay if that beats the estimate
            (``Config.object_flip_settle``).
        coarse_unary: The unary at the coarse ray cap (``Config.object_flip_coarse_rays``), for buffers
            allocated with ``rescore`` > 0: the candidates are scored with it, then the stay track and each
            object's ``buffers.n_rescore`` best turn candidates again with ``unary`` before the choice.

    Raises:
        ValueError: ``coarse_unary`` is given without rescoring buffers, or not given with them.
    """
    b = buffers
    if (coarse_unary is None) != (b.n_rescore == 0):
        raise ValueError("a coarse unary needs buffers allocated with rescore > 0, and they need one")
    first = unary if coarse_unary is None else coarse_unary
    layout = [b.part_object, b.object_start, b.object_count]
    jit = [b.jitter, b.roll, seed, float(sigma_pos), float(sigma_rot)]
    tracks = [b.turn, b.turn_score, b.stay, b.stay_score]
    decision = [b.flip, b.flip_on, b.flip_gain]
    wp.launch(
        flip_k.flip_exact,
        dim=b.exact_pose.shape,
        inputs=[best_pose, part_center, *layout, b.roll_axes, b.roll],
        outputs=[b.exact_pose],
        device=device,
    )
    first(b.exact_pose, b.exact_log_unary, b.exact_stats)
    wp.launch(
        flip_k.flip_top,
        dim=b.top_turn.shape[0],
        inputs=[b.exact_log_unary, b.object_start, b.object_count, b.roll_axes, b.roll],
        outputs=[b.top_turn],
        device=device,
    )
    if b.jit_pose.shape[1] > 0:  # jitter 1: the exact turns alone
        wp.launch(
            flip_k.flip_jitter,
            dim=b.jit_pose.shape,
            inputs=[best_pose, part_center, *layout, b.top_turn, *jit],
            outputs=[b.jit_pose],
            device=device,
        )
        first(b.jit_pose, b.jit_log_unary, b.jit_stats)
    choice = [b.turn_arg, b.turn_score, b.stay_arg, b.stay_score, b.flip_base]
    if coarse_unary is None:
        wp.launch(
            flip_k.flip_choose,
            dim=b.flip.shape[0],
            inputs=[
                b.exact_log_unary,
                b.jit_log_unary,
                b.top_turn,
                b.object_start,
                b.object_count,
                b.roll_axes,
                b.jitter,
                b.roll,
            ],
            outputs=choice,
            device=device,
        )
    else:
        _rescore(best_pose, part_center, unary, b, layout, jit, choice)
    wp.launch(
        flip_k.flip_tracks,
        dim=b.flip.shape[0],
        inputs=[
            *choice,
            best_pose,
            part_center,
            b.object_start,
            b.object_count,
            float(margin),
            int(settle),
            *jit,
        ],
        outputs=[b.turn, b.stay, *decision],
        device=device,
    )
    for r in range(refine_rounds):
        scale = 0.5**r
        args = [seed, int(r), float(sigma_pos * scale), float(sigma_rot * scale)]
        wp.launch(
            flip_k.refine_candidates,
            dim=b.ref_pose.shape,
            inputs=[best_pose, part_center, *layout, b.turn, b.stay] + args,
            outputs=[b.ref_pose],
            device=device,
        )
        unary(b.ref_pose, b.ref_log_unary, b.ref_stats)
        wp.launch(
            flip_k.refine_choose,
            dim=b.flip.shape[0],
            inputs=[
                b.ref_log_unary,
                best_pose,
                part_center,
                b.object_start,
                b.object_count,
                b.flip_base,
                float(margin),
                int(settle),
                *args,
            ],
            outputs=[*tracks, *decision],
            device=device,
        )
    wp.launch(
        flip_k.flip_apply,
        dim=(poses.shape[0], n_keep),
        inputs=[b.part_object, b.flip, b.flip_on],
        outputs=[poses, best_pose],
        device=device,
    )


def _rescore(
    best_pose: wp.array,
    part_center: wp.array,
    unary: Callable[[wp.array2d, wp.array2d, wp.array2d], None],
    b: ObjectFlipBuffers,
    layout: list[wp.array],
    jit: list,
    choice: list[wp.array],
) -> None:
    """After a coarse first look: pick each object's best turn candidates, score them and the stay track at
    the full ray cap, choose into ``choice`` (each track's best candidate and score, and the base;
    ``object_flip`` decides and refines after)."""
    device = b.flip.device
    wp.launch(
        flip_k.flip_rescore_pick,
        dim=b.rescore_turn.shape[0],
        inputs=[
            b.exact_log_unary,
            b.jit_log_unary,
            b.top_turn,
            b.object_start,
            b.object_count,
            b.roll_axes,
            b.jitter,
            b.roll,
        ],
        outputs=[b.rescore_turn],
        device=device,
    )
    wp.launch(
        flip_k.flip_rescore_pose,
        dim=b.rescore_pose.shape,
        inputs=[best_pose, part_center, *layout, b.rescore_turn, *jit],
        outputs=[b.rescore_pose],
        device=device,
    )
    unary(b.rescore_pose, b.rescore_log_unary, b.rescore_stats)
    wp.launch(
        flip_k.flip_rescore_choose,
        dim=b.flip.shape[0],
        inputs=[
            b.rescore_log_unary,
            b.rescore_turn,
            b.object_start,
            b.object_count,
            b.jitter,
        ],
        outputs=choice,
        device=device,
    )
