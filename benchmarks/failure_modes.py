"""Why instances fail: search failures (the ground truth scores better than the estimate) against likelihood
failures (the estimate scores at least as well), on benchmark scenes.

For every instance, after the solver's run, the object's score is evaluated at the estimate and at the
ground truth with the solver's own kernels: the sum over parts of log phi (the unary) plus the sum over
joints of log psi at the pose pair (the pairwise at the implied joint value). A failure (ADD >= 4 cm)
whose ground truth scores higher was lost by the search (more particles, iterations or better moves would
help); one whose estimate scores at least as high is a failure of the likelihood (the observation, as the
unary sees it, prefers the wrong pose). ADD-S < 1 cm on a failure marks a symmetric twin. Each part's row
also says how much of its heat lies on its own visible pixels (``heat_own``; the simulated heatmaps, like a
network's, put some of a part's heat on look-alike parts of other tools).

    python benchmarks/failure_modes.py --cluttered 6 --uncluttered 6 --seeds 0 1 --out /tmp/fm.json
    python benchmarks/failure_modes.py --annotate /tmp/fm.json    # add heat_own to an older file's rows

Prints a per-class summary and writes one JSON row per instance and seed.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np
import warp as wp

from wbp import quiet_warp
from wbp.eval import EvalSettings, benchmark_scenes
from wbp.geometry import matrix_to_pq
from wbp.messages import launch_joint_state
from wbp.metrics import object_errors
from wbp.render import Renderer
from wbp.solver import Solver


def pose_scores(solver: Solver, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """log phi per part, unary stats per part and log psi per joint of one pose per part (n_parts, 4, 4)."""
    P, dev = solver.n_parts, solver.device
    pq = matrix_to_pq(poses).astype(np.float32)
    slots = np.repeat(pq[:, None], solver.n_cap, axis=1)
    arr = wp.array(slots, dtype=wp.transform, device=dev)
    lu = wp.zeros((P, solver.n_cap), dtype=float, device=dev)
    st = wp.zeros((P, solver.n_cap), dtype=wp.vec4, device=dev)
    solver._unary(arr, lu, st)
    cfg = solver.config
    psi = wp.zeros(max(1, solver.joints.n_joints), dtype=float, device=dev)
    q = wp.zeros_like(psi)
    if solver.joints.n_joints:
        launch_joint_state(
            solver.joints, wp.array(pq, dtype=wp.transform, device=dev), cfg.sigma_t, cfg.sigma_r, psi, q, dev
        )
    return lu.numpy()[:, 0], st.numpy()[:, 0], psi.numpy()[: solver.joints.n_joints]


def heat_on_own_pixels(scene, models: dict, names: list[str], device: str) -> dict[str, dict[str, float]]:
    """Fraction of each part's heat on the pixels where that part is visible, by object and part name.

    The ground-truth poses of every localised object are rendered together, so a tool hides another; the
    distractors are not rendered, so the pixels they hide count as the part's own (an upper bound there).
    A part with no heat gets 0.
    """
    keys = [(n, p.name) for n in names for p in models[n].parts]
    renderer = Renderer([p.mesh for n in names for p in models[n].parts], device)
    poses = np.stack([scene.gt[n][part] for n, part in keys])
    f = scene.frame
    label = np.asarray(renderer.render(poses, f.K, f.width, f.height).label).reshape(f.height, f.width)
    out: dict[str, dict[str, float]] = collections.defaultdict(dict)
    for g, (n, part) in enumerate(keys):
        heat = f.heatmaps.get(n, {}).get(part)
        total = 0.0 if heat is None else float(np.sum(heat, dtype=np.float64))
        out[n][part] = float(np.sum(heat[label == g], dtype=np.float64)) / total if total > 0 else 0.0
    return dict(out)


def annotate(path: Path, device: str) -> None:
    """Add ``heat_own`` to the part rows of an existing rows file (no solver runs), in place."""
    data = json.loads(path.read_text())
    a = data["args"]
    scenes = benchmark_scenes(
        a["cache"],
        a["first"] + a["uncluttered"],
        a["first"] + a["cluttered"],
        width=a["width"],
        height=a["height"],
        device=device,
        progress=False,
    )
    own = {}
    for bs in scenes:
        if any(r["scene"] == bs.name for r in data["rows"]):
            scene, models = bs.load()
            own[bs.name] = heat_on_own_pixels(scene, models, [o.name for o in scene.objects], device)
    for r in data["rows"]:
        for part, v in r["parts"].items():
            v["heat_own"] = own[r["scene"]][r["object"]][part]
    path.write_text(json.dumps(data, indent=1))
    summarise(data["rows"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--uncluttered", type=int, default=6)
    ap.add_argument("--cluttered", type=int, default=6)
    ap.add_argument("--first", type=int, default=0, help="first scene index of each split")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--particles", type=int, default=150)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--method", default="MP+RGB-D")
    ap.add_argument("--config", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "wbp"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None, help="write the rows here (JSON)")
    ap.add_argument("--annotate", type=Path, default=None, help="add heat_own to this rows file and stop")
    args = ap.parse_args()
    quiet_warp()
    if args.annotate:
        annotate(args.annotate, args.device)
        return
    scenes = benchmark_scenes(
        args.cache,
        args.first + args.uncluttered,
        args.first + args.cluttered,
        width=args.width,
        height=args.height,
        device=args.device,
        progress=False,
    )
    scenes = [s for s in scenes if int(s.name.split("_")[1]) >= args.first]
    rows = []
    t_start = time.perf_counter()
    for seed in args.seeds:
        settings = EvalSettings(
            particles=args.particles, iterations=args.iterations, seed=seed, config=tuple(args.config)
        )
        cfg = settings.solver_config(args.method)
        for bs in scenes:
            scene, models = bs.load()
            meta = json.loads((bs.folder / "synth.json").read_text())
            names = [o.name for o in scene.objects]
            solver = Solver([models[n] for n in names], scene.frame, cfg, args.device, object_names=names)
            est = solver.run()
            est_poses = solver.best_poses()
            gt_poses = np.stack([scene.gt[n][p.name] for n in names for p in models[n].parts])
            lu_e, st_e, psi_e = pose_scores(solver, est_poses)
            lu_g, st_g, psi_g = pose_scores(solver, gt_poses)
            own = heat_on_own_pixels(scene, models, names, args.device)
            p0 = j0 = 0
            for n in names:
                m = models[n]
                ps, js = slice(p0, p0 + len(m.parts)), slice(j0, j0 + len(m.joints))
                err = object_errors(m, scene.gt[n], est[n].parts)
                heat = scene.frame.heatmaps.get(n, {})
                rows.append(
                    {
                        "scene": bs.name,
                        "seed": seed,
                        "object": n,
                        "class": m.name,
                        "add_cm": 100 * err["object"]["add"],
                        "adds_cm": 100 * err["object"]["add_s"],
                        "score_est": float(lu_e[ps].sum() + psi_e[js].sum()),
                        "score_gt": float(lu_g[ps].sum() + psi_g[js].sum()),
                        "parts": {
                            p.name: {
                                "add_cm": 100 * err["parts"][p.name]["add"],
                                "visible": meta["visible_fraction"][n][p.name],
                                "heat": float(np.sum(heat[p.name])) if p.name in heat else 0.0,
                                "heat_own": own[n][p.name],
                                "log_phi_est": float(lu_e[p0 + i]),
                                "log_phi_gt": float(lu_g[p0 + i]),
                                "mask_est": float(st_e[p0 + i][0]),
                                "mask_gt": float(st_g[p0 + i][0]),
                            }
                            for i, p in enumerate(m.parts)
                        },
                        "log_psi_est": psi_e[js].tolist(),
                        "log_psi_gt": psi_g[js].tolist(),
                        "pose_est": est_poses[ps].tolist(),
                        "pose_gt": gt_poses[ps].tolist(),
                    }
                )
                p0 += len(m.parts)
                j0 += len(m.joints)
            print(f"seed {seed} {bs.name}: done ({time.perf_counter() - t_start:.0f} s)", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    summarise(rows)


def kind(row: dict) -> str:
    """ "pass", "symmetric" (ADD-S < 1 cm), "search" or "likelihood" for one instance."""
    if row["add_cm"] < 4.0:
        return "pass"
    if row["adds_cm"] < 1.0:
        return "symmetric"
    return "search" if row["score_gt"] > row["score_est"] else "likelihood"


def summarise(rows: list[dict]) -> None:
    by = collections.defaultdict(collections.Counter)
    for r in rows:
        by[r["class"]][kind(r)] += 1
        by["all"][kind(r)] += 1
    add = np.array([r["add_cm"] for r in rows])
    print(
        f"\n{len(rows)} instances, ADD mean {add.mean():.2f} cm, median {np.median(add):.2f}, "
        f"< 4 cm {np.mean(add < 4):.3f}"
    )
    print(f"{'class':<18} {'n':>4} {'pass':>5} {'sym':>5} {'search':>7} {'lik':>5}")
    for c in sorted(by, key=lambda c: (c == "all", c)):
        k = by[c]
        print(
            f"{c:<18} {sum(k.values()):>4} {k['pass']:>5} {k['symmetric']:>5} {k['search']:>7} "
            f"{k['likelihood']:>5}"
        )
    print("\nfailures (ADD >= 4 cm):")
    for r in rows:
        if r["add_cm"] >= 4.0:
            parts = ", ".join(
                f"{p.split('_')[-1]} {v['add_cm']:.1f}cm vis {v['visible']:.2f} heat {v['heat']:.0f} "
                f"own {v.get('heat_own', float('nan')):.2f} phi {v['log_phi_est']:.2f}/{v['log_phi_gt']:.2f}"
                for p, v in r["parts"].items()
            )
            print(
                f"  {r['scene']} s{r['seed']} {r['object']:<17} {kind(r):<10} ADD {r['add_cm']:.1f} "
                f"score est/gt {r['score_est']:.2f}/{r['score_gt']:.2f} | {parts}"
            )


if __name__ == "__main__":
    main()
