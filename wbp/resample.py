"""Launch helpers of the resampling and augmentation stages (kernels in ``wbp.kernels.resample`` and
``wbp.kernels.augment``).

Every launcher takes preallocated device arrays and neither allocates nor reads back, so the solver can call
them inside a captured CUDA graph. Per-iteration values (seed, noise scale, iteration index, augmentation mix)
are device arrays. Host-side helpers (``build_pixel_cdf``, ``PixelProposals.build``) run once per frame.

Layout: ``poses`` (n_parts, n_cap) ``wp.transform`` camera-from-part, ``log_w`` (n_parts, n_cap) float; N
particles are kept per part and slots N..n_cap-1 hold the augmented ones.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import warp as wp

from .geometry import back_project, pixel_intrinsics, principal_axis
from .kernels import augment as aug_k
from .kernels import resample as res_k
from .types import Config

CHUNK = int(res_k.CHUNK)
"""Weights per thread in the chunked prefix sum."""


@dataclasses.dataclass
class ResampleBuffers:
    """Scratch and output arrays of the resampling stage, allocated once."""

    cdf: wp.array2d
    """Per-part inclusive cumulative sum of exp(log_w - max), (n_parts, n_cap) float32."""
    chunk_max: wp.array2d
    """Max log weight of each chunk, (n_parts, n_chunks) float32."""
    chunk_arg: wp.array2d
    """First argmax of each chunk, (n_parts, n_chunks) int32."""
    chunk_sum: wp.array2d
    """Sum of the weights of each chunk, (n_parts, n_chunks) float64."""
    chunk_sq: wp.array2d
    """Sum of the squared weights of each chunk, (n_parts, n_chunks) float64."""
    chunk_offset: wp.array2d
    """Exclusive scan of chunk_sum, (n_parts, n_chunks) float64."""
    best_idx: wp.array
    """Index of each part's maximum-weight particle (first on ties; 0 for a degenerate row), (n_parts,)."""
    best_logw: wp.array
    """Maximum log weight of each part (-inf for a degenerate row), (n_parts,) float32."""
    best_pose: wp.array
    """Pose of each part's maximum-weight particle, (n_parts,) wp.transform (set by ``resample``)."""
    ess: wp.array
    """Effective sample size 1 / sum(w_norm^2) of each part, (n_parts,) float32."""
    idx: wp.array2d
    """Indices chosen by the last ``resample``, (n_parts, N) int32."""

    @classmethod
    def allocate(cls, n_parts: int, n_cap: int, n_keep: int, device: str) -> ResampleBuffers:
        """Allocate the buffers for n_parts parts of n_cap particles, N = n_keep kept by resampling.

        Args:
            n_parts: Number of parts (rows).
            n_cap: Particles per part held in the buffers (columns of log_w and poses).
            n_keep: Particles per part kept by resampling, N <= n_cap.
            device: Warp device of every array.

        Returns:
            The zero-initialised buffers.
        """
        if not 1 <= n_keep <= n_cap:
            raise ValueError(f"need 1 <= n_keep <= n_cap, got n_keep={n_keep}, n_cap={n_cap}")
        n_chunks = (n_cap + CHUNK - 1) // CHUNK
        return cls(
            cdf=wp.zeros((n_parts, n_cap), dtype=float, device=device),
            chunk_max=wp.zeros((n_parts, n_chunks), dtype=float, device=device),
            chunk_arg=wp.zeros((n_parts, n_chunks), dtype=int, device=device),
            chunk_sum=wp.zeros((n_parts, n_chunks), dtype=wp.float64, device=device),
            chunk_sq=wp.zeros((n_parts, n_chunks), dtype=wp.float64, device=device),
            chunk_offset=wp.zeros((n_parts, n_chunks), dtype=wp.float64, device=device),
            best_idx=wp.zeros(n_parts, dtype=int, device=device),
            best_logw=wp.zeros(n_parts, dtype=float, device=device),
            best_pose=wp.zeros(n_parts, dtype=wp.transform, device=device),
            ess=wp.zeros(n_parts, dtype=float, device=device),
            idx=wp.zeros((n_parts, n_keep), dtype=int, device=device),
        )


def normalize_weights(log_w: wp.array2d, buffers: ResampleBuffers, device: str) -> None:
    """Per part: max and argmax of log_w, cdf of exp(log_w - max) and the effective sample size.

    Writes buffers.best_logw, best_idx, cdf and ess. NaN log weights count as -inf; a row of only -inf/NaN
    is treated as uniform.

    Args:
        log_w: Log weights, (n_parts, n_cap) float32 (same shape as buffers.cdf).
        buffers: Preallocated buffers.
        device: Warp device.
    """
    n_parts, n_cap = log_w.shape
    n_chunks = buffers.chunk_max.shape[1]
    wp.launch(
        res_k.chunk_max,
        dim=(n_parts, n_chunks),
        inputs=[log_w],
        outputs=[buffers.chunk_max, buffers.chunk_arg],
        device=device,
    )
    wp.launch(
        res_k.part_max,
        dim=n_parts,
        inputs=[buffers.chunk_max, buffers.chunk_arg],
        outputs=[buffers.best_logw, buffers.best_idx],
        device=device,
    )
    wp.launch(
        res_k.chunk_scan,
        dim=(n_parts, n_chunks),
        inputs=[log_w, buffers.best_logw],
        outputs=[buffers.cdf, buffers.chunk_sum, buffers.chunk_sq],
        device=device,
    )
    wp.launch(
        res_k.part_scan,
        dim=n_parts,
        inputs=[buffers.chunk_sum, buffers.chunk_sq],
        outputs=[buffers.chunk_offset, buffers.ess],
        device=device,
    )
    if n_chunks > 1:
        wp.launch(
            res_k.chunk_fixup,
            dim=(n_parts, n_cap),
            inputs=[buffers.chunk_offset],
            outputs=[buffers.cdf],
            device=device,
        )


def resample(
    poses: wp.array2d,
    log_w: wp.array2d,
    seed: wp.array,
    buffers: ResampleBuffers,
    poses_out: wp.array2d,
    device: str,
) -> None:
    """Normalise, record the maximum-weight particle, then systematic-resample N particles per part.

    The chosen poses go to slots 0..N-1 of poses_out (N = buffers.idx.shape[1]; later slots are left as they
    are), their indices to buffers.idx, the estimate to buffers.best_pose / best_idx / best_logw.

    Args:
        poses: Current particles, (n_parts, n_cap) wp.transform (read only).
        log_w: Their log weights, (n_parts, n_cap).
        seed: Device seed (1,) int32; draws depend on seed[0] only.
        buffers: Preallocated buffers.
        poses_out: Output particles, (n_parts, n_cap), a different array from poses.
        device: Warp device.
    """
    normalize_weights(log_w, buffers, device)
    n_parts = poses.shape[0]
    wp.launch(
        res_k.gather_best,
        dim=n_parts,
        inputs=[poses, buffers.best_idx],
        outputs=[buffers.best_pose],
        device=device,
    )
    wp.launch(
        res_k.systematic_resample,
        dim=buffers.idx.shape,
        inputs=[poses, buffers.cdf, seed],
        outputs=[buffers.idx, poses_out],
        device=device,
    )


def sample_senders(
    log_unary: wp.array2d,
    seed: wp.array,
    buffers: ResampleBuffers,
    sender_idx_out: wp.array2d,
    device: str,
    stage: int = int(res_k.STAGE_SENDERS),
) -> None:
    """Draw M message-sender indices per part by systematic resampling on the unary weights.

    Overwrites buffers.cdf, best_idx, best_logw and ess (the argmax of the unary, not of the posterior), so
    call it before ``resample`` in an iteration, or give it its own buffers.

    Args:
        log_unary: Log unary weights, (n_parts, n_cap).
        seed: Device seed (1,) int32.
        buffers: Preallocated buffers of the same (n_parts, n_cap).
        sender_idx_out: Output indices, (n_parts, M) int32.
        device: Warp device.
        stage: Random stage constant (pass another one to draw an independent set in the same iteration).
    """
    normalize_weights(log_unary, buffers, device)
    wp.launch(
        res_k.systematic_draw,
        dim=sender_idx_out.shape,
        inputs=[buffers.cdf, seed, stage],
        outputs=[sender_idx_out],
        device=device,
    )


def diffuse(
    poses: wp.array2d,
    seed: wp.array,
    noise_scale: wp.array,
    part_center: wp.array,
    sigma_pos: float,
    sigma_rot: float,
    n_keep: int,
    device: str,
) -> None:
    """Add Gaussian SE(3) noise in place to slots 0..n_keep-1 of every part.

    Args:
        poses: Particles, (n_parts, n_cap) wp.transform, modified in place.
        seed: Device seed (1,) int32.
        noise_scale: Device noise scale (1,) float32, multiplies both sigmas.
        part_center: Bounding-sphere centre of each part in its frame, (n_parts,) wp.vec3: the point the
            rotation noise turns about and the position noise moves.
        sigma_pos: Base position std [m] per axis.
        sigma_rot: Base rotation std [rad] per axis-angle component (right-multiplied, part frame).
        n_keep: Number of leading slots to diffuse.
        device: Warp device.
    """
    wp.launch(
        res_k.diffuse,
        dim=(poses.shape[0], n_keep),
        inputs=[seed, noise_scale, part_center, float(sigma_pos), float(sigma_rot)],
        outputs=[poses],
        device=device,
    )


def flip(
    poses: wp.array2d,
    seed: wp.array,
    part_center: wp.array,
    flip_prob: float,
    n_keep: int,
    device: str,
) -> None:
    """Turn each of the first n_keep particles of every part by pi about a random part axis with
    probability flip_prob (in place; the part's bounding-sphere centre stays put).

    Args:
        poses: Particles, (n_parts, n_cap) wp.transform, modified in place.
        seed: Device seed (1,) int32.
        part_center: Bounding-sphere centre of each part in its frame, (n_parts,) vec3.
        flip_prob: Probability of a flip per particle and call.
        n_keep: Number of leading slots considered.
        device: Warp device.
    """
    wp.launch(
        res_k.flip,
        dim=(poses.shape[0], n_keep),
        inputs=[seed, part_center, float(flip_prob)],
        outputs=[poses],
        device=device,
    )


def anneal(noise_scale: wp.array, factor: float, min_scale: float, device: str) -> None:
    """noise_scale[0] <- max(noise_scale[0] * factor, min_scale), on the device.

    Args:
        noise_scale: Device noise scale (1,) float32.
        factor: Per-call factor (Config.anneal).
        min_scale: Lower bound (Config.diffuse_min_scale).
        device: Warp device.
    """
    wp.launch(
        res_k.anneal_kernel, dim=1, inputs=[noise_scale, float(factor), float(min_scale)], device=device
    )


# Augmentation and initialisation.


class JointLayout(Protocol):
    """The device joint arrays the proposals read (the layout of wbp.messages.JointArrays)."""

    joint_parent: wp.array
    """Parent part of each joint, (n_joints,) int32."""
    joint_child: wp.array
    """Child part of each joint, (n_joints,) int32."""
    joint_type: wp.array
    """JointType of each joint, (n_joints,) int32."""
    joint_axis: wp.array
    """Unit axis in the joint frame, (n_joints,) vec3."""
    joint_limits: wp.array
    """(lower, upper) [rad or m], (n_joints,) vec2."""
    joint_origin: wp.array
    """Parent-from-joint transform, (n_joints,) wp.transform."""
    joint_child_offset: wp.array
    """Joint-after-motion-from-child transform, (n_joints,) wp.transform."""
    part_adj_start: wp.array
    """CSR start of each part's incident joints, (n_parts + 1,) int32."""
    part_adj_joint: wp.array
    """Incident joint indices, (part_adj_start[-1],) int32."""


def _joint_inputs(joints: JointLayout) -> list:
    return [
        joints.joint_parent,
        joints.joint_child,
        joints.joint_type,
        joints.joint_axis,
        joints.joint_limits,
        joints.joint_origin,
        joints.joint_child_offset,
        joints.part_adj_start,
        joints.part_adj_joint,
    ]


def _pixel_weights(heat: np.ndarray, depth: np.ndarray, threshold: float) -> np.ndarray:
    valid_depth = np.isfinite(depth) & (depth > 0)
    h = np.nan_to_num(np.asarray(heat, dtype=np.float64), nan=0.0)
    return np.where((h > threshold) & (h > 0) & valid_depth[None], h, 0.0)


def _normalised_cdf(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    flat = weights.reshape(weights.shape[0], -1)
    cdf = np.cumsum(flat, axis=1)
    total = cdf[:, -1:]
    valid = total[:, 0] > 0
    cdf = np.where(valid[:, None], cdf / np.where(total > 0, total, 1.0), 0.0)
    cdf[valid, -1] = 1.0
    return cdf.astype(np.float32), valid


def build_pixel_cdf(
    heatmaps: np.ndarray, depth: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-part normalised cumulative distribution over pixels for the unary proposal.

    A pixel's weight is its heat where heat > threshold (and > 0) and its depth is valid (finite, > 0), else
    0. Pixels are in row-major order (index v * W + u).

    Args:
        heatmaps: Part heatmaps, (P, H, W) in [0, 1].
        depth: Depth image, (H, W) metres, 0 = missing.
        threshold: Heat threshold.

    Returns:
        (cdf, has_pixels): cdf (P, H*W) float32, non-decreasing with last entry 1 for a part with a valid
        pixel (all 0 otherwise); has_pixels (P,) bool.
    """
    return _normalised_cdf(_pixel_weights(heatmaps, depth, threshold))


def fallback_point(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The image centre back-projected at the median valid depth (1 m without depth), camera frame (3,)."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    z = float(np.median(valid)) if valid.size else 1.0
    h, w = depth.shape
    return np.array([((w - 1) / 2 - K[0, 2]) / K[0, 0] * z, ((h - 1) / 2 - K[1, 2]) / K[1, 1] * z, z])


@dataclasses.dataclass
class PixelProposals:
    """Device inputs of the unary proposal: pixel CDFs, depth, intrinsics and part centres (one per frame)."""

    cdf: wp.array2d
    """Normalised cumulative pixel weights, (n_parts, H*W) float32."""
    valid: wp.array
    """1 where the part's cdf has a pixel to draw, (n_parts,) int32."""
    has_heat: wp.array
    """1 where the part has a valid pixel of its own heat, (n_parts,) int32 (init_from_neighbours)."""
    depth: wp.array2d
    """Depth image, (H, W) float32 metres."""
    part_center: wp.array
    """Bounding-sphere centre of each part in its frame, (n_parts,) vec3."""
    fx: float
    """Focal length x [px]."""
    fy: float
    """Focal length y [px]."""
    cx: float
    """Principal point x [px] in the kernels' pixel-area coordinates (``wbp.geometry.pixel_intrinsics``)."""
    cy: float
    """Principal point y [px], likewise."""
    heat_centre: wp.array
    """Heat-weighted centroid of each part's heat pixels back-projected with their depth, (n_parts,) vec3."""
    heat_axis: wp.array
    """Longest principal axis (unit) of those points, (n_parts,) vec3; zero where they have none."""
    model_axis: wp.array
    """Longest principal axis (unit) of each part's surface points in its frame, (n_parts,) vec3; zero where
    the part has none, or none were given (no axis proposals)."""
    model_centre: wp.array
    """Centroid of each part's surface points in its frame, (n_parts,) vec3."""

    @classmethod
    def build(
        cls,
        heatmaps: np.ndarray,
        depth: np.ndarray,
        K: np.ndarray,
        part_center: np.ndarray,
        threshold: float,
        device: str,
        part_object: np.ndarray | None = None,
        part_points: list[np.ndarray] | None = None,
        axis_ratio: float = 1.5,
    ) -> PixelProposals:
        """Build the pixel CDFs on the host and upload them.

        Args:
            heatmaps: Part heatmaps, (P, H, W) in [0, 1].
            depth: Depth image, (H, W) metres, 0 = missing.
            K: Intrinsics (3, 3).
            part_center: Bounding-sphere centres, (P, 3), part frames.
            threshold: Heat threshold (Config.heat_threshold or init_heat_threshold).
            device: Warp device.
            part_object: Object index of each part, (P,). When given (initialisation), a part without heat of
                its own draws from the union (pixelwise max) of its object's heatmaps instead; ``has_heat``
                still reports its own heat. None (augmentation): such a part has ``valid`` 0.
            part_points: Surface points of each part in its frame, (n_i, 3) each. When given, a part whose
                points and whose own heat pixels (back-projected) both have a long principal axis gets axis
                proposals (``Config.init_axis_frac``); None: no part does.
            axis_ratio: A point set has a long axis where its spread along it is at least this many times
                that along the next axis (``geometry.principal_axis``).

        Returns:
            The device arrays.
        """
        heatmaps = np.asarray(heatmaps, dtype=np.float32)
        depth = np.asarray(depth, dtype=np.float32)
        cdf, has_heat = build_pixel_cdf(heatmaps, depth, threshold)
        valid = has_heat.copy()
        if part_object is not None:
            part_object = np.asarray(part_object)
            for obj in np.unique(part_object):
                members = np.flatnonzero(part_object == obj)
                missing = members[~has_heat[members]]
                if missing.size == 0:
                    continue
                union = heatmaps[members].max(axis=0, keepdims=True)
                union_cdf, union_valid = build_pixel_cdf(union, depth, threshold)
                if union_valid[0]:
                    cdf[missing] = union_cdf[0]
                    valid[missing] = True
        P = heatmaps.shape[0]
        heat_centre, heat_axis = np.zeros((P, 3)), np.zeros((P, 3))
        model_centre, model_axis = np.zeros((P, 3)), np.zeros((P, 3))
        if part_points is not None:
            if len(part_points) != P:
                raise ValueError(f"part_points has {len(part_points)} entries for {P} heatmaps")
            weights = _pixel_weights(heatmaps, depth, threshold)
            points = back_project(depth, K)
            for p in range(P):
                model_centre[p], m_axis = principal_axis(part_points[p], min_ratio=axis_ratio)
                on = weights[p] > 0
                heat_centre[p], h_axis = principal_axis(points[on], weights[p][on], min_ratio=axis_ratio)
                if m_axis is not None and h_axis is not None:
                    model_axis[p], heat_axis[p] = m_axis, h_axis

        def vec3(a: np.ndarray) -> wp.array:
            return wp.array(a.astype(np.float32), dtype=wp.vec3, device=device)

        fx, fy, cx, cy = pixel_intrinsics(K)
        return cls(
            cdf=wp.array(cdf, dtype=float, device=device),
            valid=wp.array(valid.astype(np.int32), dtype=int, device=device),
            has_heat=wp.array(has_heat.astype(np.int32), dtype=int, device=device),
            depth=wp.array(depth, dtype=float, device=device),
            part_center=wp.array(np.asarray(part_center, dtype=np.float32), dtype=wp.vec3, device=device),
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            heat_centre=vec3(heat_centre),
            heat_axis=vec3(heat_axis),
            model_axis=vec3(model_axis),
            model_centre=vec3(model_centre),
        )


@dataclasses.dataclass
class AugmentBuffers:
    """Per-slot provenance of the proposals (traces and tests), allocated once."""

    kind: wp.array2d
    """Proposal kind of each slot (kernels.augment AUG_UNARY / AUG_PAIR / AUG_RANDOM), (n_parts, n_cap)."""
    src: wp.array2d
    """Source particle index (pairwise: of the neighbour; random: own), or pixel index (unary), -1 if none."""
    joint: wp.array2d
    """Joint of a pairwise proposal, else -1, (n_parts, n_cap) int32."""

    @classmethod
    def allocate(cls, n_parts: int, n_cap: int, device: str) -> AugmentBuffers:
        """Allocate (n_parts, n_cap) int32 arrays filled with -1 on ``device``."""
        return cls(
            kind=wp.full((n_parts, n_cap), -1, dtype=int, device=device),
            src=wp.full((n_parts, n_cap), -1, dtype=int, device=device),
            joint=wp.full((n_parts, n_cap), -1, dtype=int, device=device),
        )


def aug_schedule(iteration: wp.array, config: Config, aug_frac_out: wp.array, device: str) -> None:
    """Write the paper's (unary, pairwise, random) mix at iteration[0] into aug_frac_out[0], on the device.

    Args:
        iteration: Device iteration index (1,) int32.
        config: Source of aug_unary, aug_pair_step, aug_pair_every, aug_pair_max.
        aug_frac_out: Device mix (1,) vec3.
        device: Warp device.
    """
    wp.launch(
        aug_k.aug_schedule_kernel,
        dim=1,
        inputs=[
            iteration,
            float(config.aug_unary),
            float(config.aug_pair_step),
            int(config.aug_pair_every),
            float(config.aug_pair_max),
        ],
        outputs=[aug_frac_out],
        device=device,
    )


def advance_iteration(iteration: wp.array, device: str) -> None:
    """iteration[0] += 1 on the device."""
    wp.launch(aug_k.advance_iteration, dim=1, inputs=[iteration], device=device)


def augment(
    poses: wp.array2d,
    n_keep: int,
    seed: wp.array,
    aug_frac: wp.array,
    joints: JointLayout,
    pixels: PixelProposals,
    rand_pos: float,
    rand_rot: float,
    buffers: AugmentBuffers,
    device: str,
    axis_frac: float = 0.0,
) -> None:
    """Fill slots n_keep..n_cap-1 of every part with unary / pairwise / random proposals (in place).

    Args:
        poses: Particles, (n_parts, n_cap); slots < n_keep are read, the rest written.
        n_keep: N, the particles kept by resampling.
        seed: Device seed (1,) int32.
        aug_frac: Device mix (1,) vec3 (unary, pairwise, random), e.g. from ``aug_schedule``.
        joints: Device joint arrays and per-part CSR adjacency.
        pixels: Unary proposal inputs (built without part_object: a part without heat falls back to random).
        rand_pos: Random proposal position std [m] (Config.aug_rand_pos).
        rand_rot: Random proposal rotation std [rad] (Config.aug_rand_rot).
        buffers: Provenance outputs.
        device: Warp device.
        axis_frac: Share of the unary slots of a part with axes in ``pixels`` that are axis proposals, in
            [0, 1] (``Config.aug_axis_frac``; 0: the paper's unary proposals exactly).
    """
    n_parts, n_cap = poses.shape
    if n_cap == n_keep:
        return
    wp.launch(
        aug_k.augment_kernel,
        dim=(n_parts, n_cap - n_keep),
        inputs=[
            int(n_keep),
            seed,
            aug_frac,
            float(rand_pos),
            float(rand_rot),
            *_joint_inputs(joints),
            pixels.cdf,
            pixels.valid,
            pixels.depth,
            pixels.fx,
            pixels.fy,
            pixels.cx,
            pixels.cy,
            pixels.part_center,
            float(axis_frac),
            pixels.heat_centre,
            pixels.heat_axis,
            pixels.model_axis,
            pixels.model_centre,
        ],
        outputs=[poses, buffers.kind, buffers.src, buffers.joint],
        device=device,
    )


def init_unary(
    poses_out: wp.array2d,
    seed: wp.array,
    pixels: PixelProposals,
    fallback: np.ndarray,
    fallback_std: float,
    buffers: AugmentBuffers,
    device: str,
    axis_frac: float = 0.0,
) -> None:
    """The paper's init: every slot a unary proposal (heat pixel + depth, uniform orientation); with
    axis_frac > 0, that share of the slots of a part with axes in ``pixels`` are axis proposals instead (the
    part's long axis along its heat points' one, ``Config.init_axis_frac``).

    Parts with pixels.valid 0 get their centre at fallback + N(0, fallback_std^2 I), orientation uniform.

    Args:
        poses_out: Particles to fill, (n_parts, n_cap).
        seed: Device seed (1,) int32.
        pixels: Unary proposal inputs (built with part_object for the object-union fallback).
        fallback: Camera-frame point (3,), e.g. ``fallback_point(depth, K)``.
        fallback_std: Position spread [m] around it.
        buffers: Provenance outputs.
        device: Warp device.
        axis_frac: Probability of an axis proposal per slot, in [0, 1] (0: the paper's init exactly).
    """
    wp.launch(
        aug_k.init_unary_kernel,
        dim=poses_out.shape,
        inputs=[
            seed,
            pixels.cdf,
            pixels.valid,
            pixels.depth,
            pixels.fx,
            pixels.fy,
            pixels.cx,
            pixels.cy,
            pixels.part_center,
            wp.vec3(*np.asarray(fallback, dtype=np.float32)),
            float(fallback_std),
            float(axis_frac),
            pixels.heat_centre,
            pixels.heat_axis,
            pixels.model_axis,
            pixels.model_centre,
        ],
        outputs=[poses_out, buffers.kind, buffers.src, buffers.joint],
        device=device,
    )


def init_from_neighbours(
    poses: wp.array2d,
    seed: wp.array,
    has_heat: wp.array,
    joints: JointLayout,
    buffers: AugmentBuffers,
    device: str,
    n_src: int | None = None,
) -> None:
    """Second init pass: each part without heat takes pairwise proposals from its neighbours with heat.

    Parts with heat and parts without a heated neighbour keep what ``init_unary`` gave them, so a part's
    initial poses come from its own heat; else pairwise from a neighbour with heat; else the union of its
    object's heat (when pixels was built with part_object); else around the fallback point. The solver runs
    it on the particles the (oversampled) first pass kept (``Solver._initialise``).

    Args:
        poses: Particles, (n_parts, n_cap), modified in place.
        seed: Device seed (1,) int32.
        has_heat: 1 where a part has heat of its own, (n_parts,) int32 (PixelProposals.has_heat).
        joints: Device joint arrays and per-part CSR adjacency.
        buffers: Provenance outputs (updated for the rewritten parts).
        device: Warp device.
        n_src: Neighbour particles to hang from: slots 0..n_src-1 (default all n_cap). With augmentation the
            solver passes n_keep: the first iteration's augmentation rewrites the slots past it before they
            are scored, so a particle hung from one would lose its partner.
    """
    n_cap = poses.shape[1]
    n_src = n_cap if n_src is None else int(n_src)
    if not 1 <= n_src <= n_cap:
        raise ValueError(f"n_src must be in [1, {n_cap}] (the particles per part), got {n_src}")
    wp.launch(
        aug_k.init_from_neighbours,
        dim=poses.shape,
        inputs=[seed, has_heat, n_src, *_joint_inputs(joints)],
        outputs=[poses, buffers.kind, buffers.src, buffers.joint],
        device=device,
    )
