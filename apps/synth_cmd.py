"""``wbp synth``: write synthetic scene folders (README, "Scene folders"; with gt.json) for tests and
benchmarks."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from wbp.types import WbpError


def add_synth_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to the ``wbp`` parser.

    Args:
        subparsers: The ``wbp`` parser's subparsers.

    Returns:
        The ``synth`` parser; its ``func`` default is ``run_synth``.
    """
    p = subparsers.add_parser(
        "synth",
        help="write synthetic RGB-D scenes of the tools on a table (scene folders with gt.json)",
        description="Write OUT/scene_0000 ... : rgb.png, depth.png, camera.json, objects.json, "
        "heatmaps/, gt.json, plus labels.png and synth.json (visible fractions, joint values).",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scenes", type=int, default=10, help="number of scenes (default: 10)")
    p.add_argument(
        "--clutter", choices=["none", "high"], default="none", help="clutter level (default: none)"
    )
    p.add_argument("--seed", type=int, default=0, help="data-set seed (default: 0)")
    p.add_argument("--tools", type=int, default=None, help="tools per scene, 1-8 (default: 6)")
    p.add_argument("--quality", type=float, default=None, help="heatmap quality in [0, 1] (default: 0.5)")
    p.add_argument("--width", type=int, default=640, help="image width [px] (default: 640; K scales with it)")
    p.add_argument("--height", type=int, default=480, help="image height [px] (default: 480)")
    p.add_argument("--device", default=None, help="Warp device to render on (default: cuda when present)")
    p.set_defaults(func=run_synth)
    return p


def run_synth(args: argparse.Namespace) -> int:
    """Run ``wbp synth``: generate the scenes and print where they went.

    Args:
        args: Parsed arguments of the ``synth`` subcommand.

    Returns:
        The exit code (0).

    Raises:
        WbpError: An argument is out of range, or ``--out`` already holds scene folders.
    """
    from wbp.synth import SynthConfig, generate_dataset

    if args.scenes < 1:
        raise WbpError(f"--scenes must be >= 1, got {args.scenes}")
    if args.seed < 0:
        raise WbpError(f"--seed must be >= 0, got {args.seed}")
    if args.tools is not None and not 1 <= args.tools <= 8:
        raise WbpError(f"--tools must lie in [1, 8], got {args.tools}")
    if args.quality is not None and not 0.0 <= args.quality <= 1.0:
        raise WbpError(f"--quality must lie in [0, 1], got {args.quality}")
    if args.width < 8 or args.height < 8:
        raise WbpError(f"--width and --height must be >= 8, got {args.width} x {args.height}")
    earlier = sorted(p.name for p in Path(args.out).glob("scene_*") if p.is_dir())
    if earlier:  # new scenes would replace some of them and leave the others: a mixed data set
        more = ", ..." if len(earlier) > 3 else ""
        raise WbpError(
            f"--out {args.out} already holds {len(earlier)} scene folder(s) ({', '.join(earlier[:3])}{more})"
            ": give a new or empty folder"
        )
    device = args.device
    if device is None:
        import warp as wp

        device = "cuda:0" if wp.is_cuda_available() else "cpu"
    config = dataclasses.replace(SynthConfig(), width=args.width, height=args.height)
    start = time.perf_counter()
    try:
        folders = generate_dataset(
            args.out,
            args.scenes,
            clutter=args.clutter,
            seed=args.seed,
            n_tools=args.tools,
            quality=args.quality,
            config=config,
            device=device,
        )
    except ValueError as e:
        raise WbpError(str(e)) from e
    seconds = time.perf_counter() - start
    print(f"wbp synth: wrote {len(folders)} scenes to {args.out} in {seconds:.1f} s on {device}")
    return 0
