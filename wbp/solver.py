"""The NBP driver: allocates every buffer once and runs the iterations as Warp launches.

One ``Solver`` localises every object of a frame at once: the parts of all objects are concatenated into one
global part list and every stage is one launch over all parts (objects stay independent, as in the paper,
since no joint connects two objects). One iteration (``step``) is

    augment (optional) -> unary -> messages -> reweight -> estimate -> resample -> diffuse

with no allocation and no host synchronisation, so on CUDA it is captured once as a CUDA graph and replayed.
Values that change per iteration (RNG seed, iteration index, noise scale, augmentation mix) live in device
arrays that one-thread kernels advance, so every replay sees fresh values.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import time
from collections.abc import Callable

import numpy as np
import trimesh
import warp as wp

from .geometry import matrix_to_pq, pixel_intrinsics, pq_to_matrix
from .kernels.common import advance_seed
from .messages import JointArrays, launch_joint_state, launch_messages, launch_reweight
from .model import ObjectModel
from .object_flip import ObjectFlipBuffers, object_flip, roll_axes_of
from .render import build_warp_mesh
from .resample import (
    AugmentBuffers,
    PixelProposals,
    ResampleBuffers,
    advance_iteration,
    anneal,
    aug_schedule,
    augment,
    diffuse,
    fallback_point,
    flip,
    init_from_neighbours,
    init_unary,
    resample,
    sample_senders,
)
from .types import Config, Frame, SceneError
from .unary import launch_unary

__all__ = ["STAGES", "Estimate", "Snapshot", "Solver", "available_device", "coarse_cap"]

STAGES = ("augment", "unary", "messages", "resample")


@dataclasses.dataclass
class Estimate:
    """The estimate of one object."""

    parts: dict[str, np.ndarray]
    """Camera-from-part pose (4x4) by part name: each part's maximum-weight particle (moved with its object
    by an object flip that followed the last reweight)."""
    joints: dict[str, float]
    """Joint value [rad or m] by joint name, implied by the part estimates (projected into the limits)."""
    score: float
    """Sum over the object's parts of the best particle's log weight as of the last reweight, each message
    into it taken as a log mean over its senders rather than a log sum (``Solver.message_norms``), so that
    runs of other particle or message-particle counts compare (the log sum grew by log 2 a message for every
    doubling of N); higher is better, NaN before any iteration. Where an object flip follows the last
    iteration (``n_iterations`` a multiple of ``object_flip_every``) and moves the object, it is the score of
    the poses before the flip."""
    joint_residuals: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    """Per joint, how far the part estimates are from obeying it at ``joints``' value: translation [m] and
    rotation [rad] of the child's estimate from where the parent's puts it (``ObjectModel.joint_residuals``;
    the parts are estimated apart, and the joints only weigh them)."""


@dataclasses.dataclass
class Snapshot:
    """Host copies of the solver state, for observers (traces); never taken inside ``step()``."""

    iteration: int
    """Iterations completed."""
    poses: np.ndarray
    """Current particles, camera-from-part, shape (n_parts, n, 4, 4): the n that ``snapshot(particles)``
    asked for, by default all N."""
    log_w: np.ndarray
    """Log weight of each current particle's ancestor at the last reweight, shape (n_parts, N): all N (0
    before the first iteration: the initial draw is unweighted)."""
    best: np.ndarray
    """Current estimate (maximum-weight particle of the last reweight), shape (n_parts, 4, 4)."""
    best_log_w: np.ndarray
    """Log weight of the estimate, shape (n_parts,): NaN before the first iteration, as ``Estimate.score``
    (no weight yet; a 0 would outrank every real, negative, one)."""
    ess: np.ndarray
    """Effective sample size of the last reweight, shape (n_parts,) (N before the first iteration)."""


def coarse_cap(rays: int, config: Config) -> int:
    """The ray cap of a coarse look (``Config.init_coarse_rays``, ``Config.object_flip_coarse_rays``), or 0
    where there is none: a cap at or above ``config.max_rays`` (when that caps at all) is no coarser."""
    if rays <= 0 or (0 < config.max_rays <= rays):
        return 0
    return int(rays)


class Solver:
    """NBP over the part poses of every object of one frame.

    Args:
        models: The object models to localise (one per object instance).
        frame: The observation; ``frame.heatmaps[object][part]`` gives each part's heatmap (a missing one
            counts as no heat: the part is then initialised through its joints).
        config: Method settings (defaults: the paper's MP+RGB-D).
        device: Warp device, e.g. ``"cuda:0"`` or ``"cpu"``.
        object_names: Name of each object instance (keys of heatmaps and estimates); default: model names.
        use_graph: Capture one iteration, and the object flips, as CUDA graphs and replay them (CUDA only;
            default True there).

    Raises:
        SceneError: The frame breaks its documented shapes, types or ranges (``Frame.check``), a heatmap
            names a part its object's model lacks, or ``device`` is not available.
        TypeError: ``models`` is a dict, or ``object_names`` one string.
        ValueError: No model, or ``object_names`` not one distinct name per model.
    """

    def __init__(
        self,
        models: list[ObjectModel],
        frame: Frame,
        config: Config | None = None,
        device: str = "cpu",
        object_names: list[str] | None = None,
        use_graph: bool | None = None,
    ) -> None:
        if not models:
            raise ValueError("Solver needs at least one object model")
        if isinstance(models, dict) or isinstance(object_names, str):
            raise TypeError(
                "Solver takes a list of ObjectModel and a list of names (object_names), one per instance; "
                "wbp.localize.localize takes a dict of models by name"
            )
        self.models = list(models)
        self.object_names = list(object_names) if object_names is not None else [m.name for m in models]
        if len(self.object_names) != len(self.models) or len(set(self.object_names)) != len(
            self.object_names
        ):
            hint = " (two instances of one model need object_names)" if object_names is None else ""
            raise ValueError(f"object_names must be unique, one per model: {self.object_names}{hint}")
        frame.check()
        for name, model in zip(self.object_names, self.models, strict=True):
            unknown = sorted(set(frame.heatmaps.get(name, {})) - set(model.part_names))
            if unknown:
                raise SceneError(
                    f"Frame.heatmaps[{name!r}] has part(s) {', '.join(unknown)} that the model lacks (parts: "
                    f"{', '.join(model.part_names)})"
                )
        # Heatmaps of other objects may be there (a subset of a scene's solved), not in place of these.
        missing = [n for n in self.object_names if n not in frame.heatmaps]
        stray = sorted(set(frame.heatmaps) - set(self.object_names))
        if missing and stray:
            raise SceneError(
                f"Frame.heatmaps has none for {', '.join(missing)} but some for {', '.join(stray)}, not an "
                f"object of this solver (objects: {', '.join(self.object_names)}): a misspelt name?"
            )
        self.frame = frame
        # A copy, checked again (a field set after construction skipped the checks), and locked: a field set
        # after the set-up would reach some stages and not others (the buffers, a captured CUDA graph).
        self.config = (config if config is not None else Config()).locked()
        self.device = available_device(device)
        is_cuda = wp.get_device(self.device).is_cuda
        self.use_graph = is_cuda if use_graph is None else (use_graph and is_cuda)
        cfg = self.config

        # Global part list over all objects.
        self.part_names: list[str] = []
        self.part_object_names: list[str] = []
        part_object, meshes, centers, radii, heat = [], [], [], [], []
        H, W = frame.height, frame.width
        for k, (name, model) in enumerate(zip(self.object_names, self.models, strict=True)):
            maps = frame.heatmaps.get(name, {})
            for part in model.parts:
                self.part_names.append(part.name)
                self.part_object_names.append(name)
                part_object.append(k)
                meshes.append(part.mesh)
                centers.append(part.center)
                radii.append(part.radius)
                h = maps.get(part.name)
                heat.append(np.zeros((H, W), np.float32) if h is None else np.asarray(h, dtype=np.float32))
        self.part_object = np.asarray(part_object, dtype=np.int32)
        self.part_meshes: list[trimesh.Trimesh] = meshes
        self.n_parts = len(self.part_names)
        self.n_keep = cfg.n_particles
        self.n_cap = cfg.n_capacity
        dev = self.device

        # Static device data: one BVH per part (the wp.Mesh objects are kept alive by this list).
        self.warp_meshes = [build_warp_mesh(m, dev) for m in meshes]
        self.mesh_ids = wp.array([m.id for m in self.warp_meshes], dtype=wp.uint64, device=dev)
        self.part_center = wp.array(np.asarray(centers, np.float32), dtype=wp.vec3, device=dev)
        self.part_radius = wp.array(np.asarray(radii, np.float32), dtype=float, device=dev)
        bbox = np.stack([p.bbox for m in self.models for p in m.parts]).astype(np.float32)
        self.part_bbox = wp.array(bbox, dtype=wp.vec3, device=dev)
        heat_np = np.stack(heat) if heat else np.zeros((0, H, W), np.float32)
        self.heatmaps = wp.array(heat_np, dtype=float, device=dev)
        self.heat_total = wp.array(
            heat_np.reshape(self.n_parts, -1).sum(axis=1, dtype=np.float64).astype(np.float32),
            dtype=float,
            device=dev,
        )
        depth = np.asarray(frame.depth, dtype=np.float32)
        self.depth = wp.array(depth, dtype=float, device=dev)
        K = np.asarray(frame.K, dtype=np.float64)
        self.intrinsics = pixel_intrinsics(K)
        """(fx, fy, cx, cy) in the kernels' pixel-area coordinates (``wbp.geometry.pixel_intrinsics``)."""
        self.joints = JointArrays.from_models(self.models, dev)

        # Particle state and per-iteration buffers (nothing is allocated after this point).
        n, n_cap, P = self.n_keep, self.n_cap, self.n_parts
        self.poses = wp.zeros((P, n_cap), dtype=wp.transform, device=dev)
        self.poses_next = wp.zeros((P, n_cap), dtype=wp.transform, device=dev)
        self.log_unary = wp.zeros((P, n_cap), dtype=float, device=dev)
        self.unary_stats = wp.zeros((P, n_cap), dtype=wp.vec4, device=dev)
        self.log_msg = wp.zeros((max(1, self.joints.n_msgs), n_cap), dtype=float, device=dev)
        self.log_w = wp.zeros((P, n_cap), dtype=float, device=dev)
        self.res = ResampleBuffers.allocate(P, n_cap, n, dev)
        m = cfg.message_particles
        self.sender_idx = None
        if cfg.use_messages and 0 < m < n_cap:
            self.sender_res = ResampleBuffers.allocate(P, n_cap, min(m, n_cap), dev)
            self.sender_idx = wp.zeros((P, m), dtype=int, device=dev)
        self.seed = wp.array([cfg.seed], dtype=int, device=dev)
        self.iteration_dev = wp.zeros(1, dtype=int, device=dev)
        self.noise_scale = wp.array([1.0], dtype=float, device=dev)
        self.aug_frac = wp.zeros(1, dtype=wp.vec3, device=dev)
        self.aug_buffers = AugmentBuffers.allocate(P, n_cap, dev)
        self.joint_log_psi = wp.zeros(max(1, self.joints.n_joints), dtype=float, device=dev)
        self.joint_q = wp.zeros(max(1, self.joints.n_joints), dtype=float, device=dev)
        self.flip_buffers = None
        flip_cap = coarse_cap(cfg.object_flip_coarse_rays, cfg)
        self._coarse_config = dataclasses.replace(cfg, max_rays=flip_cap) if flip_cap > 0 else None
        """The settings of the object flips' coarse first look (None: none)."""
        self.flip_iteration: int | None = None
        """Iterations completed when the object flips last ran (None before the first)."""
        if cfg.use_messages and cfg.object_flip_every > 0:
            self.flip_buffers = ObjectFlipBuffers.allocate(
                self.part_object,
                dev,
                cfg.object_flip_jitter,
                cfg.object_flip_refine_samples,
                cfg.object_flip_roll,
                roll_axes_of(
                    self.models, self.warp_meshes, cfg.object_flip_roll, cfg.object_flip_roll_symmetry, dev
                ),
                cfg.object_flip_top,
                cfg.object_flip_rescore if flip_cap > 0 else 0,
            )

        # Initialisation (paper): positions from high-heat pixels at their depth, orientations uniform; a part
        # without heat gets poses through a joint from a neighbour with heat.
        part_points = [p.points for m in self.models for p in m.parts]
        init_pixels = PixelProposals.build(
            heat_np,
            depth,
            K,
            np.asarray(centers),
            cfg.init_heat_threshold,
            dev,
            part_object=self.part_object,
            part_points=part_points if cfg.init_axis_frac > 0 else None,
            axis_ratio=cfg.init_axis_ratio,
        )
        if cfg.use_augmentation:
            self.aug_pixels = PixelProposals.build(
                heat_np,
                depth,
                K,
                np.asarray(centers),
                cfg.heat_threshold,
                dev,
                part_points=part_points if cfg.aug_axis_frac > 0 else None,
                axis_ratio=cfg.init_axis_ratio,
            )
        self._initialise(init_pixels, fallback_point(depth, K))
        advance_seed_on(self.seed, dev)
        self.has_heat = init_pixels.has_heat.numpy().astype(bool)
        self.heat_centre = init_pixels.heat_centre.numpy().astype(np.float64)
        """Heat-weighted centroid of each part's heat points (camera frame), (n_parts, 3)."""
        self.heat_axis = init_pixels.heat_axis.numpy().astype(np.float64)
        """Observed long axis of each part used by the axis proposals, (n_parts, 3); zero where none was
        (no long axis in the part or its heat points, or ``init_axis_frac`` 0)."""
        self.iteration = 0
        self._graph = None
        self.capture_s: float | None = None
        """Seconds the capture of the iteration's CUDA graph took (None before it, and without a graph)."""
        self._flip_graph = None
        self.flip_capture_s: float | None = None
        """Seconds the capture of the object flips' CUDA graph took, at their first call (None before it)."""

    def _initialise(self, pixels: PixelProposals, fallback: np.ndarray) -> None:
        """Draw the initial particles; with ``init_oversample`` > 1, draw that many times more (at most
        ``init_max``), score them by the unary and keep n_cap of them by systematic resampling (a wider first
        look at SO(3), where N uniform orientations are sparse). A part without heat then takes its poses
        through a joint from the particles its neighbour kept (placed from the whole oversampled draw, nine in
        ten would hang from a neighbour particle the resampling dropped). Runs once; its buffers are then
        freed.
        """
        cfg, dev, P = self.config, self.device, self.n_parts
        n_init = max(self.n_cap, min(max(1, int(cfg.init_oversample)) * self.n_cap, int(cfg.init_max)))
        axis = cfg.init_axis_frac
        if n_init == self.n_cap:
            init_unary(self.poses, self.seed, pixels, fallback, 0.05, self.aug_buffers, dev, axis)
        else:
            poses = wp.zeros((P, n_init), dtype=wp.transform, device=dev)
            log_unary = wp.zeros((P, n_init), dtype=float, device=dev)
            stats = wp.zeros((P, n_init), dtype=wp.vec4, device=dev)
            provenance = AugmentBuffers.allocate(P, n_init, dev)
            init_unary(poses, self.seed, pixels, fallback, 0.05, provenance, dev, axis)
            coarse = coarse_cap(cfg.init_coarse_rays, cfg)
            look = dataclasses.replace(cfg, max_rays=coarse) if coarse > 0 else cfg
            self._unary(poses, log_unary, stats, look)
            res = ResampleBuffers.allocate(P, n_init, self.n_cap, dev)
            resample(poses, log_unary, self.seed, res, self.poses, dev)
            kept = res.idx.numpy()
            for name in ("kind", "src", "joint"):  # the kept slots' provenance
                kinds = np.take_along_axis(getattr(provenance, name).numpy(), kept, 1)
                getattr(self.aug_buffers, name).assign(kinds)
        # The paper's second pass, on the particles kept: parts without heat through a joint from one of a
        # neighbour's first n_keep slots (with augmentation the first step rewrites the others unscored).
        init_from_neighbours(
            self.poses, self.seed, pixels.has_heat, self.joints, self.aug_buffers, dev, n_src=self.n_keep
        )

    # ------------------------------------------------------------------ iteration
    def _stage_augment(self) -> None:
        cfg = self.config
        if cfg.use_augmentation and self.n_cap > self.n_keep:
            aug_schedule(self.iteration_dev, cfg, self.aug_frac, self.device)
            augment(
                self.poses,
                self.n_keep,
                self.seed,
                self.aug_frac,
                self.joints,
                self.aug_pixels,
                cfg.aug_rand_pos,
                cfg.aug_rand_rot,
                self.aug_buffers,
                self.device,
                cfg.aug_axis_frac,
            )

    def _coarse_unary(self, poses: wp.array2d, log_unary_out: wp.array2d, stats_out: wp.array2d) -> None:
        """The unary at ``Config.object_flip_coarse_rays`` rays (the object flips' first look)."""
        self._unary(poses, log_unary_out, stats_out, self._coarse_config)

    def _unary(
        self,
        poses: wp.array2d,
        log_unary_out: wp.array2d,
        stats_out: wp.array2d,
        config: Config | None = None,
    ) -> None:
        fx, fy, cx, cy = self.intrinsics
        launch_unary(
            self.mesh_ids,
            self.part_center,
            self.part_radius,
            self.part_bbox,
            poses,
            self.heatmaps,
            self.heat_total,
            self.depth,
            self.seed,
            fx,
            fy,
            cx,
            cy,
            self.config if config is None else config,
            log_unary_out,
            stats_out,
            device=self.device,
        )

    def _stage_unary(self) -> None:
        self._unary(self.poses, self.log_unary, self.unary_stats)

    def _stage_messages(self) -> None:
        cfg = self.config
        use = cfg.use_messages and self.joints.n_msgs > 0
        if use:
            if self.sender_idx is not None:
                sample_senders(self.log_unary, self.seed, self.sender_res, self.sender_idx, self.device)
            launch_messages(
                self.joints,
                self.poses,
                self.log_unary,
                cfg.sigma_t,
                cfg.sigma_r,
                self.log_msg,
                self.device,
                sender_idx=self.sender_idx,
            )
        launch_reweight(self.joints, self.log_unary, self.log_msg, self.log_w, use, self.device)

    def _stage_resample(self) -> None:
        cfg, dev = self.config, self.device
        resample(self.poses, self.log_w, self.seed, self.res, self.poses_next, dev)
        wp.copy(self.poses, self.poses_next)
        diffuse(
            self.poses,
            self.seed,
            self.noise_scale,
            self.part_center,
            cfg.diffuse_pos,
            cfg.diffuse_rot,
            self.n_keep,
            dev,
        )
        if cfg.flip_prob > 0.0:
            flip(self.poses, self.seed, self.part_center, cfg.flip_prob, self.n_keep, dev)
        anneal(self.noise_scale, cfg.anneal, cfg.diffuse_min_scale, dev)
        advance_iteration(self.iteration_dev, dev)
        advance_seed_on(self.seed, dev)

    def _flip_due(self, iteration: int) -> bool:
        """Whether object flips follow iteration ``iteration`` (1-based; every object_flip_every)."""
        return self.flip_buffers is not None and iteration % self.config.object_flip_every == 0

    def last_flip(self) -> dict | None:
        """The last object flips (host copies; synchronises): {"iteration": iterations completed before them,
        "gain": (n_objects,) best turn's summed log phi minus the best stay's, "taken": (n_objects,) bool,
        "settled": (n_objects,) bool (moved by the refined stay)}, or None before the first."""
        if self.flip_iteration is None:
            return None
        b = self.flip_buffers
        on = b.flip_on.numpy()
        return {
            "iteration": self.flip_iteration,
            "gain": b.flip_gain.numpy(),
            "taken": on == 1,
            "settled": on == 2,
        }

    def _object_flip(self, after: int | None = None) -> None:
        """The object flips that follow iteration ``after`` (1-based; default: the last one run)."""
        cfg = self.config
        self.flip_iteration = self.iteration if after is None else after
        object_flip(
            self.res.best_pose,
            self.part_center,
            self.poses,
            self.n_keep,
            self._unary,
            cfg.object_flip_margin,
            self.seed,
            cfg.object_flip_jitter_pos,
            cfg.object_flip_jitter_rot,
            self.flip_buffers,
            self.device,
            cfg.object_flip_refine,
            cfg.object_flip_settle,
            None if self._coarse_config is None else self._coarse_unary,
        )

    def _stages(self) -> dict[str, Callable[[], None]]:
        """The stages of one iteration, in order, by their names in ``STAGES``."""
        return {
            "augment": self._stage_augment,
            "unary": self._stage_unary,
            "messages": self._stage_messages,
            "resample": self._stage_resample,
        }

    def _launch_step(self) -> None:
        for stage in self._stages().values():
            stage()

    def step(self) -> None:
        """One NBP iteration, asynchronous on the device (replays the captured CUDA graph on CUDA), and the
        object flips where they are due (``object_flips``)."""
        if self.use_graph:
            if self._graph is None:
                self._graph, self.capture_s = self._capture(self._launch_step)
            wp.capture_launch(self._graph)
        else:
            self._launch_step()
        self.iteration += 1
        if self._flip_due(self.iteration):  # every object_flip_every iterations: a graph of their own
            self.object_flips()

    def object_flips(self) -> None:
        """The object flips that follow the last iteration run, asynchronous on the device: on CUDA with
        ``use_graph`` their launches are captured as a second CUDA graph at the first call and replayed
        after (they read every input, the device seed included, on the device), else launched eagerly.

        Raises:
            RuntimeError: The solver runs no object flips (``Config.object_flip_every`` 0, or no messages).
        """
        if self.flip_buffers is None:
            raise RuntimeError("this solver runs no object flips (object_flip_every = 0 or no messages)")
        if self.iteration == 0:  # the flips turn each object about its estimate: there is none yet
            raise RuntimeError("object flips follow an iteration: run step() first")
        if not self.use_graph:
            self._object_flip()
            return
        self.flip_iteration = self.iteration
        if self._flip_graph is None:
            self._flip_graph, self.flip_capture_s = self._capture(self._object_flip)
        wp.capture_launch(self._flip_graph)

    def _capture(self, launches: Callable[[], None]) -> tuple[wp.Graph, float]:
        """The CUDA graph of ``launches`` (captured, not run) and the seconds its capture took."""
        t0 = time.perf_counter()
        with wp.ScopedCapture(device=self.device) as capture:
            launches()
        return capture.graph, time.perf_counter() - t0

    def step_profiled(self) -> dict[str, float]:
        """One iteration run stage by stage with device timing; returns milliseconds per stage and in total.

        Stages run eagerly (no graph), so on CUDA their sum includes launch gaps that the graph removes.
        ``total`` is the sum of ``STAGES``; on the iterations followed by object flips, the flips are timed
        apart, under ``object_flip`` (absent on the others).
        """
        stages = self._stages()
        if self._flip_due(self.iteration + 1):
            stages["object_flip"] = functools.partial(self._object_flip, self.iteration + 1)
        out = {}
        dev = wp.get_device(self.device)
        if dev.is_cuda:
            events = [wp.Event(dev, enable_timing=True) for _ in range(len(stages) + 1)]
            stream = wp.get_stream(dev)  # the solver's device's (wp.record_event takes the current device's)
            stream.record_event(events[0])
            for k, fn in enumerate(stages.values()):
                fn()
                stream.record_event(events[k + 1])
            wp.synchronize_event(events[-1])
            for k, name in enumerate(stages):
                out[name] = wp.get_event_elapsed_time(events[k], events[k + 1])
        else:
            for name, fn in stages.items():
                t0 = time.perf_counter()
                fn()
                wp.synchronize_device(dev)
                out[name] = (time.perf_counter() - t0) * 1e3
        out["total"] = sum(out[s] for s in STAGES)
        self.iteration += 1
        return out

    def run(
        self,
        iterations: int | None = None,
        callback: Callable[[Solver, int, float], None] | None = None,
        progress: bool = False,
    ) -> dict[str, Estimate]:
        """Run NBP iterations and return the estimate of every object.

        Args:
            iterations: Number of iterations (default ``config.n_iterations``).
            callback: Called after each iteration as ``callback(solver, iteration, ms)`` with the solver's
                0-based count of the iteration just done (over its life: a second ``run`` goes on from the
                first's) and its wall time (the device is synchronised first, so
                a callback costs a host round trip; without one the iterations run back to back).
            progress: Show a progress bar (tqdm) on stderr.

        Returns:
            Estimate by object name.
        """
        if iterations is None:
            iterations = self.config.n_iterations
        elif isinstance(iterations, bool) or not isinstance(iterations, numbers.Integral) or iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
        iterations = int(iterations)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=iterations, desc="NBP", unit="it", leave=False)
        for _ in range(iterations):
            t0 = time.perf_counter()
            self.step()
            if callback is not None or bar is not None:
                wp.synchronize_device(self.device)
            ms = (time.perf_counter() - t0) * 1e3
            if callback is not None:
                callback(self, self.iteration - 1, ms)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        wp.synchronize_device(self.device)
        return self.estimate()

    # ------------------------------------------------------------------ results
    def best_poses(self) -> np.ndarray:
        """Current estimate of every part (max-weight particle of the last reweight, moved with its
        particles by any object flip since), (n_parts, 4, 4).

        Before the first iteration, the first particle of each part.
        """
        if self.iteration == 0:
            return pq_to_matrix(self.poses.numpy()[:, 0].astype(np.float64))
        return pq_to_matrix(self.res.best_pose.numpy().astype(np.float64))

    def estimate(self) -> dict[str, Estimate]:
        """Per object: part poses, the joint values they imply, and the score (sum of best log weights)."""
        best = self.best_poses()
        # Before any iteration there is no weight: NaN, not a 0 that outranks every real (negative) score.
        best_logw = (
            self.res.best_logw.numpy() - self.message_norms()
            if self.iteration
            else np.full(self.n_parts, np.nan)
        )
        q = np.zeros(0)
        if self.joints.n_joints:
            pq = wp.array(matrix_to_pq(best).astype(np.float32), dtype=wp.transform, device=self.device)
            launch_joint_state(
                self.joints,
                pq,
                self.config.sigma_t,
                self.config.sigma_r,
                self.joint_log_psi,
                self.joint_q,
                self.device,
            )
            q = self.joint_q.numpy()
        out = {}
        for k, (name, model) in enumerate(zip(self.object_names, self.models, strict=True)):
            p0, j0 = self.joints.part_offset[k], self.joints.joint_offset[k]
            parts = {p.name: best[p0 + i] for i, p in enumerate(model.parts)}
            joints = {j.name: float(q[j0 + i]) for i, j in enumerate(model.joints)}
            score = float(np.sum(best_logw[p0 : p0 + len(model.parts)]))
            residuals = model.joint_residuals(parts, joints)
            out[name] = Estimate(parts=parts, joints=joints, score=score, joint_residuals=residuals)
        return out

    def message_norms(self) -> np.ndarray:
        """Per part, what the messages into it owe to the number and weights of their senders, as of the last
        reweight (host copy; synchronises), shape (n_parts,) float64: the sum over its incoming messages of
        log sum_k phi_t(X_t^k) over the sender part's particles (all of them weighted by their unary), or of
        log M where M senders were drawn by weight (``message_particles``). A message less this is the log
        mean of psi under the sender's weights, which does not grow with the particle count. 0 for a part
        whose senders are all empty (its message is 0 then) and without messages."""
        out = np.zeros(self.n_parts)
        if not (self.config.use_messages and self.joints.n_msgs):
            return out
        log_phi = self.log_unary.numpy().astype(np.float64)
        valid = log_phi > -1.0e30  # LOG_ZERO: empty senders (and NaN) add nothing to a message
        if self.sender_idx is not None:
            per_sender = np.full(self.n_parts, np.log(self.sender_idx.shape[1]))
        else:
            top = np.max(np.where(valid, log_phi, -np.inf), axis=1, keepdims=True)
            top = np.where(np.isfinite(top), top, 0.0)
            per_sender = np.log(np.sum(np.where(valid, np.exp(log_phi - top), 0.0), axis=1)) + top[:, 0]
        per_sender = np.where(valid.any(axis=1), per_sender, 0.0)
        parent, child = self.joints.joint_parent.numpy(), self.joints.joint_child.numpy()
        np.add.at(out, child, per_sender[parent])  # parent -> child
        np.add.at(out, parent, per_sender[child])  # child -> parent
        return out

    def snapshot(self, particles: np.ndarray | None = None) -> Snapshot:
        """Host copies of the particles and weights (for traces; synchronises the device).

        Args:
            particles: Indices in [0, N) of the particles whose poses to convert (a trace's subsample: the
                4x4 float64 poses of all N would be n_parts * N * 128 bytes); None: all N.
        """
        n = self.n_keep
        pq = self.poses.numpy()[:, :n]
        if particles is not None:
            pq = pq[:, _particle_indices(particles, n)]
        poses = pq_to_matrix(pq.astype(np.float64))
        if self.iteration:
            idx = self.res.idx.numpy()
            log_w = np.take_along_axis(self.log_w.numpy(), idx, axis=1)
            ess = self.res.ess.numpy().astype(np.float64)
            best_log_w = self.res.best_logw.numpy().astype(np.float64)
        else:
            log_w = np.zeros((self.n_parts, n), np.float32)
            ess = np.full(self.n_parts, float(n))
            best_log_w = np.full(self.n_parts, np.nan)
        return Snapshot(
            iteration=self.iteration,
            poses=poses,
            log_w=log_w.astype(np.float64),
            best=self.best_poses(),
            best_log_w=best_log_w,
            ess=ess,
        )


def available_device(device: str) -> str:
    """``device`` as Warp names it.

    Raises:
        SceneError: Warp has no such device (the CLI prints it on one line).
    """
    try:
        return str(wp.get_device(device))
    except (RuntimeError, ValueError) as e:
        raise SceneError(f"device {device!r} is not available ({e})") from None


def _particle_indices(particles, n: int) -> np.ndarray:
    """``Solver.snapshot``'s particle indices as a 1-D int64 array in [0, n); a boolean mask of length n gives
    its true positions.

    Raises:
        ValueError: Not a 1-D array of integers in [0, n) (or a mask of length n).
    """
    a = np.asarray(particles)
    if a.dtype == bool and a.shape == (n,):
        return np.flatnonzero(a)
    if (
        a.ndim != 1
        or not np.issubdtype(a.dtype, np.integer)
        or (a.size and not (0 <= a.min() and a.max() < n))
    ):
        raise ValueError(
            f"particles must be a 1-D array of integer indices in [0, {n}) or a boolean mask of {n}, got "
            f"{a.dtype} of shape {a.shape}" + (f", range [{a.min()}, {a.max()}]" if a.size and a.ndim else "")
        )
    return a.astype(np.int64)


def advance_seed_on(seed: wp.array, device: str) -> None:
    """seed[0] += 1 on the device (one thread), so the next iteration draws fresh random numbers."""
    wp.launch(advance_seed, dim=1, inputs=[seed], device=device)
