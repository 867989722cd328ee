"""``wbp synth``: write synthetic scene folders (README, "Scene folders"; with gt.json) for tests and
benchmarks."""

from __future__ import annotations

import argparse
import dataclasses
import sys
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
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the scene folders an earlier run with the same options left in OUT, write the others",
    )
    p.set_defaults(func=run_synth)
    return p


def run_synth(args: argparse.Namespace) -> int:
    """Run ``wbp synth``: generate the scenes and print where they went.

    Every scene folder is written whole or not at all (``wbp.synth.generate_dataset``); on an interrupt or a
    failed layout, the scenes before stay and the message says how many.

    Args:
        args: Parsed arguments of the ``synth`` subcommand.

    Returns:
        The exit code (0).

    Raises:
        WbpError: An argument is out of range, the device is not here, ``--out`` already holds scene
            folders (without ``--resume``), or a scene could not be laid out.
    """
    from wbp.synth import MAX_IMAGE_SIDE, SynthConfig, generate_dataset, render_device

    if args.scenes < 1:
        raise WbpError(f"--scenes must be >= 1, got {args.scenes}")
    if args.seed < 0:
        raise WbpError(f"--seed must be >= 0, got {args.seed}")
    if args.tools is not None and not 1 <= args.tools <= 8:
        raise WbpError(f"--tools must lie in [1, 8], got {args.tools}")
    if args.quality is not None and not 0.0 <= args.quality <= 1.0:
        raise WbpError(f"--quality must lie in [0, 1], got {args.quality}")
    if not (8 <= args.width <= MAX_IMAGE_SIDE and 8 <= args.height <= MAX_IMAGE_SIDE):
        raise WbpError(
            f"--width and --height must lie in [8, {MAX_IMAGE_SIDE}], got {args.width} x {args.height}"
        )
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise WbpError(f"--out {args.out}: is a file, not a folder to write into")
    earlier = sorted(p.name for p in out.glob("scene_*") if p.is_dir())
    if earlier and not args.resume:  # new scenes would replace some of them and leave the others
        more = ", ..." if len(earlier) > 3 else ""
        raise WbpError(
            f"--out {args.out} already holds {len(earlier)} scene folder(s) ({', '.join(earlier[:3])}{more})"
            ": give a new or empty folder, or --resume to complete a run of the same options"
        )
    if args.device is None:
        import warp as wp

        device = "cuda:0" if wp.is_cuda_available() else "cpu"
    else:
        device = render_device(args.device, "--device")
    config = dataclasses.replace(SynthConfig(), width=args.width, height=args.height)
    start = time.perf_counter()

    def complete() -> int:
        return sum(1 for i in range(args.scenes) if (out / f"scene_{i:04d}").is_dir())

    kept = complete() if args.resume else 0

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
            progress=sys.stderr.isatty(),  # no bar in a log file
            resume=args.resume,
        )
    except KeyboardInterrupt:
        print(
            f"wbp synth: {complete()} of {args.scenes} scene folders in {args.out} are complete; the same "
            "command with --resume writes the others",
            file=sys.stderr,
        )
        raise
    except ValueError as e:
        raise WbpError(str(e)) from e
    seconds = time.perf_counter() - start
    note = f" ({kept} kept from before)" if kept else ""
    print(f"wbp synth: wrote {len(folders) - kept} scenes{note} to {args.out} in {seconds:.1f} s on {device}")
    return 0
