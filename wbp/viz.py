"""Rerun trace of a solver run: an observer that records particles, estimates and metrics to an ``.rrd`` file.

The observer is never imported by the solver or the kernels (machines without rerun can still run them); the
CLI imports it when a trace is asked for::

    with RerunObserver("out/trace.rrd", solver, every=5) as trace:
        solver.run(callback=trace)  # callback(solver, iteration, iteration_ms)
    # leaving the block records the last iteration (``finish``) and completes the file (``close``)

Poses are camera-from-part, so the 3D scene is the camera frame: ``world`` is the camera, with view
coordinates RDF (x right, y down, z forward). Entity layout (``<object>`` and ``<part>`` are the object and
URDF link names, escaped with ``rr.escape_entity_path_part``)::

    world                                   static: ViewCoordinates RDF, AnnotationContext (mask classes)
    world/camera                            static: Pinhole (K, width, height); the camera sits at the origin
    world/camera/rgb                        static: Image, the frame's colour image
    world/camera/depth                      static: DepthImage (metres, meter=1.0)
    world/camera/heatmaps/<object>/<part>   static: Image RGBA, the part's colour with alpha = heat
    world/camera/estimate_mask              per iteration: SegmentationImage of the rendered estimate
                                            (class 0 = background, class g + 1 = global part g)
    world/objects/<object>/<part>           per iteration: Transform3D, the part's current estimate
    world/objects/<object>/<part>/mesh      static: Mesh3D in the part frame (moves with the transform above)
    world/particles/<object>/<part>         per iteration: Points3D, an even subsample (<= max_points) of
                                            the resampled particles (a draw from the belief), each at its
                                            pose of the part's centre, coloured by its ancestor's log
                                            weight min-max normalised over all the part's (viridis); at
                                            iteration -1 the initial draw (all weights equal: yellow)
    world/heat_axes/<object>/<part>         static, where the solver found one: LineStrips3D, the observed
                                            long axis the axis proposals use (heat centroid +- part radius)
    world/gt/<object>/<part>                static, only with gt: Transform3D of the ground truth
    world/gt/<object>/<part>/mesh           static, only with gt: Mesh3D in grey
    metrics/<object>/<part>/max_log_weight  per iteration: Scalars, the estimate's log weight
    metrics/<object>/<part>/ess             per iteration: Scalars, effective sample size
    metrics/<object>/<part>/add_m           per iteration, only with gt: Scalars, ADD [m] of the estimate
    metrics/iteration_ms                    per iteration: Scalars, wall time of the iteration [ms]
    metrics/<object>/flip_gain              after each object-flip call (every recorded or not): Scalars,
                                            the best turn's summed log phi minus the best stay's
    metrics/<object>/flip_taken             with it: Scalars, 1 where the object was turned, else 0
    metrics/<object>/flip_settled           with it: Scalars, 1 where it moved by its refined stay, else 0

Per-iteration data lies on the sequence timeline ``iteration``; at an iteration the object flips followed,
the particles, transforms and ADD are those after the flips, the max log weight and ESS those of the
iteration's reweight, before them. An observer made before the first iteration records the initial draw's
particles at iteration -1 (nothing else: no estimate or weight exists before the first reweight). Each part
has one colour (``part_colors``): its mesh, heatmap, mask class and heat axis; the ground truth is grey.
The recording carries a default blueprint on the ``iteration`` timeline: a 3D view of ``world``, a 2D camera
view (rgb, heatmaps, estimate mask), a 2D depth view and time-series views of the metrics (the object flips'
among them when the solver runs flips).
"""

from __future__ import annotations

import colorsys
import math
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib import colormaps

from .geometry import pixel_intrinsics
from .io import check_trace_options, output_file
from .metrics import add
from .render import Renderer
from .types import TRACE_POINTS

TIMELINE = "iteration"
"""Name of the sequence timeline of the per-iteration data."""

_WEIGHT_COLORMAP = "viridis"
_FLIP_METRICS = ("gain", "taken", "settled")
_GT_COLOR = (160, 160, 160, 255)
_POINT_RADIUS_UI = 2.0


def _host(a: Any) -> np.ndarray:
    """A NumPy copy of a Warp array (``.numpy()``) or anything array-like."""
    return a.numpy() if hasattr(a, "numpy") else np.asarray(a)


def part_colors(n: int) -> np.ndarray:
    """One RGBA uint8 colour per part, shape (n, 4), no two alike and none grey (the ground truth's): the 18
    colours of matplotlib's tab20 without its greys, then hues a golden angle apart at two brightnesses."""
    tab20 = colormaps["tab20"]
    first = [tab20(i) for i in range(20) if i not in (14, 15)]  # 14, 15: tab20's greys
    more = [
        (*colorsys.hsv_to_rgb((0.11 + 0.618034 * k) % 1.0, 0.75, 0.95 if k % 2 else 0.7), 1.0)
        for k in range(max(0, n - len(first)))
    ]
    return (np.asarray((first + more)[:n]) * 255.0).round().astype(np.uint8).reshape(n, 4)


def weight_colors(log_w: np.ndarray, over: np.ndarray | None = None) -> np.ndarray:
    """Viridis colours of particles by log weight, min-max normalised over ``over`` (default: ``log_w``).

    Args:
        log_w: Log weights, shape (n,); non-finite values count as the lowest weight.
        over: The log weights whose finite range the colours span (e.g. all of a part's particles when
            ``log_w`` is a subsample of them); None: ``log_w`` itself.

    Returns:
        RGB colours, shape (n, 3), uint8: the lowest weight dark purple, the highest yellow (all yellow when
        every weight is equal).
    """
    lw = np.asarray(log_w, dtype=np.float64)
    ref = lw if over is None else np.asarray(over, dtype=np.float64)
    finite = np.isfinite(ref)
    if not finite.any():
        v = np.zeros(lw.shape)
    else:
        lo, hi = ref[finite].min(), ref[finite].max()
        v = np.where(np.isfinite(lw), lw, lo)
        v = np.ones(lw.shape) if hi <= lo else np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    rgba = colormaps[_WEIGHT_COLORMAP](v)
    return (np.asarray(rgba)[..., :3] * 255.0).round().astype(np.uint8).reshape(lw.shape + (3,))


def select_particles(n: int, max_points: int) -> np.ndarray:
    """Indices of an even subsample of ``n`` particles: all of them when ``n <= max_points``, else one in each
    of ``max_points`` equal runs of indices (the middle one).

    The particles after resampling are draws from the belief, copies of their ancestors, so an even
    subsample is a smaller draw from it; the highest-weight ones would be copies of a few ancestors and hide
    the belief's spread.

    Args:
        n: Particles of the part.
        max_points: Upper bound on the number of indices returned.

    Returns:
        Increasing particle indices, shape (min(n, max_points),), int64.
    """
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    return ((np.arange(max_points) + 0.5) * (n / max_points)).astype(np.int64)


def _pixel_area_K(K: np.ndarray) -> np.ndarray:
    """Rerun's pinhole takes the principal point in pixel-area coordinates (the image spans [0, W] x [0, H]);
    ``Frame.K`` is OpenCV's (``wbp.geometry``)."""
    fx, fy, cx, cy = pixel_intrinsics(K)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class RerunObserver:
    """Records a solver run to an ``.rrd`` file (module docstring: entity layout).

    Serves as the solver's ``callback(solver, iteration, iteration_ms)``: it records iteration 0 and every
    ``every``-th one; ``finish(solver)`` records the last iteration seen when it was skipped. ``close()``
    completes the file; used as a context manager, leaving the block calls ``finish`` (without an exception)
    and ``close``.
    """

    def __init__(
        self,
        path: str | Path,
        solver: Any,
        every: int = 1,
        max_points: int = TRACE_POINTS,
        gt: dict[str, dict[str, np.ndarray]] | None = None,
        application_id: str = "wbp",
        name: str | None = None,
    ) -> None:
        """Open the recording and log the static data.

        Args:
            path: The ``.rrd`` file to write (parent folders are created).
            solver: The solver observed (``wbp.solver.Solver`` or anything with its attributes).
            every: Record every ``every``-th iteration (iteration numbers divisible by it), plus the last one.
            max_points: At most this many particles per part are logged per iteration (an even subsample).
            gt: Ground-truth camera-from-part poses (4x4) by object and part name; enables the ADD metrics.
            application_id: Rerun application id (the viewer groups recordings and blueprints by it).
            name: Recording name the viewer lists it by (e.g. the scene's); None: the file's name.

        Raises:
            ConfigError: ``every`` or ``max_points`` is not an integer >= 1, or ``path`` does not end in .rrd.
            OSError: ``path`` cannot be written (``wbp.io.output_file``).
        """
        check_trace_options(every, max_points)
        self.path = Path(path)
        self.every = int(every)
        self.max_points = int(max_points)
        self.gt = gt
        self.solver = solver
        self.recorded: list[int] = []
        """Iteration numbers recorded so far, in order."""
        self.seconds = 0.0
        """Host time spent recording so far (snapshots, estimate renders, logging) [s]."""
        self.render_seconds = 0.0
        """The part of ``seconds`` spent rendering the estimate's mask [s]."""
        self._last: tuple[int, float | None] | None = None
        self._closed = False

        part_object = np.asarray(solver.part_object, dtype=np.int64)
        self._object_of: list[int] = [int(o) for o in part_object]
        self._local: list[int] = []
        seen: dict[int, int] = {}
        for o in self._object_of:
            self._local.append(seen.get(o, 0))
            seen[o] = seen.get(o, 0) + 1
        esc = rr.escape_entity_path_part
        self._keys = [
            f"{esc(solver.object_names[o])}/{esc(solver.part_names[g])}"
            for g, o in enumerate(self._object_of)
        ]
        self._part_colors = part_colors(len(self._keys))
        self._centre = [
            np.asarray(solver.models[o].parts[k].center, dtype=np.float64)
            for o, k in zip(self._object_of, self._local, strict=True)
        ]
        # The solver's BVHs where it has them (no second upload of every mesh).
        self._renderer = Renderer(getattr(solver, "warp_meshes", None) or solver.part_meshes, solver.device)

        output_file(self.path, "the trace", suffix=".rrd")  # rerun's own error would not name the path
        self.rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
        try:
            self.rec.save(self.path, default_blueprint=self.blueprint())
        except RuntimeError as e:  # rerun's, for a file it cannot create
            raise OSError(f"cannot write the trace ({e})", str(self.path)) from e
        try:
            self.rec.send_recording_name(self.path.name if name is None else str(name))
            self.log_static()
            if int(getattr(solver, "iteration", -1)) == 0:
                self.log_iteration(solver, -1)
        except BaseException:
            self.close()  # the .rrd holds what was logged, complete, rather than a recording left open
            raise

    # Layout.

    def entity(self, kind: str, part: int) -> str:
        """Entity path of a global part's ``kind`` ("objects", "particles", "gt", "heat_axes", "heatmaps" or
        "metrics")."""
        key = self._keys[part]
        if kind == "heatmaps":
            return f"world/camera/heatmaps/{key}"
        if kind == "metrics":
            return f"metrics/{key}"
        return f"world/{kind}/{key}"

    def blueprint(self) -> rrb.Blueprint:
        """The default blueprint: 3D scene, camera and depth views, and the metric time series."""
        n = len(self._keys)
        parts = range(n)
        series = [
            rrb.TimeSeriesView(
                name="max log weight",
                origin="metrics",
                contents=[f"{self.entity('metrics', g)}/max_log_weight" for g in parts],
            ),
            rrb.TimeSeriesView(
                name="ESS", origin="metrics", contents=[f"{self.entity('metrics', g)}/ess" for g in parts]
            ),
        ]
        if self.gt is not None:
            series.append(
                rrb.TimeSeriesView(
                    name="ADD [m]",
                    origin="metrics",
                    contents=[f"{self.entity('metrics', g)}/add_m" for g in parts],
                )
            )
        if getattr(self.solver, "flip_buffers", None) is not None:  # the solver runs object flips
            esc = rr.escape_entity_path_part
            flips = [f"metrics/{esc(o)}/flip_{m}" for o in self.solver.object_names for m in _FLIP_METRICS]
            series.append(rrb.TimeSeriesView(name="object flips", origin="metrics", contents=flips))
        series.append(
            rrb.TimeSeriesView(name="iteration [ms]", origin="metrics", contents=["metrics/iteration_ms"])
        )
        scene = rrb.Spatial3DView(
            name="scene",
            origin="world",
            contents=["+ world/**", "- world/camera/heatmaps/**", "- world/camera/estimate_mask"],
        )
        camera = rrb.Spatial2DView(
            name="camera",
            origin="world/camera",
            contents=["+ world/camera/rgb", "+ world/camera/heatmaps/**", "+ world/camera/estimate_mask"],
        )
        depth = rrb.Spatial2DView(name="depth", origin="world/camera", contents=["+ world/camera/depth"])
        return rrb.Blueprint(
            rrb.Horizontal(
                scene, rrb.Vertical(camera, depth), rrb.Vertical(*series), column_shares=[3, 2, 2]
            ),
            rrb.TimePanel(timeline=TIMELINE),
            collapse_panels=False,
        )

    # Static data.

    def log_static(self) -> None:
        """Log the static data: view coordinates, camera, rgb, depth, heatmaps, meshes (and ground truth)."""
        solver, rec = self.solver, self.rec
        frame = solver.frame
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        info = [rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0))]
        for g, key in enumerate(self._keys):
            info.append(
                rr.AnnotationInfo(id=g + 1, label=key, color=tuple(int(c) for c in self._part_colors[g]))
            )
        rec.log("world", rr.AnnotationContext(info), static=True)

        depth = np.asarray(frame.depth, dtype=np.float32)
        valid = depth[depth > 0]
        plane = 0.5 * float(np.median(valid)) if valid.size else 0.5
        rec.log(
            "world/camera",
            rr.Pinhole(
                image_from_camera=_pixel_area_K(frame.K),
                width=frame.width,
                height=frame.height,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=plane,
            ),
            static=True,
        )
        rec.log(
            "world/camera/rgb", rr.Image(np.asarray(frame.rgb, dtype=np.uint8), draw_order=0.0), static=True
        )
        rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0), static=True)

        for g in range(len(self._keys)):
            o = self._object_of[g]
            heat = frame.heatmaps.get(solver.object_names[o], {}).get(solver.part_names[g])
            if heat is not None:
                rgba = np.empty(np.shape(heat) + (4,), dtype=np.uint8)
                rgba[..., :3] = self._part_colors[g][:3]
                rgba[..., 3] = np.round(np.clip(np.asarray(heat, dtype=np.float64), 0.0, 1.0) * 255.0)
                rec.log(
                    self.entity("heatmaps", g),
                    rr.Image(rgba, color_model="RGBA", draw_order=1.0),
                    static=True,
                )
            self._log_heat_axis(g)
            mesh = solver.part_meshes[g]
            rec.log(
                self.entity("objects", g) + "/mesh",
                self._mesh3d(mesh, tuple(int(c) for c in self._part_colors[g])),
                static=True,
            )
            gt_pose = self._gt_pose(g)
            if gt_pose is not None:
                rec.log(self.entity("gt", g), self._transform(gt_pose), static=True)
                rec.log(self.entity("gt", g) + "/mesh", self._mesh3d(mesh, _GT_COLOR), static=True)

    def _log_heat_axis(self, part: int) -> None:
        axes = getattr(self.solver, "heat_axis", None)
        if axes is None or not np.any(axes[part]):
            return
        centre = np.asarray(self.solver.heat_centre[part], dtype=np.float64)
        model = self.solver.models[self._object_of[part]]
        half = model.parts[self._local[part]].radius * np.asarray(axes[part], dtype=np.float64)
        self.rec.log(
            self.entity("heat_axes", part),
            rr.LineStrips3D(
                [np.stack([centre - half, centre + half]).astype(np.float32)],
                colors=[tuple(int(c) for c in self._part_colors[part])],
                radii=rr.Radius.ui_points(_POINT_RADIUS_UI),
            ),
            static=True,
        )

    @staticmethod
    def _mesh3d(mesh: Any, color: tuple[int, ...]) -> rr.Mesh3D:
        return rr.Mesh3D(
            vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
            triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
            vertex_normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
            albedo_factor=color,
        )

    @staticmethod
    def _transform(pose: np.ndarray) -> rr.Transform3D:
        pose = np.asarray(pose, dtype=np.float64)
        return rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3])

    def _gt_pose(self, part: int) -> np.ndarray | None:
        if self.gt is None:
            return None
        obj = self.gt.get(self.solver.object_names[self._object_of[part]], {})
        pose = obj.get(self.solver.part_names[part])
        return None if pose is None else np.asarray(pose, dtype=np.float64)

    # Per-iteration data.

    def __call__(self, solver: Any, iteration: int, iteration_ms: float | None = None) -> None:
        """Solver callback: record ``iteration`` when it is a multiple of ``every``.

        Args:
            solver: The solver (its ``snapshot()`` is taken only for recorded iterations).
            iteration: The iteration number reported by the solver.
            iteration_ms: Wall time of the iteration [ms], when known.
        """
        self._last = (int(iteration), iteration_ms)
        if int(iteration) % self.every == 0:
            self.log_iteration(solver, int(iteration), iteration_ms)
        # The flips followed this iteration: copy their results (only then, they are device arrays).
        if getattr(solver, "flip_iteration", None) == int(iteration) + 1:
            t0 = time.perf_counter()
            flip = solver.last_flip()
            self.rec.set_time(TIMELINE, sequence=int(iteration))
            esc = rr.escape_entity_path_part
            for o, name in enumerate(solver.object_names):
                for m in _FLIP_METRICS:
                    self.rec.log(f"metrics/{esc(name)}/flip_{m}", rr.Scalars(float(flip[m][o])))
            self.seconds += time.perf_counter() - t0

    def finish(self, solver: Any) -> None:
        """Record the last iteration when it was skipped (no-op when already recorded).

        The last iteration is that of the last callback; without one, the solver's last (iterations are
        numbered from 0, as the solver's callback numbers them; -1 is the initial draw, when none ran).
        """
        if self._last is not None:
            iteration, ms = self._last
        else:
            iteration, ms = int(solver.iteration) - 1, None
        if iteration not in self.recorded:
            self.log_iteration(solver, iteration, ms)

    def log_iteration(self, solver: Any, iteration: int, iteration_ms: float | None = None) -> None:
        """Record the solver's current state on the ``iteration`` timeline at ``iteration``.

        Logs each part's particles, its estimate's transform and metrics, the rendered estimate mask and the
        iteration time; before the solver's first iteration, the particles alone (the initial draw: no
        estimate or weight exists before a reweight).
        """
        if self._closed:
            raise RuntimeError(f"RerunObserver for {self.path} is closed")
        t0 = time.perf_counter()
        idx = select_particles(int(solver.config.n_particles), self.max_points)
        snap = solver.snapshot(idx)
        rec = self.rec
        rec.set_time(TIMELINE, sequence=int(iteration))
        poses = np.asarray(snap.poses)  # of the particles idx
        log_w = np.asarray(snap.log_w)
        best = np.asarray(snap.best, dtype=np.float64)
        initial = int(snap.iteration) == 0
        for g in range(len(self._keys)):
            centre = self._centre[g]
            rec.log(
                self.entity("particles", g),
                rr.Points3D(
                    (poses[g, :, :3, :3] @ centre + poses[g, :, :3, 3]).astype(np.float32),
                    colors=weight_colors(log_w[g, idx], over=log_w[g]),
                    radii=rr.components.Radius.ui_points(_POINT_RADIUS_UI),
                ),
            )
            if initial:
                continue
            rec.log(self.entity("objects", g), self._transform(best[g]))
            metrics = self.entity("metrics", g)
            rec.log(f"{metrics}/max_log_weight", rr.Scalars(float(snap.best_log_w[g])))
            rec.log(f"{metrics}/ess", rr.Scalars(float(snap.ess[g])))
            gt_pose = self._gt_pose(g)
            if gt_pose is not None:
                model = solver.models[self._object_of[g]]
                rec.log(
                    f"{metrics}/add_m", rr.Scalars(add(model.parts[self._local[g]].points, gt_pose, best[g]))
                )

        if initial:
            self.recorded.append(int(iteration))
            self.seconds += time.perf_counter() - t0
            return
        frame = solver.frame
        t1 = time.perf_counter()
        result = self._renderer.render(best, np.asarray(frame.K, dtype=np.float64), frame.width, frame.height)
        label = _host(result.label).reshape(frame.height, frame.width).astype(np.int64)
        self.render_seconds += time.perf_counter() - t1
        dtype = np.uint8 if len(self._keys) < 255 else np.uint16
        mask = np.where(label >= 0, label + 1, 0).astype(dtype)
        rec.log("world/camera/estimate_mask", rr.SegmentationImage(mask, opacity=0.5, draw_order=2.0))
        if iteration_ms is not None and math.isfinite(float(iteration_ms)):
            rec.log("metrics/iteration_ms", rr.Scalars(float(iteration_ms)))
        self.recorded.append(int(iteration))
        self.seconds += time.perf_counter() - t0

    # File.

    def close(self) -> None:
        """Flush everything logged and complete the ``.rrd`` file (footer included). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self) -> RerunObserver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc_type is None and not self._closed:
                self.finish(self.solver)
        finally:
            self.close()
