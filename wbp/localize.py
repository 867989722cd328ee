"""Localising a scene end to end: method variants, one batched solve, error tables.

This is the layer the command line and the evaluation share: it maps the paper's method names to solver
switches, runs one ``Solver`` over every object of a scene (optionally recording a Rerun trace, which is
imported only then), and turns estimates and ground truth into ADD / ADD-S rows.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path

import numpy as np
import warp as wp

from . import metrics
from .checks import joint_notes, scene_notes
from .io import check_trace_options, estimate_field, output_file, validate_scene
from .model import ObjectModel
from .solver import STAGES, Estimate, Solver, available_device
from .types import TRACE_POINTS, Config, Scene, SceneWarning, WbpError

__all__ = [
    "METHODS",
    "PASS_THRESHOLD",
    "LocalizeResult",
    "default_device",
    "error_rows",
    "format_error_table",
    "format_profile",
    "localize",
    "method_config",
    "partial_trace",
]

METHODS = ("MP+RGB-D", "MP+RGB", "MP+RGB-D+Aug", "Parts-PF")
"""Solver variants by their names in the paper (DRN+ICP and MP+RGB+ICP add ICP; see ``wbp.eval``)."""

RGB_FLIP_EVERY = 10
"""Object-flip period of MP+RGB: without the depth term the unary is nearly flat along the viewing ray,
and flips every 3 iterations (the default, chosen on MP+RGB-D) measured +0.34 ± 0.20 cm mean ADD against
every 10 on 110 CPU benchmark instances (benchmarks/ACCURACY.md)."""

PASS_THRESHOLD = 0.04
"""ADD [m] under which an object counts as localised (the paper's 4 cm)."""


def default_device() -> str:
    """``cuda:0`` when Warp sees a CUDA device, else ``cpu``."""
    return "cuda:0" if wp.is_cuda_available() else "cpu"


def method_config(method: str, base: Config | None = None, iterations: int | None = None) -> Config:
    """The configuration of one of the paper's variants (``METHODS``), built on ``base``.

    Parts-PF: independent particle filters (no messages), 85 iterations as in the paper unless ``base``
    sets another count; MP+RGB: no depth term, object flips every ``RGB_FLIP_EVERY`` iterations unless
    ``base`` sets another period; MP+RGB-D+Aug: with augmentation. ``iterations``, when given, is the count
    for every method (a ``base`` at the default count cannot say "100 for Parts-PF too").
    """
    base = base or Config()
    if iterations is not None:
        return dataclasses.replace(method_config(method, base), n_iterations=iterations)
    if method == "MP+RGB-D":
        return dataclasses.replace(base)
    if method == "MP+RGB":
        every = base.object_flip_every
        if every == Config.object_flip_every:
            every = RGB_FLIP_EVERY
        return dataclasses.replace(base, use_depth=False, object_flip_every=every)
    if method == "MP+RGB-D+Aug":
        return dataclasses.replace(base, use_augmentation=True)
    if method == "Parts-PF":
        iterations = 85 if base.n_iterations == Config.n_iterations else base.n_iterations
        return dataclasses.replace(base, use_messages=False, n_iterations=iterations)
    raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


@dataclasses.dataclass
class LocalizeResult:
    """What one batched solve of a scene produced."""

    estimates: dict[str, Estimate]
    """Estimate by object name."""
    seconds: float
    """Wall time of the iterations (device synchronised), initialisation excluded."""
    init_seconds: float
    """Wall time of building the solver (uploads, BVHs, initial particles)."""
    iterations: int
    """Iterations run."""
    profile: dict[str, float] | None = None
    """Median milliseconds per stage over the profiled iterations (``profile=True``): extra iterations run
    after the solve, so on particles that have converged (on the CPU some 10 % cheaper than the solve's
    first iterations)."""
    profile_iterations: int = 0
    """The extra iterations profiled after the solve."""
    profile_seconds: float = 0.0
    """Their wall time (not in ``seconds``)."""
    graph: bool = False
    """Whether the iterations replayed a captured CUDA graph."""
    capture_seconds: float | None = None
    """Time to capture the CUDA graphs (the iteration's and the object flips'), when any was captured."""
    trace_seconds: float | None = None
    """The part of ``seconds`` spent recording the trace, when one was written."""
    trace_render_seconds: float | None = None
    """The part of ``trace_seconds`` spent rendering the estimate's mask."""
    trace_iterations: int = 0
    """Iterations recorded in the trace (the initial draw, recorded besides, not counted)."""
    compiled_modules: int = 0
    """Warp modules compiled into the kernel cache during the iterations (first use of these kernels on this
    install, or of these settings): their compile time is in ``seconds`` (on the CPU, where no graph capture
    loads them before; 8 s of a fresh install's first demo)."""
    notes: list[str] = dataclasses.field(default_factory=list)
    """``wbp.checks``' notes on the scene (before the solve) and on the estimates (after it)."""


def partial_trace(trace: Path) -> Path:
    """Where ``localize`` leaves the trace of a run that stopped before its end (Ctrl-C, a failure):
    ``<name>.partial.rrd`` beside ``trace``, which the viewer opens as any other; a complete run's replaces
    nothing of it, and ``trace`` itself is never a partial one."""
    return trace.with_name(f"{trace.stem}.partial.rrd")


def _cached_modules() -> set[str]:
    """The compiled modules in Warp's kernel cache: its ``wp_<module>_<hash>`` folders (the files inside
    them, the .cpp, .o and .meta of one module, are not modules)."""
    root = wp.config.kernel_cache_dir
    if not root or not Path(root).is_dir():
        return set()
    return {p.name for p in Path(root).glob("wp_*") if p.is_dir()}


def _warn(notes: list[str], warn: bool) -> None:
    for note in notes if warn else ():
        warnings.warn(note, SceneWarning, stacklevel=3)  # at localize()'s caller


def localize(
    scene: Scene,
    models: dict[str, ObjectModel],
    config: Config | None,
    device: str,
    trace: str | Path | None = None,
    trace_every: int | None = None,
    trace_points: int = TRACE_POINTS,
    trace_name: str | None = None,
    progress: bool = False,
    profile: bool = False,
    warn: bool = True,
) -> LocalizeResult:
    """Localise every object of ``scene`` in one solver.

    Args:
        scene: The scene (frame with heatmaps, objects, optional gt).
        models: Object model by object name (``wbp.io.load_scene_models``), one for every object.
        config: Solver settings (None: the defaults).
        device: Warp device.
        trace: Write a Rerun recording to this ``.rrd`` path (imports ``wbp.viz`` and rerun only then; the
            path and the trace options are checked before the solver is set up).
        trace_every: Record every k-th iteration (and the initial draw and the last); None: every
            ``n_iterations // 50`` (at least every one): 50 to 99 of them.
        trace_points: Cap on particles drawn per part and iteration.
        trace_name: The recording's name in the viewer; None: the trace file's name.
        progress: Show a progress bar.
        profile: After the timed run, time ``min(20, iterations)`` extra iterations stage by stage (at least
            one object-flip period when the solver runs flips), the flips apart (``object_flip``, per call).
        warn: Issue ``wbp.checks``' notes on the scene and the estimates as ``SceneWarning`` (they are in the
            result's ``notes`` either way; ``wbp localize`` prints its own).

    Returns:
        Estimates, timings and the optional per-stage profile.

    Raises:
        SceneError: The scene's frame is malformed (``Frame.check``), an object has no model or a heatmap
            names a part its model lacks (``wbp.io.validate_scene``), or ``device`` is not available.
        ConfigError: ``trace`` does not end in .rrd, or ``trace_every`` / ``trace_points`` is no integer >= 1.
        OSError: ``trace`` is a folder or cannot be written (``wbp.io.output_file``).
        WbpError: The Rerun SDK does not import (with ``trace``).
    """
    config = Config() if config is None else config
    device = available_device(device)
    scene.frame.check()  # first: validate_scene and the notes read the heatmaps as the dicts it checks
    validate_scene(scene, models)
    notes = scene_notes(scene, models, config)
    _warn(notes, warn)
    names = [o.name for o in scene.objects]
    if trace is not None:  # before the set-up, which a broken install or a bad path would otherwise waste
        trace = output_file(trace, "the trace", suffix=".rrd")
        partial_trace(trace).unlink(missing_ok=True)  # an earlier stopped run's
        every = max(1, config.n_iterations // 50) if trace_every is None else trace_every
        check_trace_options(every, trace_points)
        try:
            from .viz import RerunObserver  # rerun stays off the solver's import path
        except ImportError as e:
            missing = (e.name or "rerun").split(".")[0]
            needs = "the Rerun SDK (pip install rerun-sdk)" if missing == "rerun" else missing
            raise WbpError(f"a trace needs {needs}: {e}") from e
    t0 = time.perf_counter()
    solver = Solver([models[n] for n in names], scene.frame, config, device, object_names=names)
    wp.synchronize_device(solver.device)
    init_s = time.perf_counter() - t0
    observer = None
    if trace is not None:
        observer = RerunObserver(
            trace, solver, every=every, max_points=trace_points, gt=scene.gt, name=trace_name
        )
    done = False
    try:
        cached = _cached_modules()
        t0 = time.perf_counter()
        estimates = solver.run(config.n_iterations, callback=observer, progress=progress)
        seconds = time.perf_counter() - t0
        compiled = len(_cached_modules() - cached)
        if observer is not None:
            observer.finish(solver)
        done = True
    finally:
        if observer is not None:
            observer.close()
            if not done:  # Ctrl-C or a failure: the trace up to it, named as partial
                trace.replace(partial_trace(trace))
    estimate_notes = joint_notes(estimates)
    _warn(estimate_notes, warn)
    notes += estimate_notes
    stages, n, profile_s = None, 0, 0.0
    if profile:
        n = min(20, max(1, config.n_iterations))
        if solver.flip_buffers is not None:  # at least one call of the flips
            n = max(n, config.object_flip_every)
        t0 = time.perf_counter()
        rows = [solver.step_profiled() for _ in range(n)]
        profile_s = time.perf_counter() - t0
        stages = {k: float(np.median([r[k] for r in rows])) for k in (*STAGES, "total")}
        flips = [r["object_flip"] for r in rows if "object_flip" in r]
        if flips:
            stages["object_flip"] = float(np.median(flips))
    return LocalizeResult(
        estimates=estimates,
        seconds=seconds,
        init_seconds=init_s,
        iterations=config.n_iterations,
        profile=stages,
        graph=solver.use_graph,
        capture_seconds=(
            None if solver.capture_s is None else solver.capture_s + (solver.flip_capture_s or 0.0)
        ),
        compiled_modules=compiled,
        profile_iterations=n,
        profile_seconds=profile_s,
        trace_seconds=None if observer is None else observer.seconds,
        trace_render_seconds=None if observer is None else observer.render_seconds,
        trace_iterations=0 if observer is None else sum(i >= 0 for i in observer.recorded),
        notes=notes,
    )


def error_rows(
    scene: Scene, models: dict[str, ObjectModel], estimates: dict[str, Estimate]
) -> list[dict[str, float | str | bool]]:
    """One row per object with ground truth: ADD and ADD-S [m] over all of its parts, and pass at 4 cm.
    ``estimates``: ``Estimate`` by object name, or ``wbp.io.read_estimate``'s dicts (an estimate.json)."""
    rows = []
    for obj in scene.objects:
        if scene.gt is None or obj.name not in scene.gt:
            continue
        parts = estimate_field(estimates[obj.name], "parts")
        err = metrics.object_errors(models[obj.name], scene.gt[obj.name], parts)
        rows.append(
            {
                "object": obj.name,
                "add": err["object"]["add"],
                "add_s": err["object"]["add_s"],
                "pass": err["object"]["add"] < PASS_THRESHOLD,
                "parts": {p: e["add"] for p, e in err["parts"].items()},
            }
        )
    return rows


def format_error_table(rows: list[dict]) -> str:
    """A plain-text table of ``error_rows`` (cm), with the mean and the pass rate as the last line (no time
    column: every object is solved in the one batched solve, whose time the run's summary line gives)."""
    lines = [f"{'object':<18} {'ADD cm':>7} {'ADD-S cm':>9} {'<4 cm':>6}"]
    for r in rows:
        ok = "yes" if r["pass"] else "no"
        lines.append(f"{r['object']:<18} {100 * r['add']:7.2f} {100 * r['add_s']:9.2f} {ok:>6}")
    if rows:
        add = np.mean([r["add"] for r in rows])
        adds = np.mean([r["add_s"] for r in rows])
        rate = np.mean([r["pass"] for r in rows])
        lines.append(f"{'mean':<18} {100 * add:7.2f} {100 * adds:9.2f} {rate:6.2f}")
    return "\n".join(lines)


def format_profile(
    profile: dict[str, float],
    n_parts: int,
    n_particles: int,
    flip_every: int = 0,
    iterations: int = 0,
    seconds: float = 0.0,
) -> str:
    """The per-stage breakdown (median ms per iteration) as text; ``object_flip`` (ms per call, every
    ``flip_every`` iterations) on a line of its own, amortised; ``iterations`` (when given) the extra
    iterations after the solve it was timed on, and their ``seconds``."""
    total = profile.get("total", sum(v for k, v in profile.items() if k in STAGES))
    over = (
        f" of {iterations} extra iterations after the solve, {seconds:.2f} s, each stage synchronised"
        if iterations
        else ""
    )
    lines = [f"per-iteration profile ({n_parts} parts x {n_particles} particles), median ms{over}:"]
    for k, v in profile.items():
        if k in ("total", "object_flip"):
            continue
        share = 100 * v / total if total > 0 else 0.0
        lines.append(f"  {k:<10} {v:9.3f}  {share:5.1f}%")
    lines.append(f"  {'total':<10} {total:9.3f}")
    flip = profile.get("object_flip")
    if flip is not None and flip_every > 0:
        lines.append(
            f"  object flips {flip:.3f} ms per call, every {flip_every} iterations: "
            f"{total + flip / flip_every:.3f} ms per iteration with them"
        )
    return "\n".join(lines)
