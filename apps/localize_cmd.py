"""``wbp demo`` and ``wbp localize``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wbp.apps.cli import check_config_items
from wbp.io import load_scene_models, output_file, read_scene, validate_scene, write_estimate
from wbp.localize import (
    available_device,
    default_device,
    error_rows,
    format_error_table,
    format_profile,
    localize,
    method_config,
)
from wbp.types import Config, SceneError

# On CPU the demo and localize use fewer particles, iterations and rays (the run reports print them) so that a
# scene takes seconds to a minute on two cores; --particles, --iterations and --config override.
CPU_DEFAULTS = {"n_particles": 150, "n_iterations": 60, "max_rays": 16}


def _config(args: argparse.Namespace | LocalizeJob, device: str) -> Config:
    check_config_items(args.config)
    base = Config(seed=args.seed)
    if device.startswith("cpu"):
        base = dataclasses.replace(base, **CPU_DEFAULTS)
    if args.particles is not None:
        base = dataclasses.replace(base, n_particles=args.particles)
    return method_config(args.method, base, args.iterations).with_overrides(args.config)


def _device(args: argparse.Namespace) -> str:
    return available_device(args.device or default_device())


def _solve_and_report(scene, models, config: Config, device: str, trace: Path | None, profile: bool):
    """``localize`` the scene (a progress bar on a terminal), print the run's report, return the result."""
    result = localize(
        scene, models, config, device, trace=trace, progress=sys.stderr.isatty(), profile=profile
    )
    _report(result, scene, models, config, device, sum(len(m.parts) for m in models.values()))
    return result


def _report(result, scene, models, config: Config, device: str, n_parts: int) -> None:
    rows = error_rows(scene, models, result.estimates)
    if rows:
        print(format_error_table(rows, result.seconds))
    per_it = f", {1e3 * result.seconds / result.iterations:.2f} ms/iteration" if result.iterations else ""
    graph = "CUDA graph" if result.graph else "eager launches"
    print(
        f"{len(scene.objects)} objects, {n_parts} parts x {config.n_particles} particles, "
        f"{result.iterations} iterations, {rays_label(config)} on {device} ({graph}), seed {config.seed}: "
        f"{result.seconds:.2f} s{per_it}; set-up {result.init_seconds:.2f} s"
        + (f", graph capture {result.capture_seconds * 1e3:.1f} ms" if result.capture_seconds else "")
    )
    if result.trace_seconds is not None and result.trace_iterations:
        n = result.trace_iterations
        per, render = (1e3 * t / n for t in (result.trace_seconds, result.trace_render_seconds))
        print(
            f"of which the trace {result.trace_seconds:.2f} s: {n} iterations recorded, "
            f"{per:.1f} ms each ({render:.1f} ms rendering the estimate's mask)"
        )
    if result.profile:
        print(format_profile(result.profile, n_parts, config.n_particles, config.object_flip_every))


OUTPUTS = ("estimate.json", "trace.rrd")
"""What ``wbp localize`` writes into a scene's output folder."""


def clear_outputs(out: Path) -> None:
    """Remove an earlier run's ``OUTPUTS`` from a scene's output folder before this run: a scene that fails
    must not leave the last run's estimate looking like this one's.

    Raises:
        SceneError: ``out`` exists and is no folder (checked here, before the scene is read and solved).
    """
    if out.exists() and not out.is_dir():
        raise SceneError(f"--out {out}: is a file, not a folder to write into")
    for name in OUTPUTS:
        path = out / name
        if path.is_file() or path.is_symlink():
            path.unlink()


def rays_label(config: Config) -> str:
    """The unary's ray budget per particle and part, as the run reports print it."""
    s = config.max_rays
    return f"about {s}x{s} rays per part" if s > 0 else "a ray per pixel"


def _is_batch(folder: Path) -> bool:
    """A folder without camera.json whose subfolders hold scenes (camera.json) is a batch."""
    return folder.is_dir() and not (folder / "camera.json").exists() and bool(_batch_scenes(folder))


def _batch_scenes(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and (p / "camera.json").exists())


@dataclasses.dataclass
class LocalizeJob:
    """One scene of a batch ``wbp localize`` (picklable: it travels to worker processes and Ray tasks)."""

    scene: str
    """The scene folder."""
    out: str
    """Its output folder (``OUT/<scene name>``)."""
    method: str
    """Solver variant (``wbp.localize.METHODS``)."""
    seed: int
    """Random seed."""
    particles: int | None
    """Particles per part; None: the default of the device."""
    iterations: int | None
    """Iterations; None: the default of the device."""
    trace: bool = False
    """Also write ``trace.rrd``."""
    heatmaps: str = "auto"
    """``fill_heatmaps`` mode: "auto" or "learned"."""
    seg_weights: str | None = None
    """Segmentation weights for learned heatmaps; None: the shipped ones."""
    config: tuple[str, ...] = ()
    """``--config NAME=VALUE`` overrides of the solver settings."""


def missing_part_heatmaps(scene, models) -> list[str]:
    """One line per object with heatmaps for some of its parts but not all: the parts without, which count
    as having no heat (``Solver``); an object with none at all gets the network's (``fill_heatmaps``)."""
    lines = []
    for o in scene.objects:
        given = scene.frame.heatmaps.get(o.name)
        if not given:
            continue
        missing = [p for p in models[o.name].part_names if p not in given]
        if missing:
            parts = ", ".join(missing)
            lines.append(f"heatmaps/{o.name}: no heatmap for part(s) {parts}; they count as having no heat")
    return lines


SATURATED_SHARE = 0.5
"""A part heatmap above ``init_heat_threshold`` on more than this share of the image gets a note (inverted, or
saturated: no tool fills half the frame)."""


def weak_heatmaps(scene, config: Config) -> list[str]:
    """Notes on heatmaps that are unlikely to be what they should: an object none of whose heatmaps has a
    pixel above ``config.init_heat_threshold`` (its particles start around the image centre; a peak of 1/255
    is named as a 0/1 mask saved as a PNG, heatmaps being 255 = 1.0), and a heatmap above the threshold on
    most of the image (``SATURATED_SHARE``). One part without heat is no note: a hidden part has none, and
    it starts through its joints from a neighbour with heat."""
    threshold = config.init_heat_threshold
    lines = []
    for o in scene.objects:
        maps = scene.frame.heatmaps.get(o.name)
        if not maps:
            continue
        peaks = {part: float(np.max(h, initial=0.0)) for part, h in maps.items()}
        hint = ", a 0/1 mask? heatmaps are 255 = 1.0" if 0 < max(peaks.values()) <= 1.5 / 255 else ""
        if max(peaks.values()) <= threshold:
            lines.append(
                f"heatmaps/{o.name}: no pixel above init_heat_threshold {threshold} (peak "
                f"{max(peaks.values()):.3g}{hint}); its particles start around the image centre"
            )
            continue
        for part, h in maps.items():
            share = float(np.mean(h > threshold))
            if share > SATURATED_SHARE:
                lines.append(
                    f"heatmaps/{o.name}/{part}.png: above init_heat_threshold {threshold} on "
                    f"{100 * share:.0f} % of the image: an inverted or saturated heatmap? (255: part here)"
                )
    return lines


SCALE_RANGE = (0.4, 3.0)
"""The median over a scene's objects of ``heat_scale`` outside this range gets a note (measured on 48
synthetic scenes of the eight tools at 160x120, uncluttered and cluttered: medians 0.68-1.69)."""
OBJECT_SCALE_RANGE = (0.1, 20.0)
"""An object whose ``heat_scale`` over the scene's median is outside this range gets a note (on those scenes:
0.42-5.84; heat that leaks onto look-alike tools widens it)."""


def heat_scale(scene, model, name: str, threshold: float) -> float | None:
    """How large an object's heat looks against its model: the extent of its heat pixels (above ``threshold``,
    2nd to 98th percentile along x and y, the diagonal) back-projected at their median depth, over the
    diagonal of the model's points at joint values 0. About 1 when depth_scale, K and the mesh units agree;
    a depth in the wrong unit or a mesh in millimetres moves it by the factor. None with under 10 heat
    pixels with depth."""
    maps = scene.frame.heatmaps.get(name)
    if not maps:
        return None
    mask = np.max(np.stack(list(maps.values())), axis=0) > threshold
    depth = scene.frame.depth[mask]
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if depth.size < 10:
        return None
    v, u = np.nonzero(mask)
    extent_px = float(np.hypot(*(np.percentile(a, 98) - np.percentile(a, 2) + 1.0 for a in (u, v))))
    K = scene.frame.K
    extent_m = extent_px * float(np.median(depth)) / float(np.sqrt(K[0, 0] * K[1, 1]))
    poses = model.part_poses(np.eye(4))
    points = np.concatenate([p.points @ poses[p.name][:3, :3].T + poses[p.name][:3, 3] for p in model.parts])
    size = float(np.linalg.norm(np.percentile(points, 98, axis=0) - np.percentile(points, 2, axis=0)))
    return extent_m / size if size > 0 else None


def scale_notes(scene, models, config: Config) -> list[str]:
    """Notes when the objects' heat, back-projected at the observed depth, is far larger or smaller than their
    models (``heat_scale``): one for the scene when the median over its objects is out of ``SCALE_RANGE``
    (a depth_scale or K off by a factor moves every object), and one per object that differs from that
    median by a factor out of ``OBJECT_SCALE_RANGE`` (a mesh in millimetres moves only its own)."""
    threshold = config.init_heat_threshold
    scales = {o.name: heat_scale(scene, models[o.name], o.name, threshold) for o in scene.objects}
    scales = {name: r for name, r in scales.items() if r is not None}
    if not scales:
        return []
    median = float(np.median(list(scales.values())))
    notes = []
    lo, hi = SCALE_RANGE
    if not lo <= median <= hi:
        notes.append(
            f"camera.json: the objects' heat, back-projected at the observed depth, is {median:.2g} times "
            f"the size of their models (median of {len(scales)}; about 1 expected): check depth_scale, K and "
            "the meshes' units"
        )
    lo, hi = OBJECT_SCALE_RANGE
    notes += [
        f"objects.json: {name}'s heat, back-projected at the observed depth, is {r:.2g} times the size of "
        f"its model, {r / median:.2g} times the median of the scene's objects: check its URDF's mesh units "
        "(<mesh scale>) and its heatmaps"
        for name, r in scales.items()
        if not lo <= r / median <= hi
    ]
    return notes


JOINT_RESIDUAL_NOTE = 0.03
"""An estimate whose parts break a joint by more than this translation [m] gets a note (``Estimate.
joint_residuals``; on cluttered synthetic scenes the estimates stay within about 1 cm of their joints unless
a part is off. Rotation is left out: a part round about its axis, a screwdriver's tip, breaks its joint's
rotation by any roll and looks the same)."""


def joint_notes(estimates) -> list[str]:
    """One line per object whose part estimates break a joint by more than ``JOINT_RESIDUAL_NOTE``: at least
    one of its parts is then likely wrong (the estimate of each part is its own particles' best)."""
    lines = []
    for name, e in estimates.items():
        if not e.joint_residuals:
            continue
        j = max(e.joint_residuals, key=lambda k: e.joint_residuals[k][0])
        dt = e.joint_residuals[j][0]
        if dt > JOINT_RESIDUAL_NOTE:
            lines.append(
                f"estimate of {name}: its parts lie {100 * dt:.1f} cm from where joint {j} puts them: at "
                "least one part is likely wrong (joint_residuals in estimate.json)"
            )
    return lines


DEPTH_RANGE_M = (0.05, 20.0)
"""Median depths outside this range [m] get a note: likely a wrong ``depth_scale`` (mm read as m or back)."""


def depth_notes(scene) -> list[str]:
    """Notes on the frame's depth and camera: no depth reading at all; a median reading outside
    ``DEPTH_RANGE_M`` (a tabletop RGB-D camera sees 0.2 to 5 m; depth in millimetres read with
    ``depth_scale`` 1 puts the table hundreds of metres away, and every estimate with it); readings at the
    uint16 maximum (65535, which some drivers write for no depth, and which reads as 65535 x depth_scale
    metres); and a principal point outside the image (a K for another resolution, or a crop's)."""
    notes = []
    f = scene.frame
    h, w = f.depth.shape
    cx, cy = float(f.K[0, 2]), float(f.K[1, 2])
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        notes.append(
            f"camera.json: principal point ({cx:.1f}, {cy:.1f}) outside the {w}x{h} image: is K for another "
            "resolution? (scale fx, fy, cx + 0.5 and cy + 0.5 with the image)"
        )
    depth = f.depth
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return [
            *notes,
            "depth.png: no depth reading (all 0): the depth terms and the pixel proposals have nothing",
        ]
    saturated = int(np.count_nonzero(np.isclose(valid, np.float32(65535 * scene.depth_scale), rtol=1e-6)))
    if saturated:
        notes.append(
            f"depth.png: {saturated} pixel(s) ({100 * saturated / depth.size:.2g} %) at 65535, the uint16 "
            f"maximum, read as {65535 * scene.depth_scale:.6g} m: if they mean no depth, write 0 there"
        )
    median = float(np.median(valid))
    lo, hi = DEPTH_RANGE_M
    if not lo <= median <= hi:
        notes.append(
            f"depth.png: median depth {median:.3g} m, outside {lo}-{hi} m: check depth_scale in camera.json "
            "(metres per depth.png unit; 0.001 for millimetres)"
        )
    return notes


def input_notes(scene, models, heatmaps: str) -> list[str]:
    """The notes on a scene as read, before the network fills in any heatmap: its depth and camera
    (``depth_notes``) and, with ``heatmaps="auto"``, the parts an object's heatmaps leave out."""
    return depth_notes(scene) + (missing_part_heatmaps(scene, models) if heatmaps == "auto" else [])


def heatmap_notes(scene, models, config: Config) -> list[str]:
    """The notes on the heatmaps the solve will use: ``weak_heatmaps`` and ``scale_notes``."""
    return weak_heatmaps(scene, config) + scale_notes(scene, models, config)


def localize_job(job: LocalizeJob, device: str) -> dict:
    """Localise one scene folder of a batch on ``device`` and write its estimate.json (worker side).

    Args:
        job: The scene and the run options.
        device: Warp device of this worker.

    Returns:
        ``{"objects", "seconds", "iterations", "particles", "seed", "rays", "rows", "notes"}``: object count,
        solve time [s], iterations, particles per part, solver seed, ``rays_label``, the ``error_rows`` when
        the scene has ground truth, and the notes on its input and on its estimate.

    Raises:
        SceneError: The scene folder is malformed, or it lacks heatmaps that the network cannot give.
    """
    config = _config(job, device)
    clear_outputs(Path(job.out))
    scene = read_scene(job.scene)
    models = load_scene_models(scene)
    validate_scene(scene, models, job.scene)
    notes = input_notes(scene, models, job.heatmaps)
    learned = _needs_network(scene, job.heatmaps)
    scene = fill_heatmaps(scene, models, job.scene, job.heatmaps, job.seg_weights, device, quiet=True)
    if learned:
        notes.append(f"heatmaps of {', '.join(learned)} from the segmentation network")
    notes += heatmap_notes(scene, models, config)
    out = Path(job.out)
    out.mkdir(parents=True, exist_ok=True)
    trace = out / "trace.rrd" if job.trace else None
    result = localize(scene, models, config, device, trace=trace)
    write_estimate(out / "estimate.json", result.estimates)
    notes += joint_notes(result.estimates)
    return {
        "objects": len(scene.objects),
        "seconds": result.seconds,
        "iterations": result.iterations,
        "particles": config.n_particles,
        "seed": config.seed,
        "rays": rays_label(config),
        "rows": error_rows(scene, models, result.estimates),
        "notes": notes,
    }


def _needs_network(scene, heatmaps: str) -> list[str]:
    """The objects ``fill_heatmaps`` gives learned heatmaps."""
    if heatmaps == "learned":
        return [o.name for o in scene.objects]
    return [o.name for o in scene.objects if o.name not in scene.frame.heatmaps]


def fill_heatmaps(
    scene, models, folder, heatmaps: str, weights: str | None, device: str, quiet: bool = False
):
    """The scene with learned heatmaps (``wbp.seg``) for its objects that have none (``heatmaps="auto"``) or
    for every object (``"learned"``).

    Args:
        scene: The scene read from ``folder``.
        models: Its object models by instance name.
        folder: The scene folder (for messages).
        heatmaps: ``"auto"`` or ``"learned"``.
        weights: Segmentation weights file; None takes the shipped ones.
        device: Warp device; the network runs on the matching CUDA device when torch sees it, else the CPU.
        quiet: Do not print which objects got learned heatmaps.

    Returns:
        The scene, its frame's heatmaps completed.

    Raises:
        SceneError: Heatmaps are needed but there are no weights, or an object is a tool the network does not
            know.
    """
    todo = _needs_network(scene, heatmaps)
    if not todo:
        return scene
    from wbp.seg import WEIGHTS_PATH, learned_heatmaps, torch_device

    where = Path(weights) if weights else WEIGHTS_PATH
    why = (
        f"{Path(folder) / 'heatmaps'}: no heatmaps for {', '.join(todo)}"
        if heatmaps == "auto"
        else f"{folder}: --heatmaps learned"
    )
    tdev = torch_device(device)
    try:
        heat = learned_heatmaps(scene.frame.rgb, {n: models[n] for n in todo}, weights, tdev)
    except FileNotFoundError:
        raise SceneError(
            f"{why}, and no segmentation weights at {where} to compute them (train them with "
            "`wbp train-seg`, or give heatmaps/<object>/<part>.png)"
        ) from None
    except ValueError as e:
        raise SceneError(f"{why}: {e}") from None
    if not quiet:
        print(
            f"heatmaps: {', '.join(todo)} from the segmentation network ({where.name}, {tdev})",
            file=sys.stderr,
        )
    frame = dataclasses.replace(scene.frame, heatmaps={**scene.frame.heatmaps, **heat})
    return dataclasses.replace(scene, frame=frame)


def _devices(args: argparse.Namespace) -> list[str] | None:
    from wbp.distributed import parse_devices

    try:
        devices = parse_devices(getattr(args, "devices", None))
    except ValueError as e:
        raise SceneError(str(e)) from None
    if devices and getattr(args, "device", None):
        raise SceneError("give --device or --devices, not both")
    return devices


def run_localize_batch(args: argparse.Namespace) -> int:
    """Localise every scene folder under ``args.scene`` into OUT/<scene>/estimate.json; print a summary.

    Scenes run in process on ``--device``, one worker process per ``--devices`` entry, or as Ray tasks
    (``--ray``). A scene that fails is reported after the others completed.

    Returns:
        0 when every scene succeeded, 2 when any failed.
    """
    from wbp.distributed import map_scenes, summarize

    folder = Path(args.scene)
    devices = _devices(args)
    ray_address = getattr(args, "ray", None)
    if devices is None and (ray_address is None or getattr(args, "device", None)):
        # In process on --device; with --ray, --device gives the tasks' kind of device (else the cluster's
        # GPUs when it has any).
        devices = [_device(args)]
    for d in devices or []:
        available_device(d)  # an absent device fails here, not in every worker's item
    if args.profile:
        raise SceneError("--profile times one scene: give a scene folder, not a folder of scenes")
    for d in devices or ["cpu"]:
        _config(args, d)  # a bad --config fails here, before any scene loads
    skipped = [p.name for p in sorted(folder.iterdir()) if p.is_dir() and not (p / "camera.json").exists()]
    if skipped:
        print(f"note: {folder}: skipped {len(skipped)} folder(s) without camera.json: {', '.join(skipped)}")
    out = Path(args.out)
    jobs = [
        LocalizeJob(
            scene=str(s),
            out=str(out / s.name),
            method=args.method,
            seed=args.seed,
            particles=args.particles,
            iterations=args.iterations,
            trace=args.trace,
            heatmaps=args.heatmaps,
            seg_weights=args.seg_weights,
            config=tuple(args.config),
        )
        for s in _batch_scenes(folder)
    ]
    start = time.perf_counter()
    finished = 0

    def report(r) -> None:  # each scene's line as it finishes (a long batch under a job scheduler shows it)
        nonlocal finished
        finished += 1
        head = f"[{finished}/{len(jobs)}] {Path(r.item.scene).name}"
        if not r.ok:
            lines = [f"{head}: FAILED on {r.device}: {r.one_line()}"]
        else:
            v = r.value
            add = ""
            if v["rows"]:
                mean = sum(x["add"] for x in v["rows"]) / len(v["rows"])
                rate = sum(bool(x["pass"]) for x in v["rows"]) / len(v["rows"])
                add = f", mean ADD {100 * mean:.2f} cm, pass {rate:.2f}"
            run = f"{v['particles']} particles, {v['iterations']} iterations, {v['rays']}, seed {v['seed']}"
            lines = [f"{head}: ok, {v['objects']} objects on {r.device} ({run}), {r.seconds:.2f} s{add}"]
            lines += [f"  note: {line}" for line in v["notes"]]
        for line in lines:
            tqdm.write(line)  # above the progress bar, when there is one
        sys.stdout.flush()

    results = map_scenes(
        localize_job, jobs, devices, ray_address, progress=sys.stderr.isatty(), on_result=report
    )
    seconds = time.perf_counter() - start
    where = f"ray {ray_address}" if ray_address else ", ".join(devices or [])
    print(f"wbp localize: {len(results)} scenes on {where}: " + summarize(results, seconds, _scene_name))
    ok = sum(r.ok for r in results)
    print(
        f"wrote {out}/<scene>/estimate.json of {ok} scene(s)"
        + (f"; {len(results) - ok} failed" if ok < len(results) else "")
    )
    return 0 if all(r.ok for r in results) else 2


def _scene_name(job: LocalizeJob) -> str:
    return Path(job.scene).name


def run_localize(args: argparse.Namespace) -> int:
    """Localise the objects of a scene folder and write OUT/estimate.json (and OUT/trace.rrd).

    When the folder holds scene folders instead (no camera.json of its own), runs ``run_localize_batch``.
    """
    if _is_batch(Path(args.scene)):
        return run_localize_batch(args)
    devices = _devices(args)
    if getattr(args, "ray", None):
        raise SceneError("--ray runs a folder of scenes; one scene runs here (give --device)")
    if devices:
        if len(devices) > 1:
            raise SceneError(f"--devices {','.join(devices)}: one scene runs on one device (give --device)")
        args.device = devices[0]
    device = _device(args)
    config = _config(args, device)
    folder = Path(args.scene)
    if folder.is_dir() and not (folder / "camera.json").exists():
        raise SceneError(
            f"{folder}: no camera.json, nor a subfolder with one: neither a scene folder nor a folder of "
            "scene folders (README, 'Scene folders')"
        )
    clear_outputs(Path(args.out))
    scene = read_scene(args.scene)
    models = load_scene_models(scene)
    validate_scene(scene, models, args.scene)
    for line in input_notes(scene, models, args.heatmaps):
        print(f"note: {Path(args.scene) / line}", file=sys.stderr)
    if args.seg_weights and not _needs_network(scene, args.heatmaps):
        unused = f"--seg-weights {args.seg_weights} unused: every object has heatmaps of its own"
        print(f"note: {unused} (give --heatmaps learned to replace them)", file=sys.stderr)
    scene = fill_heatmaps(scene, models, args.scene, args.heatmaps, args.seg_weights, device)
    for line in heatmap_notes(scene, models, config):
        print(f"note: {Path(args.scene) / line}", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trace = out / "trace.rrd" if args.trace else None
    result = _solve_and_report(scene, models, config, device, trace, args.profile)
    write_estimate(out / "estimate.json", result.estimates)
    for line in joint_notes(result.estimates):
        print(f"note: {line}", file=sys.stderr)
    print(f"wrote {out / 'estimate.json'}" + (f" and {trace} (open it with: rerun {trace})" if trace else ""))
    return 0


def run_demo(args: argparse.Namespace) -> int:
    """Synthesise a cluttered scene of the eight tools, localise them, print the errors, write a trace."""
    from wbp.assets import TOOLS
    from wbp.synth import SynthConfig, generate_scene, tool_model

    device = _device(args)
    config = _config(args, device)
    if args.no_trace and args.out != "demo.rrd":
        raise SceneError(f"--out {args.out} names the trace, and --no-trace writes none: give one of them")
    # Checked before the solve, which a path that cannot be written would otherwise waste.
    trace = None if args.no_trace else output_file(args.out, "the trace")
    json_file = output_file(args.json, "the error rows") if getattr(args, "json", None) else None
    t0 = time.perf_counter()
    synth = generate_scene(seed=args.seed, config=SynthConfig(tools=TOOLS, clutter="high"), device=device)
    scene = synth.scene
    print(f"synthesised a cluttered scene of {len(scene.objects)} tools in {time.perf_counter() - t0:.1f} s")
    models = {o.name: tool_model(o.name) for o in scene.objects}
    if args.heatmaps == "learned":
        scene = fill_heatmaps(scene, models, "the demo scene", "learned", args.seg_weights, device)
    result = _solve_and_report(scene, models, config, device, trace, args.profile)
    if trace is not None:
        print(f"wrote {trace}; open it with: rerun {trace}")
    if json_file is not None:
        rows = error_rows(scene, models, result.estimates)
        data = {
            "device": device,
            "method": args.method,
            "seed": config.seed,
            "particles": config.n_particles,
            "iterations": result.iterations,
            "rays": rays_label(config),
            "rows": rows,
            "seconds": result.seconds,
        }
        json_file.write_text(json.dumps(data, indent=1))
    return 0
