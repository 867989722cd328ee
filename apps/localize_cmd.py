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
from wbp.checks import depth_notes, gt_notes, heatmap_notes, joint_notes, missing_part_heatmaps, model_notes
from wbp.io import (
    check_trace_options,
    load_scene_models,
    output_file,
    read_scene,
    scene_file_hashes,
    validate_scene,
    write_estimate,
    write_text_atomic,
)
from wbp.localize import (
    available_device,
    default_device,
    error_rows,
    format_error_table,
    format_profile,
    localize,
    method_config,
    partial_trace,
)
from wbp.types import TRACE_POINTS, Config, SceneError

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


SLOW_LOAD_S = 2.0
"""``wbp localize`` says how long reading the scene and its models took when it took this long [s]."""


def _device(args: argparse.Namespace) -> str:
    return available_device(args.device or default_device())


def trace_options(args, tracing: bool) -> dict:
    """``localize``'s trace keywords from ``--trace-every`` and ``--trace-points``, checked before any work.

    Raises:
        SceneError: They are given without a trace to write.
        ConfigError: Either is below 1.
    """
    every, points = getattr(args, "trace_every", None), getattr(args, "trace_points", None)
    if not tracing and (every is not None or points is not None):
        given = "--trace-every" if every is not None else "--trace-points"
        raise SceneError(f"{given} shapes a trace, and this run writes none")
    points = TRACE_POINTS if points is None else points
    check_trace_options(1 if every is None else every, points)
    return {"trace_every": every, "trace_points": points}


def _solve_and_report(scene, models, config: Config, device: str, trace: Path | None, profile: bool, **kw):
    """``localize`` the scene (a progress bar on a terminal), print the run's report, return the result
    (``kw``: ``localize``'s trace keywords)."""
    try:
        result = localize(
            scene,
            models,
            config,
            device,
            trace=trace,
            progress=sys.stderr.isatty(),
            profile=profile,
            warn=False,
            **kw,
        )
    except BaseException:
        if trace is not None and partial_trace(Path(trace)).is_file():
            print(f"the trace up to the stop: {partial_trace(Path(trace))}", file=sys.stderr)
        raise
    _report(result, scene, models, config, device, sum(len(m.parts) for m in models.values()))
    return result


def _report(result, scene, models, config: Config, device: str, n_parts: int) -> None:
    rows = error_rows(scene, models, result.estimates)
    if rows:
        print(format_error_table(rows))
    per_it = f", {1e3 * result.seconds / result.iterations:.2f} ms/iteration" if result.iterations else ""
    graph = "CUDA graph" if result.graph else "eager launches"
    if device.startswith("cpu"):  # timings of two CPUs differ by 2x: name the one measured
        from wbp.benchutil import device_name
        from wbp.parallel import cpu_threads

        graph = f"{device_name(device)}, {cpu_threads()} threads, {graph}"
    print(
        f"{len(scene.objects)} objects, {n_parts} parts x {config.n_particles} particles, "
        f"{result.iterations} iterations, {rays_label(config)} on {device} ({graph}), seed {config.seed}: "
        f"{result.seconds:.2f} s{per_it}; set-up {result.init_seconds:.2f} s"
        + (f", graph capture {result.capture_seconds * 1e3:.1f} ms" if result.capture_seconds else "")
    )
    if result.compiled_modules:
        print(
            f"of which compiling {result.compiled_modules} Warp kernel module(s) on their first use (on this "
            "install or with these settings): a second run loads them from the cache and is faster"
        )
    if result.trace_seconds is not None and result.trace_iterations:
        n = result.trace_iterations
        per, render = (1e3 * t / n for t in (result.trace_seconds, result.trace_render_seconds))
        print(
            f"of which the trace {result.trace_seconds:.2f} s: {n} iterations recorded, "
            f"{per:.1f} ms each ({render:.1f} ms rendering the estimate's mask)"
        )
    if result.profile:
        print(
            format_profile(
                result.profile,
                n_parts,
                config.n_particles,
                config.object_flip_every,
                result.profile_iterations,
                result.profile_seconds,
            )
        )


OUTPUTS = ("estimate.json", "trace.rrd", "trace.partial.rrd", "run.json")
"""What ``wbp localize`` writes into a scene's output folder (``RUN_RECORD`` last)."""

RUN_RECORD = "run.json"
"""How a scene's estimate was made, written after it: {"config": the solver's ``Config`` fields,
"heatmaps", "seg_weights", "trace", "scene_files": SHA-256 of the scene folder's files, "device", "result":
the batch's per-scene report}. A batch's ``--resume`` keeps a scene whose record matches this run's."""

FAILURES_FILE = "failures.txt"
"""What a batch writes into OUT when scenes failed: each failure and its traceback."""


def clear_outputs(out: Path) -> None:
    """Remove an earlier run's ``OUTPUTS`` from a scene's output folder before this run: a scene that fails
    must not leave the last run's estimate looking like this one's.

    Raises:
        SceneError: ``out`` exists and is no folder (checked here, before the scene is read and solved).
    """
    check_out_folder(out)
    for name in OUTPUTS:
        path = out / name
        if path.is_file() or path.is_symlink():
            path.unlink()


def check_out_folder(out: Path) -> None:
    """Raises SceneError when ``out`` exists and is no folder."""
    if out.exists() and not out.is_dir():
        raise SceneError(f"--out {out}: is a file, not a folder to write into")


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
    trace_every: int | None = None
    """Record every k-th iteration in the trace; None: about 50 of the run."""
    trace_points: int = TRACE_POINTS
    """Particles per part and recorded iteration in the trace."""
    heatmaps: str = "auto"
    """``fill_heatmaps`` mode: "auto" or "learned"."""
    seg_weights: str | None = None
    """Segmentation weights for learned heatmaps; None: the shipped ones."""
    config: tuple[str, ...] = ()
    """``--config NAME=VALUE`` overrides of the solver settings."""
    resume: bool = False
    """Keep the scene's estimate when its ``RUN_RECORD`` says it was made as this job would make it."""


def input_notes(scene, models, heatmaps: str) -> list[str]:
    """The notes on a scene as read, before the network fills in any heatmap: its depth and camera
    (``depth_notes``), its ground truth (``gt_notes``), its models' joint limits (``model_notes``) and, with
    ``heatmaps="auto"``, the parts an object's heatmaps leave out."""
    notes = depth_notes(scene) + gt_notes(scene, models) + model_notes(scene, models)
    return notes + (missing_part_heatmaps(scene, models) if heatmaps == "auto" else [])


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
    out = Path(job.out)
    record = run_settings(config, job.heatmaps, job.seg_weights, job.trace)
    if job.resume:
        kept = _kept_result(job, out, record)
        if kept is not None:
            return kept
    clear_outputs(out)
    record["scene_files"] = _scene_hashes(job.scene)  # before the solve: the files it read
    scene = read_scene(job.scene)
    models = load_scene_models(scene)
    validate_scene(scene, models, job.scene)
    notes = input_notes(scene, models, job.heatmaps)
    learned = _needs_network(scene, job.heatmaps)
    scene = fill_heatmaps(scene, models, job.scene, job.heatmaps, job.seg_weights, device, quiet=True)
    if learned:
        notes.append(f"heatmaps of {', '.join(learned)} from the segmentation network")
        record["weights_sha256"] = _weights_hash(job.seg_weights)  # a retrained file keeps its name
    notes += filled_notes(scene, models, config, job.scene, learned, job.seg_weights)
    out.mkdir(parents=True, exist_ok=True)
    trace = out / "trace.rrd" if job.trace else None
    kw = {
        "trace_every": job.trace_every,
        "trace_points": job.trace_points,
        "trace_name": Path(job.scene).name,
    }
    result = localize(scene, models, config, device, trace=trace, warn=False, **kw)
    write_estimate(out / "estimate.json", result.estimates)
    notes += joint_notes(result.estimates)
    value = {
        "objects": len(scene.objects),
        "seconds": result.seconds,
        "iterations": result.iterations,
        "particles": config.n_particles,
        "seed": config.seed,
        "rays": rays_label(config),
        "rows": error_rows(scene, models, result.estimates),
        "notes": notes,
    }
    write_run_record(out, {**record, "device": device, "result": value})
    return value


def run_settings(config: Config, heatmaps: str, seg_weights: str | None, trace: bool) -> dict:
    """The settings part of a ``RUN_RECORD`` (what a resume compares; the scene's hashes, the weights' and
    the device are added beside them)."""
    return {
        "config": dataclasses.asdict(config),
        "heatmaps": heatmaps,
        "seg_weights": seg_weights,
        "trace": trace,
    }


def write_run_record(out: Path, record: dict) -> None:
    """Write ``RUN_RECORD`` into ``out`` (atomically: a resume never reads half of one)."""
    write_text_atomic(out / RUN_RECORD, json.dumps(record, indent=1, default=_json_scalar))


def _json_scalar(value):
    """NumPy scalars in the error rows as plain numbers."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _kept_result(job: LocalizeJob, out: Path, record: dict) -> dict | None:
    """The report of the scene's earlier run when its ``RUN_RECORD`` matches ``record`` (the settings; a trace
    does not change the solve, so a traced run stands for an untraced one) and the scene's files are those it
    read, and its outputs are there (a trace too, when this job writes one); else None (it runs again)."""
    try:
        earlier = json.loads((out / RUN_RECORD).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(earlier, dict) or any(earlier.get(k) != v for k, v in record.items() if k != "trace"):
        return None
    needed = ["estimate.json"] + (["trace.rrd"] if job.trace else [])
    if not all((out / f).is_file() for f in needed) or not isinstance(earlier.get("result"), dict):
        return None
    try:
        if earlier.get("scene_files") != _scene_hashes(job.scene):
            return None
        if "weights_sha256" in earlier and earlier["weights_sha256"] != _weights_hash(job.seg_weights):
            return None  # the network that filled its heatmaps has been retrained since
    except OSError:
        return None
    return {**earlier["result"], "kept": True}


def _scene_hashes(folder: str) -> dict[str, str]:
    """``scene_file_hashes`` less this command's own outputs (an --out that is the scene folder itself)."""
    mine = {*OUTPUTS, FAILURES_FILE}
    return {k: v for k, v in scene_file_hashes(folder).items() if k not in mine}


def _weights_hash(weights: str | None) -> str:
    """SHA-256 of the segmentation weights a job uses (the shipped ones when None)."""
    import hashlib

    from wbp.seg import WEIGHTS_PATH

    return hashlib.sha256(Path(weights or WEIGHTS_PATH).read_bytes()).hexdigest()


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
        SceneError: Heatmaps are needed but there are no weights, they are no usable checkpoint (one line
            naming the file), or an object is a tool the network does not know.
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


LEARNED = "learned heatmaps of "
"""How ``learned_heat_notes`` starts a note on the network's heatmaps (no file of the scene folder)."""


def filled_notes(scene, models, config: Config, folder, learned: list[str], weights: str | None) -> list[str]:
    """The notes on a scene once ``fill_heatmaps`` has run: where the network gave heatmaps (``learned``), a
    scene its weights saw (``training_scene_note``), then ``heatmap_notes`` as ``learned_heat_notes`` words
    them. Each line is about a file of the scene folder, except those starting with ``LEARNED``."""
    seen = training_scene_note(folder, weights) if learned else None
    return ([seen] if seen else []) + learned_heat_notes(
        heatmap_notes(scene, models, config), learned, weights
    )


def _weights_name(weights: str | None) -> str:
    from wbp.seg import WEIGHTS_PATH

    return Path(weights).name if weights else WEIGHTS_PATH.name


def learned_heat_notes(lines: list[str], learned: list[str], weights: str | None) -> list[str]:
    """``heatmap_notes`` with the notes on objects whose heatmaps came from the network (``learned``) naming
    the network instead of the scene's ``heatmaps/<object>`` files, which were not used."""
    name = _weights_name(weights)
    out = []
    for line in lines:
        for obj in learned:
            head = f"heatmaps/{obj}"
            rest = line[len(head) :]
            if line.startswith(head) and rest[:1] in (":", "/"):
                part = rest[1:].split(":", 1)[0].removesuffix(".png") if rest.startswith("/") else ""
                line = f"{LEARNED}{obj}{'/' + part if part else ''} ({name}):" + rest.split(":", 1)[1]
                break
        out.append(line)
    return out


def training_scene_note(folder, weights: str | None) -> str | None:
    """A note when a scene folder that ``wbp synth`` (or ``wbp eval``) wrote is one the segmentation weights
    were trained or validated on: its synth.json's seed is one of their scenes' (``wbp.seg.training_seeds``,
    from the weights' record). Their heatmaps are then optimistic. None when it is not, or nothing tells."""
    from wbp.seg import scene_clutter, scene_tools, training_seeds

    try:
        meta = json.loads((Path(folder) / "synth.json").read_text())
        seed = meta["seed"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    seeds = training_seeds(weights)
    if not isinstance(seed, int) or isinstance(seed, bool) or not seeds or seed not in seeds:
        return None
    name = _weights_name(weights)
    clutter = "high" if "distractor" in meta.get("legend", []) else "none"
    tools = len(meta.get("joint_values") or {})
    if clutter == scene_clutter(seed) and tools == scene_tools(seed):
        return (
            f"synth.json: seed {seed}: this scene is one the segmentation weights ({name}) were trained or "
            "validated on (the same tools, poses and textures): their heatmaps are optimistic here; test "
            "them on scenes of another wbp synth --seed"
        )
    return (
        f"synth.json: seed {seed} is that of a scene the segmentation weights ({name}) were trained or "
        f"validated on, with other clutter or tools ({scene_clutter(seed)}, {scene_tools(seed)} tools; this "
        "one another layout)"
    )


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
    _same_settings_everywhere(args, devices or ["cpu"])  # and a bad --config fails here, before any scene
    skipped = [p.name for p in sorted(folder.iterdir()) if p.is_dir() and not (p / "camera.json").exists()]
    if skipped:
        print(f"note: {folder}: skipped {len(skipped)} folder(s) without camera.json: {', '.join(skipped)}")
    out = Path(args.out)
    check_out_folder(out)
    # Absolute paths: a Ray task runs in the cluster's working folder, where a relative one names another.
    weights = str(Path(args.seg_weights).resolve()) if args.seg_weights else None
    jobs = [
        LocalizeJob(
            scene=str(s.resolve()),
            out=str((out / s.name).resolve()),
            method=args.method,
            seed=args.seed,
            particles=args.particles,
            iterations=args.iterations,
            trace=args.trace,
            **trace_options(args, args.trace),
            heatmaps=args.heatmaps,
            seg_weights=weights,
            config=tuple(args.config),
            resume=args.resume,
        )
        for s in _batch_scenes(folder)
    ]
    start = time.perf_counter()
    finished, kept, solved = 0, 0, 0

    def report(r) -> None:  # each scene's line as it finishes (a long batch under a job scheduler shows it)
        nonlocal finished, kept, solved
        finished += 1
        solved += r.ok
        head = f"[{finished}/{len(jobs)}] {Path(r.item.scene).name}"
        if r.rerun:
            head += " (run again alone after a worker process died)"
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
            if v.get("kept"):
                kept += 1
                lines = [f"{head}: kept from the run resumed ({run}; {v['seconds']:.2f} s then){add}"]
            else:
                lines = [f"{head}: ok, {v['objects']} objects on {r.device} ({run}), {r.seconds:.2f} s{add}"]
                lines += [f"  note: {line}" for line in v["notes"]]
        for line in lines:
            tqdm.write(line)  # above the progress bar, when there is one
        sys.stdout.flush()

    try:
        results = map_scenes(
            localize_job, jobs, devices, ray_address, progress=sys.stderr.isatty(), on_result=report
        )
    except KeyboardInterrupt:
        print(
            f"wbp localize: {solved} of {len(jobs)} scenes solved in {out} before the stop; the same "
            "command with --resume keeps them and runs the others",
            file=sys.stderr,
        )
        raise
    seconds = time.perf_counter() - start
    where = f"ray {ray_address}" if ray_address else ", ".join(devices or [])
    print(f"wbp localize: {len(results)} scenes on {where}: " + summarize(results, seconds, _scene_name))
    ok = sum(r.ok for r in results)
    failures = out / FAILURES_FILE
    failed = [r for r in results if not r.ok]
    if failed:
        out.mkdir(parents=True, exist_ok=True)
        failures.write_text(
            "".join(
                f"{_scene_name(r.item)} on {r.device}: {r.one_line()}\n{r.traceback or ''}\n" for r in failed
            )
        )
    else:
        failures.unlink(missing_ok=True)
    print(
        f"wrote {out}/<scene>/estimate.json of {ok} scene(s)"
        + (f" ({kept} kept from the run resumed)" if kept else "")
        + (f"; {len(failed)} failed (tracebacks in {failures})" if failed else "")
    )
    names = {Path(j.scene).name for j in jobs}
    others = sorted(p.parent.name for p in out.glob("*/estimate.json") if p.parent.name not in names)
    if others:
        shown = ", ".join(others[:5]) + (f" and {len(others) - 5} more" if len(others) > 5 else "")
        print(f"note: {out} also holds the estimates of {len(others)} scene(s) not in {folder}: {shown}")
    return 0 if not failed else 2


def _same_settings_everywhere(args: argparse.Namespace, devices: list[str]) -> None:
    """Refuse devices of two kinds whose default solver settings differ for this run (``CPU_DEFAULTS``): a
    scene's settings would depend on which worker took it.

    Raises:
        SceneError: With the settings that differ and what makes them one.
    """
    configs = {d: dataclasses.asdict(_config(args, d)) for d in devices}
    first, *rest = configs.items()
    for device, config in rest:
        diff = [k for k in config if config[k] != first[1][k]]
        if diff:
            shown = ", ".join(f"{k} {first[1][k]} on {first[0]}, {config[k]} on {device}" for k in diff)
            flags = {"n_particles": "--particles", "n_iterations": "--iterations"}
            fix = ", ".join(flags.get(k, f"--config {k}=...") for k in diff)
            raise SceneError(
                f"--devices: the scenes would run with other settings on {device} than on {first[0]} "
                f"({shown}): give {fix}, or devices of one kind"
            )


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
    if getattr(args, "resume", False):
        raise SceneError("--resume continues a batch (a folder of scene folders); one scene runs whole")
    if devices:
        if len(devices) > 1:
            raise SceneError(f"--devices {','.join(devices)}: one scene runs on one device (give --device)")
        args.device = devices[0]
    device = _device(args)
    config = _config(args, device)
    traced = trace_options(args, args.trace)
    folder = Path(args.scene)
    if folder.is_dir() and not (folder / "camera.json").exists():
        raise SceneError(
            f"{folder}: no camera.json, nor a subfolder with one: neither a scene folder nor a folder of "
            "scene folders (README, 'Scene folders')"
        )
    clear_outputs(Path(args.out))
    start = time.perf_counter()
    files = _scene_hashes(args.scene)
    scene = read_scene(args.scene)
    models = load_scene_models(scene)
    loaded = time.perf_counter() - start
    if loaded >= SLOW_LOAD_S:  # else seconds pass in silence before the set-up line (big meshes)
        triangles = sum(len(p.mesh.faces) for m in models.values() for p in m.parts)
        print(
            f"read the scene and {len(models)} object model(s), {triangles:,} triangles, in {loaded:.1f} s",
            file=sys.stderr,
        )
    validate_scene(scene, models, args.scene)
    for line in input_notes(scene, models, args.heatmaps):
        print(f"note: {Path(args.scene) / line}", file=sys.stderr)
    if args.seg_weights and not _needs_network(scene, args.heatmaps):
        unused = f"--seg-weights {args.seg_weights} unused: every object has heatmaps of its own"
        print(f"note: {unused} (give --heatmaps learned to replace them)", file=sys.stderr)
    learned = _needs_network(scene, args.heatmaps)
    scene = fill_heatmaps(scene, models, args.scene, args.heatmaps, args.seg_weights, device)
    for line in filled_notes(scene, models, config, args.scene, learned, args.seg_weights):
        print(f"note: {line if line.startswith(LEARNED) else Path(args.scene) / line}", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trace = out / "trace.rrd" if args.trace else None
    traced["trace_name"] = Path(args.scene).resolve().name
    result = _solve_and_report(scene, models, config, device, trace, args.profile, **traced)
    write_estimate(out / "estimate.json", result.estimates)
    record = run_settings(config, args.heatmaps, args.seg_weights, bool(args.trace))
    if learned:
        record["weights_sha256"] = _weights_hash(args.seg_weights)
    write_run_record(out, {**record, "scene_files": files, "device": device})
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
    traced = trace_options(args, not args.no_trace)
    trace = None if args.no_trace else output_file(args.out, "the trace", suffix=".rrd")
    json_file = output_file(args.json, "the error rows") if getattr(args, "json", None) else None
    if trace is not None and json_file is not None and json_file.resolve() == trace.resolve():
        raise SceneError(f"--json {args.json} is the trace's file too (--out): give them two names")
    t0 = time.perf_counter()
    synth = generate_scene(seed=args.seed, config=SynthConfig(tools=TOOLS, clutter="high"), device=device)
    scene = synth.scene
    print(f"synthesised a cluttered scene of {len(scene.objects)} tools in {time.perf_counter() - t0:.1f} s")
    models = {o.name: tool_model(o.name) for o in scene.objects}
    if args.heatmaps == "learned":
        scene = fill_heatmaps(scene, models, "the demo scene", "learned", args.seg_weights, device)
    traced["trace_name"] = f"demo, seed {args.seed}"
    result = _solve_and_report(scene, models, config, device, trace, args.profile, **traced)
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
