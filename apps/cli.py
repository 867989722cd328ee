"""The ``wbp`` console script: demo, localize, synth, eval, bench, train-seg.

Bad input (a malformed scene folder, URDF or mesh) raises ``wbp.WbpError``; the CLI prints it on one line
and exits with code 2, without a traceback. Ctrl-C exits with 130 and SIGTERM with 143, each after the run
has stopped as it does on an error (worker processes stopped, the rows of finished scenes kept).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from wbp.types import TRACE_POINTS, WbpError

# Config fields that have an option of their own: ``--config`` refuses them, so that a run's seed, particle
# and iteration counts are set in one place (and the eval's tables record what ran).
OPTION_FIELDS = {"seed": "--seed", "n_particles": "--particles", "n_iterations": "--iterations"}


def check_config_items(items: list[str] | tuple[str, ...]) -> None:
    """Refuse ``--config`` items that name a field twice or one of ``OPTION_FIELDS``.

    Raises:
        WbpError: On the first such item.
    """
    seen: set[str] = set()
    for item in items:
        name = str(item).partition("=")[0].strip()
        if name in OPTION_FIELDS:
            raise WbpError(f"--config {item!r}: {name} is set with {OPTION_FIELDS[name]}")
        if name in seen:
            raise WbpError(f"--config {item!r}: {name} given twice")
        seen.add(name)


def _add_run_options(p: argparse.ArgumentParser, *, device_default: str | None = None) -> None:
    p.add_argument(
        "--device",
        default=device_default,
        help="Warp device (default: cuda:0 if present); on cpu the defaults drop to 150 particles, 60 "
        "iterations and a ray cap of 16 (about 16x16 rays on a particle's part box; --particles, "
        "--iterations, --config max_rays=32)",
    )
    p.add_argument("--particles", type=int, default=None, help="particles per part (300; 150 on cpu)")
    p.add_argument(
        "--iterations", type=int, default=None, help="NBP iterations (100, Parts-PF 85; 60 on cpu)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="random seed of the solver (demo: and of the synthesised scene)"
    )
    p.add_argument(
        "--method",
        default="MP+RGB-D",
        choices=["MP+RGB-D", "MP+RGB", "MP+RGB-D+Aug", "Parts-PF"],
        help="solver variant: MP+RGB-D+Aug adds augmentation, MP+RGB drops the depth term and runs the "
        "object flips every 10 iterations instead of 3 (--config object_flip_every=3 restores them), "
        "Parts-PF drops the messages (85 iterations; 60 on cpu)",
    )
    p.add_argument("--profile", action="store_true", help="print the per-stage time of an iteration")
    p.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a wbp.Config field after the method's settings, e.g. occlusion_margin=0.03 (repeatable)",
    )
    p.add_argument(
        "--seg-weights",
        default=None,
        help="segmentation weights for learned heatmaps (default: the shipped wbp/assets/seg_weights.pt)",
    )


def _add_trace_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trace-every",
        type=int,
        default=None,
        metavar="K",
        help="record every K-th iteration in the trace, the initial draw and the last too (default: about "
        "50 of the run)",
    )
    p.add_argument(
        "--trace-points",
        type=int,
        default=None,
        metavar="N",
        help="particles per part and recorded iteration in the trace, an even subsample (default: "
        f"{TRACE_POINTS})",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wbp",
        description="GPU nonparametric belief propagation for articulated tools in RGB-D (NVIDIA Warp).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="localise the tools of a synthetic cluttered scene")
    _add_run_options(p)
    p.add_argument("--out", default="demo.rrd", help="Rerun trace to write (default: demo.rrd)")
    p.add_argument("--no-trace", action="store_true", help="do not write a Rerun trace")
    _add_trace_options(p)
    p.add_argument("--json", default=None, help="also write the error rows and timings to this JSON file")
    p.add_argument(
        "--heatmaps",
        choices=["simulated", "learned"],
        default="simulated",
        help="simulated (the synthetic sensor's) or learned (the segmentation network on the RGB image)",
    )

    p = sub.add_parser("localize", help="localise the objects of a scene folder, write OUT/estimate.json")
    p.add_argument(
        "scene", help="scene folder (README, 'Scene folders'), or a folder of scene folders (batch)"
    )
    p.add_argument("--out", required=True, help="output folder (batch: OUT/<scene>/estimate.json)")
    _add_run_options(p)
    p.add_argument("--trace", action="store_true", help="write OUT/trace.rrd (Rerun)")
    _add_trace_options(p)
    p.add_argument(
        "--heatmaps",
        choices=["auto", "learned"],
        default="auto",
        help="auto: the folder's heatmaps, the segmentation network for objects without; learned: the "
        "network for every object",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="batch: keep each scene whose OUT/<scene>/run.json says it was solved with these settings from "
        "these files, and run the others",
    )
    from wbp.distributed import add_scaleout_options

    add_scaleout_options(p)

    try:
        from wbp.apps.synth_cmd import add_synth_parser
    except ImportError:  # pragma: no cover - only while the synth command is absent
        add_synth_parser = None
    if add_synth_parser is not None:
        add_synth_parser(sub)

    try:
        from wbp.apps.bench_cmd import add_bench_parser
    except ImportError:  # pragma: no cover
        add_bench_parser = None
    if add_bench_parser is not None:
        add_bench_parser(sub)

    try:
        from wbp.apps.eval_cmd import add_eval_parser
    except ImportError:  # pragma: no cover
        add_eval_parser = None
    if add_eval_parser is not None:
        add_eval_parser(sub)

    try:
        from wbp.apps.seg_cmd import add_train_seg_parser
    except ImportError:  # pragma: no cover
        add_train_seg_parser = None
    if add_train_seg_parser is not None:
        add_train_seg_parser(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM (a job scheduler's or a supervisor's stop), raised in the main thread like Ctrl-C's
    KeyboardInterrupt so that the run stops the same way (by default SIGTERM ended the process at once and
    left its worker processes running)."""


def _terminated(signum, frame) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    on_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminated) if on_main else None
    try:
        return _main(argv)
    finally:
        if previous is not None:  # None: a handler not set from Python, which cannot be put back
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from wbp import quiet_warp

    quiet_warp()
    if args.command is None:
        parser.print_help()
        return 0
    try:
        if args.command == "demo":
            from wbp.apps.localize_cmd import run_demo

            return run_demo(args)
        if args.command == "localize":
            from wbp.apps.localize_cmd import run_localize

            return run_localize(args)
        return args.func(args)
    except WbpError as e:
        print(f"wbp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.filename is None:  # not about a path the user gave: a defect, keep its traceback
            raise
        print(f"wbp {args.command}: error: {e.filename}: {e.strerror or e}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"wbp {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"wbp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
