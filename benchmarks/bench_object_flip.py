"""Cost of the object flips (``Config.object_flip_every``) next to one full iteration.

The flips run after every object_flip_every-th iteration, so ``bench_iteration.py``'s medians do not show
them. For each object ("clamp", "scene8", 640x480, as in bench_iteration) and jitter, this times one call of
``Solver.object_flips`` (on CUDA the replay of their graph, as in a run) and one full step (medians over
--repeats, after warm-up; CUDA events on CUDA, synchronised perf_counter on the CPU) and reports the
amortised share: flip_ms / (every * step_ms).

Rows go to benchmarks/results/object_flip.json (other devices' rows kept): {"device", "object",
"n_particles", "jitter", "top", "refine_rounds", "refine_samples", "roll", "candidates", "flip_ms",
"step_ms", "every", "amortised_pct", "coarse_rays", "rescored"} (roll: ``Config.object_flip_roll``, 0 without
roll turns; top: ``Config.object_flip_top``, the best exact turns that get jittered copies (0 all), timed for
jitter > 1 only; candidates: columns scored per call, refinement not counted; coarse_rays:
``Config.object_flip_coarse_rays``, the candidates' ray cap on a first look (0: none), and rescored the
columns scored again at max_rays after it).

Usage: python benchmarks/bench_object_flip.py [--device cpu|cuda:0] [--particles 300] [--jitter 1,8]
       [--refine 0,3] [--roll 0,0.5] [--top 0,4] [--coarse 0,16]
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys

import warp as wp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_iteration import build_scene  # noqa: E402

from wbp import quiet_warp  # noqa: E402
from wbp.benchutil import device_name, merge_rows, time_calls  # noqa: E402
from wbp.solver import Solver  # noqa: E402
from wbp.types import Config  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "object_flip.json"


def timed_ms(fn, device: str, repeats: int) -> float:
    """Median time [ms] of fn() over repeats (``wbp.benchutil.time_calls``)."""
    return statistics.median(time_calls(fn, device, repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--objects", default="clamp,scene8")
    ap.add_argument("--particles", type=int, default=300)
    ap.add_argument("--jitter", default="1,8")
    ap.add_argument("--refine", default="0,3", help="refinement rounds to time (Config.object_flip_refine)")
    ap.add_argument(
        "--roll",
        default=f"0,{Config.object_flip_roll}",
        help="roll-turn angles to time (Config.object_flip_roll)",
    )
    ap.add_argument(
        "--top",
        default="0,4",
        help="best exact turns jittered (Config.object_flip_top; 0: every turn, the default)",
    )
    ap.add_argument(
        "--coarse",
        default="0,16",
        help="ray caps of a coarse first look (Config.object_flip_coarse_rays; 0: none, the default), timed "
        "with the first --top",
    )
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    quiet_warp()
    dev = str(wp.get_device(args.device))
    rows = []
    for obj in args.objects.split(","):
        models, frame, names = build_scene(obj, args.width, args.height, seed=0, device=dev)
        tops = [int(k) for k in args.top.split(",")]
        coarse = [int(c) for c in args.coarse.split(",")]
        variants = [
            (int(j), int(r), float(a), k, c)
            for j in args.jitter.split(",")
            for r in args.refine.split(",")
            for a in args.roll.split(",")
            for k in (tops if int(j) > 1 else tops[:1])  # without copies the top turns change nothing
            for c in (coarse if k == tops[0] else coarse[:1])
        ]
        for jitter, refine, roll, top, coarse_rays in variants:
            cfg = Config(
                n_particles=args.particles,
                object_flip_jitter=jitter,
                object_flip_refine=refine,
                object_flip_roll=roll,
                object_flip_top=top,
                object_flip_coarse_rays=coarse_rays,
            )
            solver = Solver(models, frame, cfg, dev, object_names=names)
            for _ in range(3):
                solver.step()
            solver.object_flips()  # on CUDA: captures their graph
            step_ms = timed_ms(solver.step, dev, args.repeats)
            flip_ms = timed_ms(solver.object_flips, dev, args.repeats)
            row = {
                "device": device_name(dev),
                "object": obj,
                "n_particles": args.particles,
                "jitter": jitter,
                "top": top,
                "refine_rounds": cfg.object_flip_refine,
                "refine_samples": cfg.object_flip_refine_samples,
                "roll": cfg.object_flip_roll,
                "candidates": solver.flip_buffers.n_candidates,
                "coarse_rays": coarse_rays,
                "rescored": solver.flip_buffers.n_rescore + (jitter if coarse_rays else 0),
                "flip_ms": round(flip_ms, 3),
                "step_ms": round(step_ms, 3),
                "every": cfg.object_flip_every,
                "amortised_pct": round(100.0 * flip_ms / (cfg.object_flip_every * step_ms), 2),
            }
            rows.append(row)
            print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    merge_rows(args.out, rows)


if __name__ == "__main__":
    main()
