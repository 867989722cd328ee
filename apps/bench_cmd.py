"""``wbp bench``: time one NBP iteration per stage against the particle count (benchmarks/bench_iteration.py).

The benchmark lives in the repository's ``benchmarks/`` folder, which is not part of the installed package;
``wbp bench`` loads it from the source checkout that ``wbp.apps`` is installed from (editable install).
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path
from types import ModuleType

from wbp.types import WbpError

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_iteration.py"
"""The benchmark script run by ``wbp bench``."""

OBJECTS = ("clamp", "scene8")
"""Benchmark objects: the clamp alone, and all eight tools in a cluttered scene."""


def add_bench_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand to the ``wbp`` parser.

    Args:
        subparsers: The ``wbp`` parser's subparsers.

    Returns:
        The ``bench`` parser; its ``func`` default is ``run_bench``.
    """
    p = subparsers.add_parser(
        "bench",
        help="time an NBP iteration per stage against the particle count (JSON rows and a plot)",
        description="Time set-up, compile, graph capture and the steady-state iteration (per stage) of the "
        "solver on synthetic scenes (the clamp alone; all eight tools in clutter), plus an Open3D peer of "
        "the unary for the clamp; writes JSON rows and a log-log plot and prints a table. The rows replace "
        "the earlier rows of the results file measured on this device (and CPU or GPU model) with the same "
        "settings (width, height, method, --message-particles, seed), or with --merge only those of the same "
        "object, N and stage; rows of other devices or settings are kept.",
    )
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    p.add_argument(
        "--particles",
        default=None,
        help="comma-separated particles per part, e.g. 300,1000 (default: cpu clamp 300,1000 and "
        "scene8 300; cuda 300 ... 100000)",
    )
    p.add_argument("--objects", default=None, help="comma-separated: clamp, scene8 (default: both)")
    p.add_argument("--iterations", type=int, default=None, help="timed iterations (default: 50)")
    p.add_argument(
        "--warmup", type=int, default=None, help="untimed steps first, >= 1 (default: 5 cpu, 20 cuda)"
    )
    p.add_argument(
        "--out",
        default=None,
        help="results .json file (default: benchmarks/results/iteration.json); the .png plot goes beside it",
    )
    p.add_argument(
        "--peer",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="time the Open3D RaycastingScene peer of the unary, clamp only (default: when open3d imports)",
    )
    p.add_argument(
        "--peer-budget", type=float, default=None, help="peer seconds per N before stopping, >= 0 (60)"
    )
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help="skip an N whose timing would take longer [s] (0: no limit)",
    )
    p.add_argument(
        "--message-particles", type=int, default=None, help="M = min(N, this); 0: M = N (default: 1000)"
    )
    p.add_argument("--width", type=int, default=None, help="image width [px], >= 8 (default: 640)")
    p.add_argument("--height", type=int, default=None, help="image height [px], >= 8 (default: 480)")
    p.add_argument(
        "--merge",
        action="store_true",
        help="replace only earlier rows of the same device, settings, object, N and stage; an N skipped over "
        "--budget keeps its earlier measured rows",
    )
    p.add_argument(
        "--warm-cache",
        action="store_true",
        help="use the kernel cache (compile_s is a load time; default: a private one, deleted after the run)",
    )
    p.set_defaults(func=run_bench)
    return p


def load_benchmark() -> ModuleType:
    """Import benchmarks/bench_iteration.py from the source checkout.

    Raises:
        WbpError: The checkout (and so the benchmark) is not there, as in a non-editable install.
    """
    if not BENCHMARK.is_file():
        raise WbpError(f"wbp bench needs the source checkout: {BENCHMARK} not found")
    spec = importlib.util.spec_from_file_location("wbp_bench_iteration", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_argv(args: argparse.Namespace) -> list[str]:
    """The benchmark's command line for parsed ``wbp bench`` arguments (options left unset are left out)."""
    argv: list[str] = []
    for name in (
        "device",
        "particles",
        "objects",
        "iterations",
        "warmup",
        "out",
        "peer_budget",
        "budget",
        "message_particles",
        "width",
        "height",
    ):
        value = getattr(args, name, None)
        if value is not None:
            argv += [f"--{name.replace('_', '-')}", str(value)]
    if args.peer is not None:
        argv.append("--peer" if args.peer else "--no-peer")
    argv += ["--merge"] * bool(args.merge) + ["--warm-cache"] * bool(args.warm_cache)
    return argv


def run_bench(args: argparse.Namespace) -> int:
    """Run ``wbp bench``: the benchmark's ``main`` (which prints the table of results).

    Args:
        args: Parsed arguments of the ``bench`` subcommand.

    Returns:
        The benchmark's exit code.

    Raises:
        WbpError: An argument is out of range, the device is not available, --out cannot take the rows (the
            benchmark's ``check_args`` and ``check_out``, before any timing) or the benchmark is missing.
    """
    if args.iterations is not None and args.iterations < 1:
        raise WbpError(f"--iterations must be >= 1, got {args.iterations}")
    if args.particles is not None:
        try:
            counts = [int(t) for t in args.particles.split(",") if t]
        except ValueError:
            raise WbpError(f"--particles must be comma-separated integers, got {args.particles!r}") from None
        if not counts or min(counts) < 1:
            raise WbpError(f"--particles must be positive, got {args.particles!r}")
    if args.objects is not None:
        unknown = [o for o in args.objects.split(",") if o not in OBJECTS]
        if unknown:
            raise WbpError(f"--objects: unknown {unknown}; choose from {', '.join(OBJECTS)}")
    return load_benchmark().main(bench_argv(args))
