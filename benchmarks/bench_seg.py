"""Per-part IoU of segmentation weights on held-out synthetic scenes (seeds the training never saw).

The test scenes come from base seed ``--seed`` (``wbp.synth.scene_seed``; training uses ``TrainConfig.seed``,
0 by default, and the record's ``scene_stream``: any test seed among the training or validation scenes stops
the run), uncluttered or cluttered by seed parity (``wbp.seg.scene_clutter``), with 2-8 tools, rendered at the
weights' training frame size. IoU is taken at threshold 0.5, with intersections and unions summed over all
scenes of a split; the mean runs over the part classes present in the split. Writes ``<out>.json`` and
``<out>.md``.

Usage: python benchmarks/bench_seg.py [--weights wbp/assets/seg_weights.pt] [--scenes 40] [--seed 1000]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import torch

from wbp import quiet_warp
from wbp.seg import WEIGHTS_PATH, evaluate, load_weights, make_scenes, scene_clutter, training_seeds
from wbp.synth import scene_seed

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "seg_iou"


def main(argv: list[str] | None = None) -> int:
    """Evaluate, write the JSON and Markdown tables, print the summary; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=str(WEIGHTS_PATH), help="weights file (default: the shipped ones)")
    p.add_argument("--scenes", type=int, default=40, help="held-out scenes (default 40)")
    p.add_argument("--seed", type=int, default=1000, help="base seed of the test scenes (default 1000)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--synth-device", default="cpu", help="Warp device to render the scenes on (default cpu)")
    p.add_argument("--workers", type=int, default=2, help="processes generating scenes (default 2)")
    p.add_argument("--out", default=str(RESULTS), help="output path without suffix")
    args = p.parse_args(argv)
    quiet_warp()
    torch.set_num_threads(2)
    weights = pathlib.Path(args.weights)
    record_path = weights.with_suffix(".json")
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    model, _, (w, h) = load_weights(weights, args.device)
    seeds = [scene_seed(args.seed, i) for i in range(args.scenes)]
    # The training and validation seeds of the stream the record names (wbp synth's for a record without one).
    seen = training_seeds(weights) or set()
    overlap = len(seen.intersection(seeds))
    if overlap:
        raise SystemExit(f"{overlap} test seeds were training or validation scenes: pick another --seed")
    t0 = time.perf_counter()
    data = make_scenes(seeds, w, h, args.synth_device, progress=sys.stderr.isatty(), workers=args.workers)
    splits = {
        "all": data,
        "uncluttered": data.subset({s for s in data.seeds if scene_clutter(s) == "none"}),
        "cluttered": data.subset({s for s in data.seeds if scene_clutter(s) == "high"}),
    }
    result = {
        "weights": str(weights.name),
        "training": {
            k: record.get(k) for k in ("command", "seed", "scenes", "epochs", "device", "val_mean_iou")
        },
        "test": {"base_seed": args.seed, "scenes": len(data.seeds), "frame_res": [w, h], "threshold": 0.5},
        "splits": {},
    }
    for name, d in splits.items():
        m = evaluate(model, d, args.device)
        result["splits"][name] = {"scenes": len(d.seeds), **m}
    seconds = time.perf_counter() - t0
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    out.with_suffix(".md").write_text(_markdown(result))
    for name, r in result["splits"].items():
        print(
            f"{name:<12} {r['scenes']:3d} scenes: mean part IoU {r['mean_iou']:.3f}, "
            f"background {r['background_iou']:.3f}"
        )
    print(f"wrote {out.with_suffix('.md')} and .json ({seconds:.0f} s)")
    return 0


def _markdown(r: dict) -> str:
    t, tr = r["test"], r["training"]
    n = tr.get("scenes") or {}
    val = tr.get("val_mean_iou")
    lines = [
        f"# Segmentation IoU on held-out synthetic scenes ({r['weights']})",
        "",
        f"Weights trained by `{tr.get('command')}` on {tr.get('device')} (seed {tr.get('seed')}, "
        f"{n.get('train')} train / {n.get('val')} validation scenes, {tr.get('epochs')} epochs, "
        f"validation mean IoU {'-' if val is None else f'{val:.3f}'}).",
        "",
        f"Test: {t['scenes']} scenes from base seed {t['base_seed']} (no training or validation seed among "
        f"them), {t['frame_res'][0]}x{t['frame_res'][1]}, IoU at threshold {t['threshold']}, summed over the "
        "scenes of a split; the mean runs over the parts present. Made by `python benchmarks/bench_seg.py`.",
        "",
        "| split | scenes | mean part IoU | background IoU |",
        "|---|---|---|---|",
    ]
    for name, s in r["splits"].items():
        lines.append(f"| {name} | {s['scenes']} | {s['mean_iou']:.3f} | {s['background_iou']:.3f} |")
    lines += ["", "| part | all | uncluttered | cluttered |", "|---|---|---|---|"]
    for part in r["splits"]["all"]["per_class"]:
        cells = [r["splits"][k]["per_class"].get(part) for k in ("all", "uncluttered", "cluttered")]
        lines.append(f"| {part} | " + " | ".join("-" if c is None else f"{c:.3f}" for c in cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
