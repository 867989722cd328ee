"""Render one cluttered eight-tool synthetic scene at 640 x 480 and save a picture of it.

    python benchmarks/make_example_png.py [--seed S] [--device cpu] [--out PNG]

writes benchmarks/results/synthetic_scene.png by default: a 2 x 2 grid of the RGB image, the depth
(colourised, missing pixels black), the instance labels (one colour per part, table grey, distractors
white) and the heatmaps of one tool (the maximum over its parts).
Prints the time ``generate_scene`` takes: the first call (which loads the tool models and the render
kernel) apart from the median of the next ones.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from wbp import quiet_warp  # noqa: E402
from wbp.synth import SynthConfig, generate_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def label_colours(legend: list, seed: int = 1) -> np.ndarray:
    """An RGB colour (0-1) per label: random per part, grey for the table, white for distractors."""
    rng = np.random.default_rng(seed)
    colours = rng.uniform(0.15, 1.0, size=(len(legend), 3))
    for k, what in enumerate(legend):
        if what == "table":
            colours[k] = 0.35
        elif what == "distractor":
            colours[k] = 0.95
    return colours


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after the first")
    parser.add_argument("--out", default=str(RESULTS / "synthetic_scene.png"))
    args = parser.parse_args(argv)
    quiet_warp()
    wp.init()

    config = SynthConfig(clutter="high", n_tools=8)
    start = time.perf_counter()
    result = generate_scene(args.seed, config, args.device)
    first = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        generate_scene(args.seed, config, args.device)
        times.append(time.perf_counter() - start)
    device = wp.get_device(args.device)
    print(f"device {device.alias} ({device.name})")
    print(f"generate_scene 640x480 high clutter 8 tools: first call {first:.2f} s", end="")
    if times:
        print(f", then median {statistics.median(times):.2f} s over {len(times)} calls")
    else:
        print()

    frame = result.scene.frame
    depth = np.ma.masked_equal(frame.depth, 0.0)
    labels = label_colours(result.legend)[np.maximum(result.label, 0)]
    labels[result.label < 0] = 0.0
    tool = max(
        result.visible_fraction,
        key=lambda o: sum(result.visible_masks[o][p].sum() for p in result.visible_masks[o]),
    )
    heat = np.max(np.stack(list(frame.heatmaps[tool].values())), axis=0)

    fig, axes = plt.subplots(2, 2, figsize=(12.8, 9.9))
    axes[0, 0].imshow(frame.rgb)
    axes[0, 0].set_title(f"RGB (seed {args.seed}, {len(result.scene.objects)} tools, high clutter)")
    cmap = matplotlib.colormaps["turbo"].copy()
    cmap.set_bad("black")
    im = axes[0, 1].imshow(depth, cmap=cmap)
    axes[0, 1].set_title("depth [m] (structured-light model; black = missing)")
    fig.colorbar(im, ax=axes[0, 1], fraction=0.035)
    axes[1, 0].imshow(labels)
    axes[1, 0].set_title("instance labels (parts; table grey, distractors white)")
    im = axes[1, 1].imshow(heat, cmap="inferno", vmin=0.0, vmax=1.0)
    fractions = ", ".join(
        f"{p.removeprefix(tool + '_')} {f:.2f}" for p, f in result.visible_fraction[tool].items()
    )
    axes[1, 1].set_title(
        f"heatmaps of {tool} (max over parts; quality {config.quality})\nvisible: {fractions}"
    )
    fig.colorbar(im, ax=axes[1, 1], fraction=0.035)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
