"""Accuracy of solver variants on clean single-tool frames (CPU-sized), for tuning the method's defaults.

Each frame holds one tool in a random flat pose 0.6-0.8 m from a 160x120 camera, with heatmaps equal to the
part masks and noise-free depth (tests/test_solver.py's ``make_frame``), so a failure is a search failure,
not a likelihood one. Prints mean / median ADD and pass rates per variant.

    python benchmarks/accuracy_single.py '{"paper": {"init_oversample": 1, "flip_prob": 0,
                                           "depth_sigma": 0.01}, "default": {}}'
"""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from wbp import quiet_warp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_solver import CONFIG, make_frame  # noqa: E402

from wbp import metrics  # noqa: E402
from wbp.solver import Solver  # noqa: E402

TOOLS = ["longnose_pliers", "lineman_pliers_a", "clamp", "hammer", "boxcutter", "flashlight"]
SEEDS = range(20, 25)


def main(argv: list[str]) -> None:
    quiet_warp()
    variants = json.loads(argv[0]) if argv else {"default": {}}
    device = argv[1] if len(argv) > 1 else "cpu"
    frames = {(t, s): make_frame(t, seed=s, device=device) for t in TOOLS for s in SEEDS}
    for name, overrides in variants.items():
        errors = []
        for model, frame, gt, _ in frames.values():
            cfg = dataclasses.replace(CONFIG, max_rays=16, n_particles=200, n_iterations=60, **overrides)
            est = Solver([model], frame, cfg, device).run()[model.name]
            errors.append(100 * metrics.object_errors(model, gt, est.parts)["object"]["add"])
        e = np.array(errors)
        print(
            f"{name:<12} n={len(e)} ADD mean {e.mean():.2f} cm, median {np.median(e):.2f} cm, "
            f"<4 cm {np.mean(e < 4):.2f}, <2 cm {np.mean(e < 2):.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:])
