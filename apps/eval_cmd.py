"""``wbp eval``: the paper's evaluation (Tables 1 and 2, pass-rate plot) on the fixed synthetic benchmark."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from wbp.apps.cli import check_config_items
from wbp.types import WbpError


def add_eval_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``eval`` subcommand to the ``wbp`` parser.

    Args:
        subparsers: The ``wbp`` parser's subparsers.

    Returns:
        The ``eval`` parser; its ``func`` default is ``run_eval_cmd``.
    """
    p = subparsers.add_parser(
        "eval",
        help="evaluate the methods on the synthetic benchmark: Tables 1 and 2, pass-rate plot",
        description="Writes OUT/table1.md|json, table2.md|json, pass_rate.png, results.jsonl (one row per "
        "instance; results.partial.jsonl while it runs) and run.json (the settings, for --resume and "
        "--merge); failures.txt when a scene failed (its traceback).",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--methods", default=None, help="comma-separated methods (default: all six)")
    p.add_argument("--scenes", type=int, default=None, help="N scenes, split like 20:17 (default: all 37)")
    p.add_argument("--uncluttered", type=int, default=None, help="uncluttered scenes (default: 20)")
    p.add_argument("--cluttered", type=int, default=None, help="cluttered scenes (default: 17)")
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present)")
    p.add_argument("--particles", type=int, default=300, help="particles per part (default: 300)")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default: 100, Parts-PF 85)")
    p.add_argument("--seed", type=int, default=0, help="solver / proposal seed (scenes are fixed)")
    p.add_argument("--cache", default=None, help="scene cache folder (default: $WBP_CACHE or ~/.cache/wbp)")
    p.add_argument("--quality", type=float, default=0.5, help="heatmap quality in [0, 1] (default: 0.5)")
    p.add_argument(
        "--heatmaps",
        choices=["simulated", "learned"],
        default="simulated",
        help="the scenes' simulated heatmaps, or the segmentation network's on the RGB image",
    )
    p.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a wbp.Config field of the solver methods, e.g. occlusion_margin=0.03 (repeatable)",
    )
    p.add_argument(
        "--seg-weights", default=None, help="network weights for --heatmaps learned (default: shipped)"
    )
    p.add_argument("--width", type=int, default=640, help="image width [px] (default: 640)")
    p.add_argument("--height", type=int, default=480, help="image height [px] (default: 480)")
    p.add_argument("--icp-points", type=int, default=1000, help="ICP points per part (default: 1000)")
    p.add_argument("--icp-iterations", type=int, default=25, help="ICP iterations (default: 25)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run of the same methods and settings cut short in --out, on the same CPU or GPU "
        "model: the scenes it finished are kept, the others run",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        metavar="DIR",
        default=None,
        help="run nothing: write the tables of these earlier --out folders together under --out (methods "
        "or scenes run apart; a run cut short gives the scenes it finished)",
    )
    from wbp.distributed import add_scaleout_options

    add_scaleout_options(p)
    p.set_defaults(func=run_eval_cmd)
    return p


def _split(args: argparse.Namespace) -> tuple[int, int]:
    if args.scenes is not None:
        if args.uncluttered is not None or args.cluttered is not None:
            raise WbpError("give --scenes or --uncluttered/--cluttered, not both")
        if args.scenes < 1:
            raise WbpError(f"--scenes must be >= 1, got {args.scenes}")
        u = min(args.scenes, max(1, round(args.scenes * 20 / 37)))
        return u, args.scenes - u
    u = 20 if args.uncluttered is None else args.uncluttered
    c = 17 if args.cluttered is None else args.cluttered
    if u < 0 or c < 0 or u + c < 1:
        raise WbpError(f"need at least one scene, got --uncluttered {u} --cluttered {c}")
    return u, c


def run_eval_cmd(args: argparse.Namespace) -> int:
    """Run ``wbp eval``: build (or reuse) the benchmark, evaluate, print Table 1.

    Args:
        args: Parsed arguments of the ``eval`` subcommand.

    Returns:
        The exit code (0).

    Raises:
        WbpError: An argument is out of range or a method is unknown, a run to resume was made otherwise,
            or a scene failed (``run_eval``: the scenes finished are kept for ``--resume``).
    """
    from wbp.distributed import parse_devices
    from wbp.eval import (
        EVAL_METHODS,
        EvalSettings,
        benchmark_scenes,
        check_methods,
        check_new_out,
        check_resume,
        run_eval,
    )
    from wbp.localize import available_device, default_device

    if not args.out.strip():  # "" would be the current folder
        raise WbpError("--out is empty: give the output folder")
    if args.merge:
        return _merge(args)

    methods = list(EVAL_METHODS) if args.methods is None else [m.strip() for m in args.methods.split(",")]
    try:
        check_methods(methods)
    except ValueError as e:
        raise WbpError(f"--methods: {e}") from None
    if not 0.0 <= args.quality <= 1.0:
        raise WbpError(f"--quality must lie in [0, 1], got {args.quality}")
    if args.particles < 1 or (args.iterations is not None and args.iterations < 0):
        raise WbpError("--particles must be >= 1 and --iterations >= 0")
    if args.icp_iterations < 1 or args.icp_points < 1:
        raise WbpError(
            f"--icp-iterations and --icp-points must be >= 1, got {args.icp_iterations} and {args.icp_points}"
        )
    if args.seg_weights is not None and args.heatmaps != "learned":
        raise WbpError("--seg-weights is for --heatmaps learned: with simulated heatmaps it has no effect")
    u, c = _split(args)
    try:
        devices = parse_devices(args.devices)
    except ValueError as e:
        raise WbpError(str(e)) from None
    if devices and args.device:
        raise WbpError("give --device or --devices, not both")
    device = args.device or (devices[0] if devices else default_device())
    if args.ray and args.device:
        devices = [args.device]  # the Ray tasks' kind of device (else the cluster's GPUs when it has any)
    if args.width < 8 or args.height < 8:
        raise WbpError(f"--width and --height must be at least 8, got {args.width} x {args.height}")
    for d in {device, *(devices or [])}:
        available_device(d)
    cache = args.cache or os.environ.get("WBP_CACHE") or str(Path.home() / ".cache" / "wbp")
    progress = not args.quiet
    if args.heatmaps == "learned":
        from wbp.seg import WEIGHTS_PATH

        weights = Path(args.seg_weights) if args.seg_weights else WEIGHTS_PATH
        if not weights.is_file():
            raise WbpError(f"--heatmaps learned: no segmentation weights at {weights} (see `wbp train-seg`)")
        from wbp.seg import torch_device

        if any(d.startswith("cuda") and torch_device(d) == "cpu" for d in {device, *(devices or [])}):
            print(
                "note: this torch build has no CUDA: the segmentation network runs on the CPU",
                file=sys.stderr,
            )
    settings = EvalSettings(
        particles=args.particles,
        iterations=args.iterations,
        seed=args.seed,
        quality=args.quality,
        icp_points=args.icp_points,
        icp_iterations=args.icp_iterations,
        heatmaps=args.heatmaps,
        # Resolved: the record names the file (a resume from another folder with the same relative string
        # is another file) and Ray tasks read it in the cluster's folder.
        seg_weights=str(Path(args.seg_weights).resolve()) if args.seg_weights else None,
        config=tuple(args.config),
    )
    check_config_items(args.config)
    settings.solver_config("MP+RGB-D")  # a bad --config stops here, before any scene is generated
    if args.resume:  # a run made otherwise is refused before its scenes are generated too
        check_resume(methods, settings, args.out, f"{args.width}x{args.height}", device, devices, args.ray)
    else:  # as is a folder whose rows or tables this run would write over
        check_new_out(args.out, "--resume continues it, another --out starts afresh")
    scenes = benchmark_scenes(cache, u, c, args.quality, args.width, args.height, device, progress)
    start = time.perf_counter()
    result = run_eval(
        methods,
        scenes,
        device,
        settings,
        args.out,
        progress=progress,
        devices=devices,
        ray_address=args.ray,
        resume=args.resume,
    )
    seconds = time.perf_counter() - start
    n_inst = sum(1 for r in result["rows"] if r["method"] == methods[0])
    ran = len(scenes) - result["resumed"]  # the scenes kept from the run resumed took no time here
    rate = f"{ran / seconds:.2f} scenes/s" if ran else "no scene left to run"
    print(
        f"wbp eval: {len(scenes)} scenes ({u} uncluttered, {c} cluttered), {n_inst} instances "
        f"({result['excluded']} with no visible part left out), heatmaps {args.heatmaps}"
        f"{'' if args.heatmaps == 'learned' else f' (quality {args.quality})'}, "
        f"{result['device']}, {seconds:.1f} s ({rate})"
        + (f"; {result['resumed']} scenes kept from the run resumed" if result["resumed"] else "")
    )
    _print_table1(result["table1"], args.out)
    return 0


def _print_table1(t1: dict, out: str) -> None:
    for m, splits in t1.items():
        o = splits["overall"]
        add = o["add_cm"][0]
        print(
            f"  {m:<14} ADD {add:6.2f} cm  ADD-S {o['adds_cm'][0]:6.2f} cm  n={o['n']}"
            if not math.isnan(add)
            else f"  {m}: no instances"
        )
    print(f"wbp eval: wrote {out}/table1.md, table2.md, pass_rate.png, results.jsonl, run.json")


def _merge(args: argparse.Namespace) -> int:
    """``wbp eval --merge DIR ... --out OUT``: the tables of earlier runs together."""
    from wbp.apps.cli import build_parser
    from wbp.eval import merge_runs

    defaults = vars(build_parser().parse_args(["eval", "--merge", "DIR", "--out", "OUT"]))
    given = [k for k, v in vars(args).items() if k not in ("merge", "out", "quiet") and v != defaults.get(k)]
    if given:  # each would be taken without effect: the merged runs' own settings hold
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise WbpError(f"--merge runs nothing, so {flags} would have no effect: leave them out")
    missing = [d for d in args.merge if not Path(d).is_dir()]
    if missing:
        raise WbpError(f"--merge: no such folder: {', '.join(missing)}")
    try:
        result = merge_runs(args.merge, args.out)
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        raise WbpError(f"--merge: {e}") from None
    scenes = len({r["scene"] for r in result["rows"]})
    print(f"wbp eval: merged {len(args.merge)} runs: {scenes} scenes, {len(result['rows'])} rows")
    _print_table1(result["table1"], args.out)
    return 0
