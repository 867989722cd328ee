"""``wbp demo`` and ``wbp localize``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from wbp.io import load_scene_models, read_scene, validate_scene, write_estimate
from wbp.localize import (
    default_device,
    error_rows,
    format_error_table,
    format_profile,
    localize,
    method_config,
)
from wbp.types import Config, SceneError

# On CPU the demo uses fewer particles, iterations and rays so that it finishes in minutes on two cores.
CPU_DEFAULTS = {"n_particles": 150, "n_iterations": 60, "max_rays": 16}


def _config(args: argparse.Namespace, device: str) -> Config:
    base = Config(seed=args.seed)
    if device.startswith("cpu"):
        base = dataclasses.replace(base, **CPU_DEFAULTS)
    if args.particles is not None:
        base = dataclasses.replace(base, n_particles=args.particles)
    if args.iterations is not None:
        base = dataclasses.replace(base, n_iterations=args.iterations)
    return method_config(args.method, base)


def _device(args: argparse.Namespace) -> str:
    import warp as wp

    device = args.device or default_device()
    try:
        return str(wp.get_device(device))
    except (RuntimeError, ValueError) as e:
        raise SceneError(f"device {device!r} is not available ({e})") from None


def _report(result, scene, models, config: Config, device: str, n_parts: int) -> None:
    rows = error_rows(scene, models, result.estimates)
    if rows:
        print(format_error_table(rows, result.seconds))
    per_it = 1e3 * result.seconds / max(1, result.iterations)
    graph = "CUDA graph" if result.graph else "eager launches"
    print(
        f"{len(scene.objects)} objects, {n_parts} parts x {config.n_particles} particles, "
        f"{result.iterations} iterations on {device} ({graph}): {result.seconds:.2f} s, "
        f"{per_it:.2f} ms/iteration; set-up {result.init_seconds:.2f} s"
        + (f", graph capture {result.capture_seconds * 1e3:.1f} ms" if result.capture_seconds else "")
    )
    if result.profile:
        print(format_profile(result.profile, n_parts, config.n_particles))


def run_localize(args: argparse.Namespace) -> int:
    """Localise the objects of a scene folder and write OUT/estimate.json (and OUT/trace.rrd)."""
    device = _device(args)
    scene = read_scene(args.scene)
    models = load_scene_models(scene)
    validate_scene(scene, models, args.scene)
    missing = [o.name for o in scene.objects if o.name not in scene.frame.heatmaps]
    if missing:
        raise SceneError(
            f"{Path(args.scene) / 'heatmaps'}: no heatmaps for {', '.join(missing)}; there is no "
            "segmentation network yet, so a scene folder must carry heatmaps/<object>/<part>.png"
        )
    config = _config(args, device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trace = out / "trace.rrd" if args.trace else None
    result = localize(
        scene, models, config, device, trace=trace, progress=sys.stderr.isatty(), profile=args.profile
    )
    write_estimate(out / "estimate.json", result.estimates)
    n_parts = sum(len(m.parts) for m in models.values())
    _report(result, scene, models, config, device, n_parts)
    print(f"wrote {out / 'estimate.json'}" + (f" and {trace} (open it with: rerun {trace})" if trace else ""))
    return 0


def run_demo(args: argparse.Namespace) -> int:
    """Synthesise a cluttered scene of the eight tools, localise them, print the errors, write a trace."""
    from wbp.assets import TOOLS
    from wbp.synth import SynthConfig, generate_scene, tool_model

    device = _device(args)
    config = _config(args, device)
    t0 = time.perf_counter()
    synth = generate_scene(seed=args.seed, config=SynthConfig(tools=TOOLS, clutter="high"), device=device)
    scene = synth.scene
    print(f"synthesised a cluttered scene of {len(scene.objects)} tools in {time.perf_counter() - t0:.1f} s")
    models = {o.name: tool_model(o.name) for o in scene.objects}
    trace = None if args.no_trace else Path(args.out)
    result = localize(
        scene,
        models,
        config,
        device,
        trace=trace,
        trace_every=max(1, config.n_iterations // 50),
        progress=sys.stderr.isatty(),
        profile=args.profile,
    )
    n_parts = sum(len(m.parts) for m in models.values())
    _report(result, scene, models, config, device, n_parts)
    if trace is not None:
        print(f"wrote {trace}; open it with: rerun {trace}")
    if getattr(args, "json", None):
        rows = error_rows(scene, models, result.estimates)
        data = {"device": device, "rows": rows, "seconds": result.seconds}
        Path(args.json).write_text(json.dumps(data, indent=1))
    return 0
