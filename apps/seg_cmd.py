"""``wbp train-seg``: train the DRN-D-22 part-segmentation network on synthetic scenes (``wbp.seg``)."""

from __future__ import annotations

import argparse
import shlex
import sys
import time

from wbp.types import WbpError


def _parse_res(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--res must look like 160x120, got {text!r}") from e
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"--res must be at least 16x16, got {text!r}")
    return w, h


def add_train_seg_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``train-seg`` subcommand to the ``wbp`` parser.

    Args:
        subparsers: The ``wbp`` parser's subparsers.

    Returns:
        The ``train-seg`` parser; its ``func`` default is ``run_train_seg``.
    """
    p = subparsers.add_parser(
        "train-seg",
        help="train the part-segmentation network (DRN-D-22) on synthetic scenes",
        description="Generate synthetic scenes (90/10 train/val split by seed), train the network with a "
        "soft-Jaccard loss, write the fp16 weights to OUT and a training record to OUT with suffix .json.",
    )
    p.add_argument("--scenes", type=int, default=300, help="synthetic scenes to generate (default: 300)")
    p.add_argument("--epochs", type=int, default=10, help="training epochs (default: 10)")
    p.add_argument(
        "--out", required=True, help="weights file to write (.pt; its record goes beside it, .json)"
    )
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda[:i] or mps (default: cpu)")
    p.add_argument("--width-mult", type=float, default=0.25, help="channel multiplier (default: 0.25)")
    p.add_argument("--res", type=_parse_res, default=(160, 120), help="training crop WxH (default: 160x120)")
    p.add_argument("--frame-scale", type=float, default=1.5, help="frames are rendered at this x res (1.5)")
    p.add_argument("--batch", type=int, default=8, help="crops per step (default: 8)")
    p.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (default: 3e-3)")
    p.add_argument(
        "--seed", type=int, default=0, help="base seed; the scenes are none of wbp synth's (default: 0)"
    )
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default: 2; 0: torch's own)")
    p.add_argument(
        "--workers", type=int, default=0, help="processes generating scenes (default: 0, this one)"
    )
    p.add_argument(
        "--max-minutes", type=float, default=0.0, help="fit the epochs to this budget [min] (0: none)"
    )
    p.add_argument("--synth-device", default="cpu", help="Warp device to render scenes on (default: cpu)")
    p.set_defaults(func=run_train_seg)
    return p


def run_train_seg(args: argparse.Namespace) -> int:
    """Run ``wbp train-seg``: train, save the weights and record, print the validation IoU.

    Args:
        args: Parsed arguments of the ``train-seg`` subcommand.

    Returns:
        The exit code (0).

    Raises:
        WbpError: An argument is out of range or names a device that is not here (checked before any scene is
            generated), or ``--out`` is the shipped weights or does not end in .pt.
    """
    from pathlib import Path

    from wbp.seg import WEIGHTS_PATH, TrainConfig, train_seg

    cfg = TrainConfig(
        scenes=args.scenes,
        epochs=args.epochs,
        res=args.res,
        frame_scale=args.frame_scale,
        width_mult=args.width_mult,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        device=args.device,
        synth_device=args.synth_device,
        threads=args.threads,
        workers=args.workers,
        max_minutes=args.max_minutes,
    )
    cfg.check(lambda field: "--" + field.replace("_", "-"))
    if Path(args.out).resolve() == WEIGHTS_PATH.resolve():
        raise WbpError(
            f"--out {args.out} is the shipped weights: train into another file (and copy it there, with its "
            ".json record, if it is to replace them)"
        )
    start = time.perf_counter()
    command = "wbp " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "wbp train-seg"
    record = train_seg(cfg, args.out, command=command)
    print(
        f"wbp train-seg: val mean IoU {record['val_mean_iou']:.3f} over {record['scenes']['val']} scenes; "
        f"wrote {args.out} in {time.perf_counter() - start:.0f} s"
    )
    return 0
