"""Scale-out benchmark: scenes per second of the evaluation's per-scene work on 1..K worker processes.

The work is ``wbp.eval.eval_scene`` (every method asked for on one benchmark scene) over a small eval set
(``wbp.eval.benchmark_scenes``, generated into the cache on first use), spread with
``wbp.distributed.map_scenes``. For k = 1..len(devices) the scenes run on the first k devices, one spawned
worker process each (``mode`` "pool": the k = 1 row also pays for one worker's start, so the rows compare
like with like); an in-process row (``mode`` "in-process", warm kernels) is the plain single-process
baseline. Wall times include starting the workers (spawn, imports, Warp init, kernel cache load: a few
seconds per process), so small scene sets understate the steady-state speed-up.

Rows {"device", "device_name", "mode", "workers", "scenes", "seconds", "scenes_per_s", "efficiency"} go to
benchmarks/results/scaleout.json, replacing earlier rows of the same device list; efficiency is
scenes_per_s / (workers * scenes_per_s of the 1-worker pool row).

Usage: python benchmarks/bench_scaleout.py --devices cuda:0,cuda:1 [--scenes 16] [--width 640 --height 480]
       python benchmarks/bench_scaleout.py --devices cpu,cpu --scenes 6 --width 160 --height 120
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "scaleout.json"


def _run(jobs, devices, pool: bool) -> tuple[float, int]:
    from wbp.distributed import _process_pool, map_scenes
    from wbp.eval import eval_scene

    t0 = time.perf_counter()
    if pool:  # even for one device, so that every row pays for its workers' start
        results = _process_pool(eval_scene, jobs, devices, progress=False)
    else:
        results = map_scenes(eval_scene, jobs, devices[:1], progress=False)
    seconds = time.perf_counter() - t0
    failed = [r.one_line() for r in results if not r.ok]
    if failed:
        raise RuntimeError(f"{len(failed)} scene(s) failed: {failed[0]}")
    return seconds, len(results)


def main() -> None:
    """Run the benchmark and write benchmarks/results/scaleout.json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", default="cpu,cpu", help="comma-separated devices (default: cpu,cpu)")
    ap.add_argument("--scenes", type=int, default=6, help="eval scenes (default: 6)")
    ap.add_argument("--methods", default="MP+RGB-D", help="comma-separated methods (default: MP+RGB-D)")
    ap.add_argument("--particles", type=int, default=50, help="particles per part (default: 50)")
    ap.add_argument("--iterations", type=int, default=15, help="iterations (default: 15)")
    ap.add_argument("--width", type=int, default=160, help="image width (default: 160)")
    ap.add_argument("--height", type=int, default=120, help="image height (default: 120)")
    ap.add_argument("--cache", default=os.environ.get("WBP_CACHE") or str(pathlib.Path.home() / ".cache/wbp"))
    ap.add_argument("--out", default=str(RESULTS), help="results JSON")
    args = ap.parse_args()

    import warp as wp

    from wbp.distributed import parse_devices
    from wbp.eval import EvalSettings, SceneJob, benchmark_scenes, device_name

    wp.config.log_level = getattr(wp, "LOG_WARNING", 30)
    devices = parse_devices(args.devices)
    n_u = max(1, round(args.scenes * 20 / 37))
    scenes = benchmark_scenes(args.cache, n_u, args.scenes - n_u, 0.5, args.width, args.height, devices[0])
    settings = EvalSettings(particles=args.particles, iterations=args.iterations)
    methods = [m.strip() for m in args.methods.split(",")]
    jobs = [SceneJob(scene=s, methods=methods, settings=settings) for s in scenes]
    label = ",".join(devices)
    names = ", ".join(sorted({device_name(d) for d in devices}))
    print(f"{len(jobs)} scenes, {methods}, {args.particles} particles x {args.iterations} it, on {names}")

    _run(jobs[:1], devices, pool=False)  # warm-up: kernel compilation / cache in this process
    rows = []
    seconds, n = _run(jobs, devices, pool=False)
    rows.append({"mode": "in-process", "workers": 1, "scenes": n, "seconds": seconds})
    for k in range(1, len(devices) + 1):
        seconds, n = _run(jobs, devices[:k], pool=True)
        rows.append({"mode": "pool", "workers": k, "scenes": n, "seconds": seconds})
    base = next(r for r in rows if r["mode"] == "pool" and r["workers"] == 1)
    base_rate = base["scenes"] / base["seconds"]
    for r in rows:
        r["scenes_per_s"] = r["scenes"] / r["seconds"]
        r["efficiency"] = r["scenes_per_s"] / (r["workers"] * base_rate)
        r.update({"device": label, "device_name": names, "cpu_count": os.cpu_count()})
        r["host"] = platform.node()
        print(
            f"  {r['mode']:<10} workers={r['workers']}  {r['seconds']:7.2f} s  "
            f"{r['scenes_per_s']:6.3f} scenes/s  efficiency {r['efficiency']:.2f}"
        )
    out = pathlib.Path(args.out)
    old = json.loads(out.read_text()) if out.exists() else []
    keep = [r for r in old if r.get("device") != label]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(keep + rows, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
