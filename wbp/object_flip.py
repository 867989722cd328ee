"""Object flips: whole-object turns by pi, and rolls, that let a tool's belief leave a turned-over or rolled
mode (kernels in ``wbp.kernels.object_flip``, which explains the candidates; ``roll_axes_of`` leaves out the
rolls about an axis a tool is round about).

Every ``Config.object_flip_every`` iterations the solver scores, for every object, the candidate turns of its
estimate and jittered copies of the estimate itself with the unary, refines the best of each by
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

__all__ = ["ObjectFlipBuffers", "n_candidates", "object_flip", "roll_axes_of", "roll_symmetry"]


def n_candidates(n_parts: int, jitter: int = 1, roll: float = 0.0) -> int:
    """Candidates of an object of n_parts parts, the estimate and its jittered copies included:
    jitter (1 + 3 (2 n + 1)), and 6 jitter more with roll turns (roll > 0)."""
    return jitter * (1 + 3 * (2 * n_parts + 1) + (6 if roll > 0 else 0))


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
    cand_pose: wp.array2d
    """Part poses under every candidate of their object, (n_parts, n_cand) transform."""
    cand_log_unary: wp.array2d
    """log phi of every candidate pose, (n_parts, n_cand) float32."""
    cand_stats: wp.array2d
    """Unary statistics of every candidate pose, (n_parts, n_cand) vec4 (unused, the unary writes them)."""
    turn: wp.array
    """Best turn of each object at the last call, (n_objects,) transform."""
    turn_score: wp.array
    """Its summed log phi, (n_objects,) float32."""
    stay: wp.array
    """Best motion near the identity (the stay track) of each object at the last call, (n_objects,)."""
    stay_score: wp.array
    """Its summed log phi, (n_objects,) float32."""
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
    jitter: int = 1
    """Copies of each turn (the first exact, the others jittered)."""
    roll: float = 0.0
    """Angle [rad] of the roll turns (``Config.object_flip_roll``); 0: none."""

    @classmethod
    def allocate(
        cls,
        part_object: np.ndarray,
        device: str,
        jitter: int = 1,
        refine_samples: int = 1,
        roll: float = 0.0,
        roll_axes: np.ndarray | None = None,
    ) -> ObjectFlipBuffers:
        """Buffers for the objects of ``part_object`` (object index of each global part, objects contiguous);
        ``roll_axes`` (n_objects,) are the bits of ``ObjectFlipBuffers.roll_axes`` (default: all three axes
        of every object; ``roll_axes_of`` leaves out near-symmetries).

        Raises:
            ValueError: The parts of an object are not contiguous in ``part_object``, or ``roll_axes`` is not
                one value in 0..7 per object.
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
        P = part_object.size
        n_cand = n_candidates(int(counts.max()), jitter, roll) if n_obj else 1
        return cls(
            part_object=wp.array(part_object, dtype=int, device=device),
            object_start=wp.array(starts, dtype=int, device=device),
            object_count=wp.array(counts, dtype=int, device=device),
            roll_axes=wp.array(axes, dtype=int, device=device),
            cand_pose=wp.zeros((P, n_cand), dtype=wp.transform, device=device),
            cand_log_unary=wp.zeros((P, n_cand), dtype=float, device=device),
            cand_stats=wp.zeros((P, n_cand), dtype=wp.vec4, device=device),
            turn=wp.zeros(n_obj, dtype=wp.transform, device=device),
            turn_score=wp.zeros(n_obj, dtype=float, device=device),
            stay=wp.zeros(n_obj, dtype=wp.transform, device=device),
            stay_score=wp.zeros(n_obj, dtype=float, device=device),
            flip_base=wp.zeros(n_obj, dtype=float, device=device),
            flip=wp.zeros(n_obj, dtype=wp.transform, device=device),
            flip_on=wp.zeros(n_obj, dtype=int, device=device),
            flip_gain=wp.zeros(n_obj, dtype=float, device=device),
            ref_pose=wp.zeros((P, 2 * refine_samples), dtype=wp.transform, device=device),
            ref_log_unary=wp.zeros((P, 2 * refine_samples), dtype=float, device=device),
            ref_stats=wp.zeros((P, 2 * refine_samples), dtype=wp.vec4, device=device),
            jitter=int(jitter),
            roll=float(roll),
        )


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
    """
    b = buffers
    jit = [b.jitter, b.roll, seed, float(sigma_pos), float(sigma_rot)]
    tracks = [b.turn, b.turn_score, b.stay, b.stay_score]
    decision = [b.flip, b.flip_on, b.flip_gain]
    wp.launch(
        flip_k.flip_candidates,
        dim=b.cand_pose.shape,
        inputs=[best_pose, part_center, b.part_object, b.object_start, b.object_count, b.roll_axes, *jit],
        outputs=[b.cand_pose],
        device=device,
    )
    unary(b.cand_pose, b.cand_log_unary, b.cand_stats)
    wp.launch(
        flip_k.flip_choose,
        dim=b.flip.shape[0],
        inputs=[
            b.cand_log_unary,
            best_pose,
            part_center,
            b.object_start,
            b.object_count,
            b.roll_axes,
            float(margin),
            int(settle),
            *jit,
        ],
        outputs=[*tracks, b.flip_base, *decision],
        device=device,
    )
    for r in range(refine_rounds):
        scale = 0.5**r
        args = [seed, int(r), float(sigma_pos * scale), float(sigma_rot * scale)]
        wp.launch(
            flip_k.refine_candidates,
            dim=b.ref_pose.shape,
            inputs=[best_pose, part_center, b.part_object, b.object_start, b.object_count, b.turn, b.stay]
            + args,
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
