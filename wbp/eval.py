"""The paper's evaluation: a fixed synthetic benchmark, the six methods by name, and Tables 1 and 2.

``wbp.eval`` is also the metrics module (ADD, ADD-S, pass rates are re-exported from ``wbp.metrics``).

- Benchmark (``benchmark_scenes``): 20 uncluttered scenes (clutter "none", ``UNCLUTTERED_TOOLS`` tools each,
  since eight tools rarely fit apart in one view) and 17 cluttered ones (clutter "high", all eight tools):
  20 x 3 + 17 x 8 = 196 object instances, as in the paper. Seeds are fixed (``BENCH_SEED``); scenes are
  generated on demand into a cache folder with a ``manifest.json``. Instances with no visible part (every
  visible fraction 0 in ``synth.json``) are left out and counted. Heatmaps are the simulated ones of
  ``wbp.synth_sensor`` at ``SynthConfig.quality`` (default 0.5), or the segmentation network's
  (``EvalSettings.heatmaps = "learned"``, ``wbp eval --heatmaps learned``).
- Methods (``EVAL_METHODS``): the solver variants of ``wbp.localize.METHODS`` through ``method_config``,
  plus two ICP methods. DRN+ICP: per part, 20 proposals at the centroid of the heatmap-masked depth with
  uniformly random orientations, each refined by point-to-plane ICP (``wbp.icp``), the best fitness (inlier
  fraction within 1 cm, then RMSE) wins; a part with no usable heat takes its pose from a random
  neighbour with an estimate, through the joint at a joint value drawn uniformly within the limits.
  MP+RGB+ICP: ICP of each part of the MP+RGB estimate against its masked depth (parts without masked
  depth keep the MP+RGB pose, which the solver already placed through the joints).
- ``run_eval`` writes ``table1.md/json``, ``table2.md/json``, ``pass_rate.png`` and ``results.jsonl``;
  ``merge_runs`` writes them for several runs together (methods or scenes run apart, runs cut short).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import warp as wp
from tqdm import tqdm

from . import benchutil
from .geometry import back_project, quat_to_matrix
from .icp import icp
from .io import load_scene_models, read_scene, scene_file_hashes, write_scene, write_text_atomic
from .localize import METHODS, PASS_THRESHOLD, localize, method_config
from .metrics import add, add_s, object_errors, pass_rate, pass_rate_curve
from .model import ObjectModel
from .render import build_warp_mesh
from .types import Config, ConfigError, JointType, Scene, SceneError, WbpError

__all__ = [
    "BENCH_SEED",
    "EVAL_METHODS",
    "BenchScene",
    "EvalSettings",
    "SceneJob",
    "add",
    "add_s",
    "benchmark_scenes",
    "check_resume",
    "drn_icp",
    "eval_scene",
    "fill_missing_parts",
    "icp_refine",
    "merge_runs",
    "object_errors",
    "part_clouds",
    "pass_rate",
    "pass_rate_curve",
    "run_eval",
    "run_method",
    "table1",
    "table2",
    "write_tables",
]

EVAL_METHODS = ("DRN+ICP", "Parts-PF", "MP+RGB", "MP+RGB+ICP", "MP+RGB-D+Aug", "MP+RGB-D")
"""Every method of the paper's Table 1, by name."""

CACHE_FORMAT = 3
"""Version of the cached scene folders: 3 = each scene's manifest entry records the ``SynthConfig`` it was
made with and the SHA-256 of its files (a scene of other settings, or one missing, changed or added since, is
generated again), and the folder's name holds the exact quality; 2 = camera.json's K in OpenCV's pixel
convention (1, before: the principal point in pixel-area coordinates). A cache of another version is
regenerated."""

BENCH_SEED = 2019
"""Data-set seed of the benchmark (fixed: every run evaluates the same scenes)."""

RUN_FILE = "run.json"
"""What ``run_eval`` writes first under its output folder: {"device": the headers' device line, "hardware":
["kind (model)"] the rows' seconds are measured on (``--resume`` needs the same), "settings", "methods",
"excluded": {scene: objects left out}, "solver_defaults": the ``Config`` defaults of the code that ran,
"solver_configs": {solver method: the ``Config`` it ran with} (``solver_configs``)}, so that a run cut short
still says how it was made (``merge_runs``)."""

OUTPUT_FILES = ("table1.md", "table1.json", "table2.md", "table2.json", "pass_rate.png")
"""What ``write_tables`` writes under an output folder."""

FAILURES_FILE = "failures.txt"
"""What ``run_eval`` writes under its output folder when a scene failed: each failure and its traceback."""

MERGE_FREE = ("scenes", "excluded_instances")
"""Settings that may differ between merged or resumed runs (they are recounted for the merge)."""


UNCLUTTERED_TOOLS = 3
"""Tools per uncluttered scene: 20 x 3 + 17 x 8 = 196 instances, the paper's count."""


@dataclasses.dataclass
class EvalSettings:
    """Settings of an evaluation run (the paper's unless overridden for smoke runs)."""

    particles: int = 300
    """Particles per part of the solver methods."""
    iterations: int | None = None
    """NBP iterations; None: the paper's (100 for the MP methods, 85 for Parts-PF)."""
    seed: int = 0
    """Seed of the solver and of the ICP proposals."""
    max_rays: int = Config.max_rays
    """Ray cap of the unary (``Config.max_rays``)."""
    n_proposals: int = 20
    """DRN+ICP proposals per part."""
    icp_iterations: int = 25
    """ICP iterations."""
    icp_points: int = 1000
    """At most this many masked-depth points per part are used by ICP (a seeded subsample)."""
    heat_threshold: float = 0.5
    """Heat above which a pixel with depth belongs to a part's masked depth."""
    min_points: int = 10
    """A part with fewer masked-depth points counts as having no heat (ICP methods)."""
    quality: float = 0.5
    """Heatmap quality of the benchmark scenes (recorded in the outputs)."""
    heatmaps: str = "simulated"
    """"simulated": the scenes' own (``wbp.synth_sensor``); "learned": the segmentation network's
    (``wbp.seg.learned_heatmaps`` on each scene's RGB image)."""
    seg_weights: str | None = None
    """Weights of the network for learned heatmaps; None: the shipped ones."""
    config: tuple[str, ...] = ()
    """``NAME=VALUE`` solver overrides, applied after the method's settings (``Config.with_overrides``)."""

    def solver_config(self, method: str) -> Config:
        """The solver configuration of a solver method under these settings."""
        base = Config(n_particles=self.particles, seed=self.seed, max_rays=self.max_rays)
        return method_config(method, base, self.iterations).with_overrides(self.config)


@dataclasses.dataclass
class BenchScene:
    """One benchmark scene folder and what was left out of it."""

    name: str
    """Scene name, e.g. ``uncluttered_003``."""
    folder: Path
    """The scene folder (README, "Scene folders", with synth.json)."""
    clutter: str
    """"uncluttered" or "cluttered"."""
    seed: int
    """Seed the scene was generated from (``wbp.synth.generate_scene``)."""
    excluded: list[str] = dataclasses.field(default_factory=list)
    """Objects with no visible part, left out of the evaluation."""

    def load(self) -> tuple[Scene, dict[str, ObjectModel]]:
        """The scene without its excluded objects, and its object models.

        Raises:
            SceneError: The cached scene does not read (the message names the file and says to delete the
                cache folder, so that the next run generates it again).
        """
        try:
            scene = read_scene(self.folder)
        except (WbpError, OSError, ValueError) as e:  # a damaged cache (JSONDecodeError is a ValueError)
            raise SceneError(
                f"cached benchmark scene {self.folder} does not read ({e}): delete {self.folder.parent} "
                "and run again to generate it anew"
            ) from None
        keep = [o for o in scene.objects if o.name not in self.excluded]
        heat = {k: v for k, v in scene.frame.heatmaps.items() if k not in self.excluded}
        gt = {k: v for k, v in scene.gt.items() if k not in self.excluded} if scene.gt else scene.gt
        scene = dataclasses.replace(
            scene, objects=keep, gt=gt, frame=dataclasses.replace(scene.frame, heatmaps=heat)
        )
        models = load_scene_models(scene)
        for o in keep:
            if o.name not in (gt or {}):
                self._incomplete(f"no ground truth of {o.name} in gt.json")
        return scene, models

    def check_heat(self, scene: Scene, models: dict[str, ObjectModel]) -> None:
        """Raise SceneError unless the scene (``load``) has a heatmap of every part of every object: one
        missing from a cached scene would be a part with no heat, silently."""
        for o in scene.objects:
            for part in models[o.name].parts:
                if part.name not in scene.frame.heatmaps.get(o.name, {}):
                    self._incomplete(f"no heatmap {o.name}/{part.name}.png")

    def _incomplete(self, what: str) -> None:
        raise SceneError(
            f"cached benchmark scene {self.folder} is incomplete ({what}): delete {self.folder.parent} and "
            "run again to generate it anew"
        )


# ---------------------------------------------------------------------------------------------------------
# Benchmark
# ---------------------------------------------------------------------------------------------------------


def _invisible(folder: Path) -> list[str]:
    meta = json.loads((folder / "synth.json").read_text())
    return sorted(o for o, parts in meta["visible_fraction"].items() if all(v == 0 for v in parts.values()))


def _quality_label(quality: float) -> str:
    """The quality in a cache folder's name: two decimals where they give it exactly (``0.50``, the name of
    caches before), else its shortest exact form (``0.504``), so that no two qualities share a folder."""
    two = f"{quality:.2f}"
    return two if float(two) == quality else repr(float(quality))


def _read_manifest(file: Path) -> dict:
    """A cache's ``manifest.json``, or an empty one when there is none; one that does not parse (or is not
    a manifest) is reported on stderr and taken as empty, so that every scene is generated again."""
    if not file.exists():
        return {"scenes": {}}
    try:
        manifest = json.loads(file.read_text())
        if not isinstance(manifest, dict) or not isinstance(manifest.get("scenes"), dict):
            raise ValueError("not a manifest")
        if not all(isinstance(e, dict) for e in manifest["scenes"].values()):
            raise ValueError("not a manifest")
    except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        print(
            f"wbp eval: {file} does not read ({e}): generating the scenes of {file.parent} again",
            file=sys.stderr,
        )
        return {"scenes": {}}
    return manifest


def _write_manifest(file: Path, manifest: dict) -> None:
    """Write a cache's manifest atomically: runs sharing the cache read it while others write."""
    write_text_atomic(file, json.dumps(manifest, indent=1))


def _scene_damage(folder: Path, entry: dict, seed: int, made_with: dict) -> str | None:
    """Why a cached scene cannot stand for the benchmark scene of ``seed`` made with ``made_with`` (the
    ``SynthConfig`` as JSON stores it), or None when it can: other settings, or a file of the folder
    missing, changed or added since it was generated (a scene must be whole: a missing heatmap would
    silently be a part with no heat)."""
    if entry.get("seed") != seed or entry.get("synth_config") != made_with:
        return "was made with other settings"
    files = entry.get("files")
    if not isinstance(files, dict) or not files:
        return "has no record of its files"
    try:
        now = scene_file_hashes(folder) if folder.is_dir() else {}
    except OSError as e:
        return f"does not read ({e})"
    missing = sorted(set(files) - set(now))
    if missing:
        more = f", and {len(missing) - 1} more" if len(missing) > 1 else ""
        return f"is incomplete ({missing[0]} is missing{more})"
    changed = sorted(f for f in files if now[f] != files[f]) + sorted(set(now) - set(files))
    if changed:
        return f"is damaged ({changed[0]} differs from the file generated)"
    return None


def benchmark_scenes(
    cache_dir: str | Path,
    n_uncluttered: int = 20,
    n_cluttered: int = 17,
    quality: float = 0.5,
    width: int = 640,
    height: int = 480,
    device: str = "cpu",
    progress: bool = True,
) -> list[BenchScene]:
    """The benchmark's scenes, generated into ``cache_dir`` on first use (fixed seeds).

    Scene i of each kind always has the same seed (``scene_seed(BENCH_SEED, i)`` uncluttered,
    ``scene_seed(BENCH_SEED, 1000 + i)`` cluttered), so asking for fewer scenes gives a prefix of the full
    benchmark. The folder ``cache_dir/bench_q{quality}_{W}x{H}`` holds the scenes and ``manifest.json``
    (seeds, clutter, tools, excluded objects, and each scene's ``SynthConfig`` and the SHA-256 of its
    files), written after each scene made (a generation cut short keeps those it made). A cached scene is
    reused only when it was made with the same ``SynthConfig`` and its files are those generated; else it
    is generated again (said on stderr), as is every scene of a manifest that does not parse or that other
    generator code wrote (``wbp.synth.generator_digest``: an edit of the generator needs no format bump).

    Args:
        cache_dir: Cache folder (created if missing; not part of the repository).
        n_uncluttered: Uncluttered scenes (paper: 20).
        n_cluttered: Cluttered scenes (paper: 17).
        quality: Heatmap quality in [0, 1] (``SynthConfig.quality``).
        width: Image width [px] (intrinsics scale with it).
        height: Image height [px].
        device: Warp device to render on.
        progress: Show a progress bar while generating.

    Returns:
        The scenes, uncluttered first.
    """
    from .synth import SynthConfig, generate_scene, scene_seed, write_synth_extras

    root = Path(cache_dir) / f"bench_q{_quality_label(quality)}_{width}x{height}"
    root.mkdir(parents=True, exist_ok=True)
    todo = [
        ("uncluttered", "none", UNCLUTTERED_TOOLS, i, scene_seed(BENCH_SEED, i)) for i in range(n_uncluttered)
    ]
    todo += [("cluttered", "high", 8, i, scene_seed(BENCH_SEED, 1000 + i)) for i in range(n_cluttered)]
    manifest_file = root / "manifest.json"
    manifest = _read_manifest(manifest_file)
    header = {
        "format": CACHE_FORMAT,
        "bench_seed": BENCH_SEED,
        "quality": quality,
        "width": width,
        "height": height,
        "generator": _generator(),
    }
    if any(manifest.get(k) != v for k, v in header.items()):
        # Written by an older wbp or for other settings: no scene of it is known to be one of these.
        if manifest["scenes"]:
            why = (
                "by other scene-generator code"
                if all(manifest.get(k) == v for k, v in header.items() if k != "generator")
                else "by another wbp or with other settings"
            )
            print(
                f"wbp eval: the benchmark scenes in {root} were made {why}: generating them again",
                file=sys.stderr,
            )
        manifest = {**header, "scenes": {}}
        _write_manifest(manifest_file, manifest)
    out = []
    for kind, clutter, n_tools, i, seed in tqdm(todo, desc="benchmark scenes", disable=not progress):
        name = f"{kind}_{i:03d}"
        folder = root / name
        cfg = SynthConfig(
            width=width, height=height, clutter=clutter, n_tools=n_tools, quality=quality, seed=seed
        )
        made_with = json.loads(json.dumps(dataclasses.asdict(cfg)))
        entry = manifest["scenes"].get(name)
        damage = None if entry is None else _scene_damage(folder, entry, seed, made_with)
        if damage:
            tqdm.write(f"wbp eval: benchmark scene {folder} {damage}: generating it again", file=sys.stderr)
        if entry is None or damage:
            if manifest["scenes"].pop(name, None) is not None:
                _write_manifest(manifest_file, manifest)  # the scene is rewritten: no entry stands for it
            result = generate_scene(seed, cfg, device)
            write_scene(folder, result.scene)
            write_synth_extras(folder, result)
            entry = {
                "seed": seed,
                "clutter": kind,
                "tools": [o.name for o in result.scene.objects],
                "excluded": _invisible(folder),
                "synth_config": made_with,
                "files": scene_file_hashes(folder),
            }
            manifest["scenes"][name] = entry
            # After each scene: a generation cut short keeps the scenes it made.
            _write_manifest(manifest_file, manifest)
        out.append(BenchScene(name=name, folder=folder, clutter=kind, seed=seed, excluded=entry["excluded"]))
    return out


# ---------------------------------------------------------------------------------------------------------
# ICP methods
# ---------------------------------------------------------------------------------------------------------


def part_clouds(
    scene: Scene, models: dict[str, ObjectModel], settings: EvalSettings, rng: np.random.Generator
) -> dict[tuple[str, str], np.ndarray]:
    """Heatmap-masked depth (heat > threshold, depth > 0) of each part, back-projected to camera-frame points
    through the pixel centres (``wbp.geometry.back_project``, as the unary's rays and the initialisation).

    Parts with fewer than ``settings.min_points`` points are left out; clouds are subsampled (seeded) to
    at most ``settings.icp_points`` points.
    """
    frame = scene.frame
    depth = np.asarray(frame.depth, dtype=np.float64)
    points = back_project(depth, np.asarray(frame.K, dtype=np.float64))
    out = {}
    for obj in scene.objects:
        for part in models[obj.name].parts:
            heat = frame.heatmaps.get(obj.name, {}).get(part.name)
            if heat is None:
                continue
            v, u = np.nonzero((heat > settings.heat_threshold) & (depth > 0))
            if len(v) < settings.min_points:
                continue
            if len(v) > settings.icp_points:
                keep = rng.choice(len(v), settings.icp_points, replace=False)
                v, u = v[np.sort(keep)], u[np.sort(keep)]
            out[(obj.name, part.name)] = points[v, u]
    return out


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def fill_missing_parts(
    model: ObjectModel,
    poses: dict[str, np.ndarray],
    rng: np.random.Generator,
    fallback: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Give every part without a pose one through a joint from a random neighbour that has one.

    The joint value is drawn uniformly within the joint's limits (fixed joints: 0). For a child placed
    from its parent, ``Joint.child_from_parent``; for a parent placed from its child, its inverse. Parts are
    filled outwards until all are placed. When no part has a pose, the root is put at ``fallback``.

    Args:
        model: The object model.
        poses: Camera-from-part poses of the parts that have one, by part name.
        rng: Random generator (neighbour choice and joint values).
        fallback: Root pose when no part has one (default: identity rotation 0.7 m in front of the camera).

    Returns:
        A pose for every part of ``model`` (the given ones unchanged).
    """
    out = {k: np.asarray(v, dtype=np.float64) for k, v in poses.items()}
    names = model.part_names
    if not any(n in out for n in names):
        if fallback is None:
            fallback = np.eye(4)
            fallback[2, 3] = 0.7
        out[names[model.root]] = np.asarray(fallback, dtype=np.float64)
    while any(n not in out for n in names):
        for i, name in enumerate(names):
            if name in out:
                continue
            options = [
                j
                for j in model.joints
                if (j.child == i and names[j.parent] in out) or (j.parent == i and names[j.child] in out)
            ]
            if not options:
                continue
            j = options[int(rng.integers(len(options)))]
            q = 0.0 if j.type == JointType.FIXED else float(rng.uniform(j.lower, j.upper))
            if j.child == i:
                out[name] = j.child_from_parent(out[names[j.parent]], q)
            else:
                child_pose = out[names[j.child]]
                out[name] = child_pose @ np.linalg.inv(j.origin @ j.motion(q) @ j.child_offset)
    return out


class _MeshCache:
    """Warp meshes of parts, built once per (object model, part) and device."""

    def __init__(self, device: str):
        self.device = device
        self.meshes: list[wp.Mesh] = []
        self.index: dict[tuple[int, str], int] = {}

    def get(self, model: ObjectModel, part_name: str) -> int:
        key = (id(model), part_name)
        if key not in self.index:
            part = model.parts[model.part_index(part_name)]
            self.meshes.append(build_warp_mesh(part.mesh, self.device))
            self.index[key] = len(self.meshes) - 1
        return self.index[key]


def _icp_problems(
    keys: list[tuple[str, str]],
    clouds: dict,
    inits: list[np.ndarray],
    models: dict[str, ObjectModel],
    meshes: _MeshCache,
    settings: EvalSettings,
    device: str,
):
    """Run ICP for problems (part key, initial pose); returns the ``ICPResult``."""
    cloud_keys = sorted(set(keys))
    cloud_index = {k: i for i, k in enumerate(cloud_keys)}
    mesh_of = np.array([meshes.get(models[o], p) for o, p in keys], dtype=np.int64)
    cloud_of = np.array([cloud_index[k] for k in keys], dtype=np.int64)
    return icp(
        meshes.meshes,
        [clouds[k] for k in cloud_keys],
        mesh_of,
        cloud_of,
        np.stack(inits),
        device,
        iterations=settings.icp_iterations,
    )


def drn_icp(
    scene: Scene,
    models: dict[str, ObjectModel],
    settings: EvalSettings,
    device: str,
    meshes: _MeshCache | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """The DRN+ICP baseline: per part, ICP from random-orientation proposals at the masked-depth centroid.

    Returns:
        Camera-from-part pose by object and part name.
    """
    rng = np.random.default_rng([settings.seed, 1])
    meshes = meshes or _MeshCache(device)
    clouds = part_clouds(scene, models, settings, rng)
    keys, inits = [], []
    for (o, p), cloud in clouds.items():
        part = models[o].parts[models[o].part_index(p)]
        centroid = cloud.mean(axis=0)
        for R in _random_rotations(rng, settings.n_proposals):
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = centroid - R @ part.center
            keys.append((o, p))
            inits.append(T)
    best: dict[str, dict[str, np.ndarray]] = {o.name: {} for o in scene.objects}
    if keys:
        res = _icp_problems(keys, clouds, inits, models, meshes, settings, device)
        n = settings.n_proposals
        for b in range(len(keys) // n):
            sl = slice(b * n, (b + 1) * n)
            k = int(np.lexsort((res.rmse[sl], -res.fitness[sl]))[0])
            o, p = keys[b * n]
            best[o][p] = res.poses[b * n + k]
    return {
        o.name: fill_missing_parts(models[o.name], best[o.name], rng, _fallback(scene)) for o in scene.objects
    }


def _fallback(scene: Scene) -> np.ndarray:
    """Identity rotation at the median valid depth on the optical axis (a pose when nothing is seen)."""
    d = scene.frame.depth[scene.frame.depth > 0]
    T = np.eye(4)
    T[2, 3] = float(np.median(d)) if d.size else 0.7
    return T


def icp_refine(
    scene: Scene,
    models: dict[str, ObjectModel],
    estimates: dict[str, dict[str, np.ndarray]],
    settings: EvalSettings,
    device: str,
    meshes: _MeshCache | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """ICP of each part of an estimate against its masked depth (MP+RGB+ICP); parts without keep theirs."""
    rng = np.random.default_rng([settings.seed, 2])
    meshes = meshes or _MeshCache(device)
    clouds = part_clouds(scene, models, settings, rng)
    out = {o: dict(parts) for o, parts in estimates.items()}
    keys = [k for k in clouds if k[0] in estimates]
    if keys:
        res = _icp_problems(
            keys, clouds, [estimates[o][p] for o, p in keys], models, meshes, settings, device
        )
        for i, (o, p) in enumerate(keys):
            if res.fitness[i] > 0:
                out[o][p] = res.poses[i]
    return out


def run_method(
    method: str,
    scene: Scene,
    models: dict[str, ObjectModel],
    settings: EvalSettings,
    device: str,
    cache: dict | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Part poses by object for one method on one scene (``cache`` shares MP+RGB with MP+RGB+ICP).

    ``cache["_seconds"][method]`` gets the method's time on the scene, the same whichever ran first: that of
    MP+RGB+ICP holds the MP+RGB solve it refines (run then, or earlier and cached).
    """
    cache = {} if cache is None else cache
    if method in cache:
        return cache[method]
    meshes = cache.setdefault("_meshes", _MeshCache(device))
    seconds = cache.setdefault("_seconds", {})
    t0 = time.perf_counter()
    if method == "DRN+ICP":
        out = drn_icp(scene, models, settings, device, meshes)
    elif method == "MP+RGB+ICP":
        base = run_method("MP+RGB", scene, models, settings, device, cache)
        t_icp = time.perf_counter()
        out = icp_refine(scene, models, base, settings, device, meshes)
        t0 = t_icp - seconds["MP+RGB"]  # as if the solve it refines ran just before
    elif method in METHODS:
        res = localize(scene, models, settings.solver_config(method), device, warn=False)
        out = {o: e.parts for o, e in res.estimates.items()}
    else:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(EVAL_METHODS)}")
    cache[method] = out
    seconds[method] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------------------


def _mean_std(x: list[float]) -> list[float]:
    a = np.asarray(x, dtype=np.float64) * 100.0
    return [float(a.mean()), float(a.std())] if a.size else [math.nan, math.nan]


def table1(rows: Sequence[dict], methods: Sequence[str]) -> dict[str, dict[str, dict]]:
    """Table 1: per method and split, ADD and ADD-S [cm] as [mean, population std] and the count.

    Args:
        rows: Per-instance rows (``results.jsonl``): method, clutter, add, add_s [m].
        methods: Methods, in column order.
    """
    out = {}
    for m in methods:
        out[m] = {}
        for split in ("cluttered", "uncluttered", "overall"):
            sel = [r for r in rows if r["method"] == m and (split == "overall" or r["clutter"] == split)]
            out[m][split] = {
                "add_cm": _mean_std([r["add"] for r in sel]),
                "adds_cm": _mean_std([r["add_s"] for r in sel]),
                "n": len(sel),
            }
    return out


def table2(rows: Sequence[dict], methods: Sequence[str]) -> dict:
    """Table 2: per class and method, the fraction of instances with ADD < 4 cm.

    Also ``screwdriver_adds_cm`` (mean ADD-S [cm] of the screwdriver by method) and
    ``screwdriver_adds_pass`` (its fraction with ADD-S < 4 cm, the paper's entry for it).
    """
    classes = sorted({r["class"] for r in rows})
    out = {
        c: {m: pass_rate([r["add"] for r in rows if r["class"] == c and r["method"] == m]) for m in methods}
        for c in classes
    }
    sd = {m: [r["add_s"] for r in rows if r["class"] == "screwdriver" and r["method"] == m] for m in methods}
    return {
        "classes": out,
        "screwdriver_adds_cm": {m: (100.0 * float(np.mean(v)) if v else math.nan) for m, v in sd.items()},
        "screwdriver_adds_pass": {m: pass_rate(v) for m, v in sd.items()},
    }


def _header(title: str, device: str, settings: dict, notes: Sequence[str] = ()) -> list[str]:
    s = ", ".join(f"{k}={v}" for k, v in settings.items())
    if settings.get("heatmaps") == "learned":
        heat = f"Heatmaps: learned (wbp.seg, weights {settings.get('seg_weights') or 'shipped'})"
    else:
        heat = f"Heatmaps: simulated (wbp.synth_sensor), quality {settings.get('quality')}"
    lines = [f"# {title}", "", f"Device: {device}", "", heat, "", f"Settings: {s}", ""]
    return lines + ([*notes, ""] if notes else [])


def _table1_md(t1: dict, device: str, settings: dict, notes: Sequence[str] = ()) -> str:
    lines = _header("Table 1: ADD / ADD-S [cm], mean ± std", device, settings, notes)
    lines.append("| method | split | n | ADD cm | ADD-S cm | <4 cm |")
    lines.append("|---|---|---|---|---|---|")
    for m, splits in t1.items():
        for split, v in splits.items():
            a, s = v["add_cm"], v["adds_cm"]
            rate = v.get("pass", math.nan)
            lines.append(
                f"| {m} | {split} | {v['n']} | {a[0]:.2f} ± {a[1]:.2f} "
                f"| {s[0]:.2f} ± {s[1]:.2f} | {rate:.3f} |"
            )
    return "\n".join(lines) + "\n"


def _table2_md(
    t2: dict, methods: Sequence[str], device: str, settings: dict, notes: Sequence[str] = ()
) -> str:
    lines = _header("Table 2: fraction of instances with ADD < 4 cm, per class", device, settings, notes)
    lines.append("| class | " + " | ".join(methods) + " |")
    lines.append("|---" * (len(methods) + 1) + "|")
    for c, v in t2["classes"].items():
        lines.append(f"| {c} | " + " | ".join(f"{v[m]:.3f}" for m in methods) + " |")
    lines.append(
        "| screwdriver (ADD-S < 4 cm) | "
        + " | ".join(f"{t2['screwdriver_adds_pass'][m]:.3f}" for m in methods)
        + " |"
    )
    lines.append(
        "| screwdriver mean ADD-S cm | "
        + " | ".join(f"{t2['screwdriver_adds_cm'][m]:.2f}" for m in methods)
        + " |"
    )
    return "\n".join(lines) + "\n"


def _plot(rows: Sequence[dict], methods: Sequence[str], file: Path, device: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        t, r = pass_rate_curve([x["add"] for x in rows if x["method"] == m], max_threshold=0.10)
        ax.plot(100 * t, r, label=m)
    ax.axvline(100 * PASS_THRESHOLD, color="grey", lw=0.8, ls="--")
    ax.set(
        xlabel="ADD threshold [cm]",
        ylabel="pass rate",
        xlim=(0, 10),
        ylim=(0, 1),
        title=f"wbp eval ({device})",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(file, dpi=120)
    plt.close(fig)


def device_name(device: str) -> str:
    """The device and its name, e.g. ``cuda:0 (NVIDIA H100 80GB HBM3)``, ``cpu (Intel(R) Xeon(R) ...)``."""
    d = wp.get_device(device)
    return f"{d.alias} ({benchutil.device_name(d)})"


def _run_devices(
    device: str, devices: list[str] | None, ray_address: str | None, legacy: bool = False
) -> tuple[str, list[str]]:
    """Where a run's scenes run: the device line of its headers, and its hardware (sorted "kind (model)",
    e.g. ``["cpu (AMD EPYC 7B13)"]``: what its rows' seconds were measured on; a Ray cluster other than a
    local one is known by its address alone).

    The line names the device and its model, with the number of worker processes of ``devices`` where
    there are several, or the local Ray instance's kind of task. ``legacy``: the line as wbp wrote it before
    the hardware was on record (a run made then is resumed when its line is that one).
    """

    def hardware(d: str) -> str:
        return f"{'cuda' if wp.get_device(d).is_cuda else 'cpu'} ({benchutil.device_name(d)})"

    if ray_address is not None:
        remote = f"ray {ray_address}" + (f" ({', '.join(devices)})" if devices else "")
        if legacy or ray_address != "local":
            return remote, [remote]
        # A local instance runs its tasks here: GPU tasks when a CUDA device is asked for (or, with none,
        # when there is one), else CPU tasks (wbp.distributed).
        gpu = any(d.startswith("cuda") for d in devices) if devices else wp.is_cuda_available()
        d = "cuda:0" if gpu else "cpu"
        if gpu and not wp.is_cuda_available():  # refused by the run itself
            return remote, [remote]
        return f"ray local: Ray tasks on {device_name(d)}", [hardware(d)]
    on = devices or [device]
    kinds = sorted({hardware(d) for d in on})
    if legacy:
        line = ", ".join(device_name(d) for d in on) if len(set(on)) > 1 else device_name(on[0])
        return line, kinds
    line = ", ".join(dict.fromkeys(device_name(d) for d in on))
    if len(on) > 1:
        line += f", {len(on)} worker processes"
    return line, kinds


@dataclasses.dataclass
class SceneJob:
    """The per-scene work of ``run_eval``: one benchmark scene and the methods to run on it (picklable)."""

    scene: BenchScene
    """The benchmark scene."""
    methods: list[str]
    """Method names, in table order."""
    settings: EvalSettings
    """Run settings."""


def eval_scene(job: SceneJob, device: str) -> list[dict]:
    """Run every method of ``job`` on its scene; one ``results.jsonl`` row per method and instance.

    Top-level so that ``wbp.distributed.map_scenes`` can ship it to worker processes and Ray tasks.
    """
    bs = job.scene
    scene, models = bs.load()
    if job.settings.heatmaps != "learned":
        bs.check_heat(scene, models)
    else:
        from .seg import learned_heatmaps, torch_device

        heat = learned_heatmaps(scene.frame.rgb, models, job.settings.seg_weights, torch_device(device))
        scene = dataclasses.replace(scene, frame=dataclasses.replace(scene.frame, heatmaps=heat))
    cache: dict = {}
    rows = []
    for m in job.methods:
        est = run_method(m, scene, models, job.settings, device, cache)
        seconds = cache["_seconds"][m]
        for obj in scene.objects:
            err = object_errors(models[obj.name], scene.gt[obj.name], est[obj.name])
            rows.append(
                {
                    "scene": bs.name,
                    "clutter": bs.clutter,
                    "method": m,
                    "object": obj.name,
                    "class": models[obj.name].name,
                    "add": err["object"]["add"],
                    "add_s": err["object"]["add_s"],
                    "parts_add": {p: e["add"] for p, e in err["parts"].items()},
                    "seconds": seconds,
                }
            )
    return rows


def check_methods(methods: Sequence[str]) -> None:
    """Raise ValueError unless ``methods`` is a non-empty list of ``EVAL_METHODS`` names, each once (a name
    given twice would give each instance two rows: the tables' n would count it twice)."""
    unknown = [m for m in methods if m not in EVAL_METHODS]
    if unknown or not methods:
        raise ValueError(f"unknown method(s) {unknown}; choose from {', '.join(EVAL_METHODS)}")
    twice = sorted({m for m in methods if list(methods).count(m) > 1})
    if twice:
        raise ValueError(f"method(s) given more than once: {', '.join(twice)}")


def run_eval(
    methods: Sequence[str],
    scenes: Sequence[BenchScene],
    device: str,
    settings: EvalSettings,
    out_dir: str | Path,
    progress: bool = True,
    devices: list[str] | None = None,
    ray_address: str | None = None,
    resume: bool = False,
) -> dict:
    """Evaluate methods on benchmark scenes and write the tables, the plot and the per-instance rows.

    Writes under ``out_dir``: ``run.json`` first (``RUN_FILE``), ``table1.md``, ``table1.json`` ({"device",
    "settings", "methods": {method:
    {split: {"add_cm": [mean, std], "adds_cm": [mean, std], "n"}}}}), ``table2.md``, ``table2.json``
    ({"device", "settings", "classes": {class: {method: fraction under 4 cm}}, "screwdriver_adds_cm",
    "screwdriver_adds_pass"}), ``pass_rate.png`` and ``results.jsonl`` (one row per method and instance).
    The JSON is standard: a figure of no instances (an empty split, no screwdriver) is null.
    While it runs, ``results.partial.jsonl`` collects the rows of each scene as it finishes (completion
    order); it is removed once ``results.jsonl`` is written, and kept when a scene failed.

    The per-scene work (``eval_scene``) goes through ``wbp.distributed.map_scenes``; rows are merged in
    scene order, so the tables do not depend on how the scenes were spread.

    Args:
        methods: Method names from ``EVAL_METHODS``.
        scenes: Benchmark scenes (``benchmark_scenes``).
        device: Warp device (used when neither ``devices`` nor ``ray_address`` is given).
        settings: Run settings.
        out_dir: Output folder (created).
        progress: Show a progress bar over the scenes.
        devices: Spread the scenes over these devices, one worker process each.
        ray_address: Run the scenes as Ray tasks on this cluster (``"local"`` starts one).
        resume: Continue a run of the same methods and settings cut short in ``out_dir``: the scenes in its
            ``results.partial.jsonl`` are kept, not run again (a complete ``results.jsonl`` is kept whole;
            ``scenes`` may add scenes to it, not leave any out).

    Returns:
        ``{"table1": ..., "table2": ..., "rows": [...], "excluded": n, "resumed": scenes kept, "device":
        the device line of the headers}``.

    Raises:
        ValueError: A method is unknown or given twice.
        WbpError: A scene failed (after all the others ran): one line naming the failed scenes and their
            errors (the tracebacks are in ``FAILURES_FILE``) and how to go on; the rows of the scenes that
            finished are kept in ``results.partial.jsonl``.
        ConfigError: ``resume`` with a run in ``out_dir`` of other methods or settings, of scenes not in
            ``scenes``, or whose ``RUN_FILE`` has no solver configurations on record; without ``resume``,
            an ``out_dir`` that holds the rows of an earlier run (nothing is overwritten).
    """
    from .distributed import map_scenes

    check_methods(methods)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dev, hardware = _run_devices(device, devices, ray_address)
    sett = dataclasses.asdict(settings)
    excluded = sum(len(s.excluded) for s in scenes)
    sett.update({"image": _image_size(scenes), "scenes": len(scenes), "excluded_instances": excluded})
    run = {
        "device": dev,
        "hardware": hardware,
        "settings": sett,
        "methods": list(methods),
        "excluded": {bs.name: len(bs.excluded) for bs in scenes},
        "solver_defaults": solver_defaults(),
        "solver_configs": solver_configs(settings),
        "generator": _generator(),
    }
    partial, complete = out / "results.partial.jsonl", out / "results.jsonl"
    if resume:
        kept = _resumable_rows(out, run, scenes, _run_devices(device, devices, ray_address, legacy=True)[0])
    else:
        check_new_out(out, "--resume continues it, another --out starts afresh")
        kept = []
    (out / RUN_FILE).write_text(json.dumps(run, indent=1))
    done = {r["scene"] for r in kept}
    partial.write_text("".join(json.dumps(row) + "\n" for row in kept))
    # Until this run ends, its rows (the kept ones too) are in the partial file alone.
    complete.unlink(missing_ok=True)
    # The workers get absolute paths (a Ray task runs in the cluster's working folder); the record keeps the
    # weights as given.
    on_worker = settings
    if settings.seg_weights:
        on_worker = dataclasses.replace(settings, seg_weights=str(Path(settings.seg_weights).resolve()))
    jobs = [
        SceneJob(
            scene=dataclasses.replace(bs, folder=Path(bs.folder).resolve()),
            methods=list(methods),
            settings=on_worker,
        )
        for bs in scenes
        if bs.name not in done
    ]

    def save(result) -> None:  # rows as scenes finish: a run cut short keeps what it measured
        if result.ok:
            with open(partial, "a") as f:
                f.writelines(json.dumps(row) + "\n" for row in result.value)

    on_devices = devices if ray_address is not None else (devices or [device])
    results = (
        # With Ray, no devices means the cluster's kind (its GPUs when it has any), not this machine's.
        map_scenes(eval_scene, jobs, on_devices, ray_address, progress=progress, on_result=save)
        if jobs
        else []
    )
    failed = [r for r in results if not r.ok]
    failures = out / FAILURES_FILE
    if failed:
        failures.write_text(
            "".join(
                f"{r.item.scene.name} on {r.device}: {r.one_line()}\n{r.traceback or ''}\n" for r in failed
            )
        )
        lines = [f"{r.item.scene.name} ({r.one_line()})" for r in failed[:3]]
        more = f" and {len(failed) - 3} more" if len(failed) > 3 else ""
        finished = len(done) + len(results) - len(failed)
        raise WbpError(
            f"{len(failed)} of {len(results)} scene(s) failed: {'; '.join(lines)}{more} (tracebacks in "
            f"{failures}); the {finished} scene(s) finished are kept in {partial}: `--resume` (same "
            f"arguments) runs the others, `wbp eval --merge {out} --out OTHER` writes the tables of those "
            "finished"
        )
    failures.unlink(missing_ok=True)
    rows: list[dict] = kept + [row for r in results for row in r.value]
    if kept:  # the order of one run: scene order, then method order (objects as they came)
        scene_at = {bs.name: i for i, bs in enumerate(scenes)}
        rows.sort(key=lambda r: (scene_at[r["scene"]], methods.index(r["method"])))
    with open(out / "results.jsonl", "w") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    partial.unlink()
    t1, t2 = write_tables(rows, methods, out, dev, sett)
    return {
        "table1": t1,
        "table2": t2,
        "rows": rows,
        "excluded": excluded,
        "resumed": len(done),
        "device": dev,
    }


def check_new_out(out_dir: str | os.PathLike, remedy: str) -> None:
    """Refuse an output folder whose files a new run (or merge) would write over: the rows of an earlier run,
    or tables and a plot of no run on record (no ``RUN_FILE``: a user's own, or copied there).

    Args:
        out_dir: The folder (it need not exist).
        remedy: What to do instead, ending the message after the rows' file names.

    Raises:
        ConfigError: On either.
    """
    out = Path(out_dir)
    earlier = [f for f in ("results.jsonl", "results.partial.jsonl") if (out / f).is_file()]
    earlier = [f for f in earlier if (out / f).stat().st_size]
    if earlier:
        raise ConfigError(f"{out} holds the rows of an earlier run ({', '.join(earlier)}): {remedy}")
    if not (out / RUN_FILE).is_file():
        own = [f for f in OUTPUT_FILES if (out / f).exists()]
        if own:
            raise ConfigError(
                f"{out} holds {', '.join(own)} of no wbp eval run (it has no {RUN_FILE}), which this run "
                "would write over: give another --out"
            )


def _generator() -> str:
    """The scene generator's digest (``wbp.synth.generator_digest``), which a run records: rows of scenes
    made by other generator code are other scenes, and a resume must not mix them."""
    from .synth import generator_digest

    return generator_digest()


def _check_resumable(out: Path, run: dict, legacy_device: str = "") -> bool:
    """Raise ConfigError unless the run in ``out`` may be resumed as ``run`` (its ``RUN_FILE`` contents; the
    scene count aside): the same methods, the settings and solvers they use (``_run_diff``), and the same
    hardware (its ``"hardware"``, or for a run that did not record it, its device line equal to
    ``legacy_device``, this run's as wbp wrote it then: the rows' seconds would mix two machines'
    otherwise). Returns whether ``out`` holds an earlier run."""
    if not (out / RUN_FILE).is_file():
        if any((out / f).is_file() for f in ("results.jsonl", "results.partial.jsonl")):
            raise ConfigError(
                f"cannot resume the run in {out}: it has rows but no {RUN_FILE} saying how they were made"
            )
        check_new_out(out, "")  # no run to resume: a fresh one, which must not write over a user's tables
        return False
    try:
        prev = json.loads((out / RUN_FILE).read_text())
        if not isinstance(prev, dict) or not {"methods", "settings"} <= set(prev):
            raise ValueError("not a run record")
    except ValueError as e:
        raise ConfigError(f"cannot resume the run in {out}: {out / RUN_FILE} does not read ({e})") from None
    if "solver_configs" not in prev:
        # Resuming would write this code's configurations over the record of rows made under unknown ones.
        raise ConfigError(
            f"cannot resume the run in {out}: its {RUN_FILE} predates the solver configurations on record, "
            "so its rows may have been made with other ones (wbp eval --merge can still put its tables "
            "beside a new run's)"
        )
    if prev.get("generator") != run["generator"]:
        said = (
            "predates the record of its scene generator" if "generator" not in prev else "names another one"
        )
        raise ConfigError(
            f"cannot resume the run in {out}: its {RUN_FILE} {said} (wbp.synth.generator_digest): its rows "
            "may be of other scenes than the ones generated now; start afresh in another --out"
        )
    diff = _run_diff(prev, run)
    if prev["methods"] != run["methods"]:
        diff.insert(0, f"methods: {prev['methods']} vs {run['methods']}")
    if diff:
        raise ConfigError(f"cannot resume the run in {out}: it was made otherwise ({', '.join(diff)})")
    same = prev["hardware"] == run["hardware"] if "hardware" in prev else prev.get("device") == legacy_device
    if not same:
        raise ConfigError(
            f"cannot resume the run in {out} on {run['device']}: it ran on {prev.get('device')}, and the "
            "rows' seconds would mix two devices; resume it with its own --device/--devices/--ray, or run "
            "afresh into another --out"
        )
    return True


def check_resume(
    methods: Sequence[str],
    settings: EvalSettings,
    out_dir: str | Path,
    image: str,
    device: str = "cpu",
    devices: list[str] | None = None,
    ray_address: str | None = None,
) -> None:
    """Raise ConfigError where ``run_eval(..., resume=True)`` would refuse the run in ``out_dir`` for its
    methods, settings or device: a check to make before the scenes are generated (``benchmark_scenes``),
    the scenes themselves being checked by ``run_eval``.

    Args:
        methods: As for ``run_eval``.
        settings: As for ``run_eval``.
        out_dir: As for ``run_eval``.
        image: The scenes' image size, ``"WxH"``.
        device: As for ``run_eval``.
        devices: As for ``run_eval``.
        ray_address: As for ``run_eval``.
    """
    dev, hardware = _run_devices(device, devices, ray_address)
    run = {
        "device": dev,
        "hardware": hardware,
        "settings": {**dataclasses.asdict(settings), "image": image},
        "methods": list(methods),
        "solver_configs": solver_configs(settings),
        "generator": _generator(),
    }
    _check_resumable(Path(out_dir), run, _run_devices(device, devices, ray_address, legacy=True)[0])


def _resumable_rows(
    out: Path, run: dict, scenes: Sequence[BenchScene], legacy_device: str = ""
) -> list[dict]:
    """The rows of an earlier run in ``out`` to keep when resuming with ``run`` (see ``run_eval``): those of
    its complete ``results.jsonl``, else of its ``results.partial.jsonl``, for the scenes of ``scenes``
    with a row for every method and instance (a scene cut off in the middle of its rows runs again);
    [] when ``out`` holds no earlier run. The run must be resumable as ``run`` (``_check_resumable``)."""
    if not _check_resumable(out, run, legacy_device):
        return []
    for name in ("results.jsonl", "results.partial.jsonl"):
        if not (out / name).is_file():
            continue
        rows, _ = _read_rows(out / name)  # a scene cut off mid-rows fails the count below
        extra = sorted({r["scene"] for r in rows} - {bs.name for bs in scenes})
        if extra:
            raise ConfigError(
                f"cannot resume the run in {out} with fewer scenes: it holds rows of {len(extra)} scene(s) "
                f"not asked for now ({', '.join(extra[:3])}{', ...' if len(extra) > 3 else ''})"
            )
        counts: dict[tuple[str, str], int] = {}
        for r in rows:
            counts[r["scene"], r["method"]] = counts.get((r["scene"], r["method"]), 0) + 1
        whole = set()
        for bs in scenes:
            objects = json.loads((Path(bs.folder) / "objects.json").read_text())
            n = len([o for o in objects if o["name"] not in bs.excluded])
            if n and all(counts.get((bs.name, m), 0) == n for m in run["methods"]):
                whole.add(bs.name)
        return [r for r in rows if r["scene"] in whole]
    return []


def _read_rows(file: Path) -> tuple[list[dict], bool]:
    """The rows of a ``results(.partial).jsonl`` up to its first line that does not parse, and whether there
    was one (a line cut by the end of the run)."""
    rows = []
    for line in file.read_text().splitlines():
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            return rows, True
    return rows, False


def _image_size(scenes: Sequence[BenchScene]) -> str:
    """ "WxH" of the scenes' camera.json (sizes joined by "," where they differ)."""
    sizes = []
    for bs in scenes:
        cam = json.loads((Path(bs.folder) / "camera.json").read_text())
        size = f"{cam['width']}x{cam['height']}"
        if size not in sizes:
            sizes.append(size)
    return ",".join(sizes)


def write_tables(
    rows: Sequence[dict],
    methods: Sequence[str],
    out_dir: str | Path,
    device: str,
    settings: dict,
    notes: Sequence[str] = (),
) -> tuple[dict, dict]:
    """Write ``table1.md/json``, ``table2.md/json`` and ``pass_rate.png`` of ``rows`` under ``out_dir``.

    Args:
        rows: ``results.jsonl`` rows.
        methods: Methods in table order.
        out_dir: Output folder (exists).
        device: Device line of the headers.
        settings: Settings line of the headers and ``table1.json["settings"]`` (and ``table2.json``'s).
        notes: Extra header lines of the Markdown tables (e.g. what a merge was made of).

    Returns:
        ``(table1(rows, methods), table2(rows, methods))``.
    """
    out = Path(out_dir)
    t1 = table1(rows, methods)
    t2 = table2(rows, methods)
    (out / "table1.json").write_text(_json({"device": device, "settings": settings, "methods": t1}))
    (out / "table2.json").write_text(_json({"device": device, "settings": settings, **t2}))
    shown = {m: dict(splits) for m, splits in t1.items()}
    for m in methods:  # the md also shows the pass rate; the json keeps the required shape
        for split in shown[m]:
            sel = [
                r["add"] for r in rows if r["method"] == m and (split == "overall" or r["clutter"] == split)
            ]
            shown[m][split] = {**shown[m][split], "pass": pass_rate(sel)}
    (out / "table1.md").write_text(_table1_md(shown, device, settings, notes))
    (out / "table2.md").write_text(_table2_md(t2, methods, device, settings, notes))
    _plot(rows, methods, out / "pass_rate.png", device)
    return t1, t2


def _json(value) -> str:
    """``value`` as standard JSON (indented): a NaN (the mean of no instances) is null, as ``JSON.parse`` and
    other strict readers take it."""

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(value), indent=1, allow_nan=False)


def _run_of(folder: Path) -> tuple[dict, list[dict], bool]:
    """The run description, the rows and whether the run is partial, of one ``run_eval`` output folder."""
    if (folder / RUN_FILE).is_file():
        run = json.loads((folder / RUN_FILE).read_text())
    elif (folder / "table1.json").is_file():  # a run written before run.json existed
        t1 = json.loads((folder / "table1.json").read_text())
        run = {"device": t1["device"], "settings": t1["settings"], "methods": list(t1["methods"])}
    else:
        raise ValueError(f"{folder}: neither {RUN_FILE} nor table1.json (not a `wbp eval` output folder)")
    for name, partial in (("results.jsonl", False), ("results.partial.jsonl", True)):
        file = folder / name
        if file.is_file():
            rows, cut = _read_rows(file)
            if cut:
                raise ValueError(
                    f"{file}: row {len(rows) + 1} does not parse (cut short? --resume the run first)"
                )
            return run, rows, partial
    raise ValueError(f"{folder}: no results.jsonl or results.partial.jsonl")


def solver_defaults() -> dict:
    """The ``Config`` defaults of this code, as JSON stores them: settings and ``--config`` overrides are
    applied on top of them, so runs of the same settings under other defaults are other runs."""
    return json.loads(json.dumps(dataclasses.asdict(Config())))


def solver_configs(settings: EvalSettings) -> dict[str, dict]:
    """The ``Config`` of every solver method (``METHODS``, whichever a run evaluates) under ``settings``, as
    JSON stores them: what ``merge_runs`` and ``--resume`` compare, so that runs that ran the same solvers
    go together however their ``--config`` overrides and the code's defaults spelled them."""
    return {m: json.loads(json.dumps(dataclasses.asdict(settings.solver_config(m)))) for m in METHODS}


def _dict_diff(a: dict, b: dict, label: str = "") -> list[str]:
    """ "{label}name: a vs b" for every key whose value differs between two dicts (a key missing is None)."""
    return [
        f"{label}{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)
    ]


def _defaults_diff(a: dict, b: dict) -> list[str]:
    """ "solver default name: a vs b" for every ``Config`` default that differs between two runs (their
    ``RUN_FILE`` contents); nothing where a run has none on record (made before they were recorded: the
    merged tables say so)."""
    da, db = a.get("solver_defaults"), b.get("solver_defaults")
    if da is None or db is None:
        return []
    return _dict_diff(da, db, "solver default ")


def _settings_diff(a: dict, b: dict, free: Sequence[str] = MERGE_FREE) -> list[str]:
    """ "name: a vs b" for every setting but ``free`` that differs (compared as JSON stores them)."""
    a, b = (json.loads(json.dumps({k: v for k, v in x.items() if k not in free})) for x in (a, b))
    return _dict_diff(a, b)


def _configs_diff(a: dict[str, dict], b: dict[str, dict]) -> list[str]:
    """ "solver name: a vs b (methods)" for every ``Config`` field on which two runs' ``solver_configs``
    differ, with the methods it differs for ("all solver methods" when every one of ``METHODS``)."""
    by_field: dict[str, list[str]] = {}
    for m in sorted(set(a) | set(b), key=lambda m: METHODS.index(m) if m in METHODS else len(METHODS)):
        ca, cb = a.get(m) or {}, b.get(m) or {}
        for k in sorted(set(ca) | set(cb)):
            if ca.get(k) != cb.get(k):
                by_field.setdefault(f"solver {k}: {ca.get(k)!r} vs {cb.get(k)!r}", []).append(m)
    return [
        f"{line} ({'all solver methods' if set(ms) == set(METHODS) else ', '.join(ms)})"
        for line, ms in by_field.items()
    ]


SOLVER_SETTINGS = ("particles", "iterations", "max_rays", "config")
"""Settings only the solver methods use (``METHODS``, and MP+RGB+ICP through the MP+RGB it refines)."""

ICP_SETTINGS = ("icp_iterations", "icp_points", "heat_threshold", "min_points")
"""Settings only the ICP methods use (DRN+ICP, MP+RGB+ICP); ``n_proposals`` is DRN+ICP's alone."""


def _solvers(methods: Sequence[str]) -> list[str]:
    """The solver methods (``METHODS``) whose ``Config`` the methods run, in ``METHODS`` order."""
    ran = set(methods) | ({"MP+RGB"} if "MP+RGB+ICP" in methods else set())
    return [m for m in METHODS if m in ran]


def _used_settings(methods: Sequence[str]) -> set[str]:
    """The settings of ``SOLVER_SETTINGS``, ``ICP_SETTINGS`` and ``n_proposals`` that some of the methods
    use (every other setting, the seed and the heatmaps', every method uses)."""
    used = set(SOLVER_SETTINGS) if _solvers(methods) else set()
    if {"DRN+ICP", "MP+RGB+ICP"} & set(methods):
        used |= set(ICP_SETTINGS)
    if "DRN+ICP" in methods:
        used.add("n_proposals")
    return used


def _unused_settings(a: dict, b: dict) -> set[str]:
    """The settings that two runs (their ``RUN_FILE`` contents) need not share: those the methods of one
    of them do not use, and the segmentation weights unless both ran on learned heatmaps."""
    free = {*SOLVER_SETTINGS, *ICP_SETTINGS, "n_proposals"} - (
        _used_settings(a["methods"]) & _used_settings(b["methods"])
    )
    if a["settings"].get("heatmaps") != "learned" or b["settings"].get("heatmaps") != "learned":
        free.add("seg_weights")  # simulated heatmaps on one side: the heatmaps setting differs, or none ran
    return free


def _run_diff(a: dict, b: dict) -> list[str]:
    """How two runs (their ``RUN_FILE`` contents) were made otherwise, one item per difference; [] when
    their rows may go together (``merge_runs``, ``--resume``). Only what the methods of both use is
    compared (``_unused_settings``: runs of MP+RGB-D that differ in ``icp_points`` go together, as DRN+ICP
    runs that differ in ``particles``; solvers only where both ran one). Where both recorded their solver
    methods' configurations, those are compared (of the solver methods either ran), not the ``--config``
    overrides and defaults that made them (a ``NAME=VALUE`` that a later default equals is the same run);
    else the settings and the defaults."""
    free = (*MERGE_FREE, *sorted(_unused_settings(a, b)))
    solvers = (
        _solvers([*a["methods"], *b["methods"]]) if _solvers(a["methods"]) and _solvers(b["methods"]) else []
    )
    if "solver_configs" in a and "solver_configs" in b:
        return _settings_diff(a["settings"], b["settings"], (*free, "config")) + _configs_diff(
            {m: a["solver_configs"].get(m) for m in solvers}, {m: b["solver_configs"].get(m) for m in solvers}
        )
    return _settings_diff(a["settings"], b["settings"], free) + (_defaults_diff(a, b) if solvers else [])


def merge_runs(folders: Sequence[str | Path], out_dir: str | Path) -> dict:
    """Tables of several ``run_eval`` outputs together: methods run apart, or scenes run apart (a run cut
    short contributes its ``results.partial.jsonl``, the scenes it finished).

    Every two runs must share every setting but the scene count (``MERGE_FREE``) that the methods of both
    use (``_run_diff``) and, where they recorded them, their solver methods' configurations
    (``solver_configs``: ``--config`` overrides that spell the same solver otherwise are no difference),
    and no (method, scene, object) may come twice. Writes the tables,
    the plot and ``results.jsonl`` of the union under ``out_dir``, with a header line naming each input, how
    many scenes it gave each of its methods and its ``--config``.

    Args:
        folders: ``wbp eval --out`` folders.
        out_dir: Output folder (created).

    Returns:
        ``{"table1": ..., "table2": ..., "rows": [...], "excluded": n}``.

    Raises:
        ValueError: A folder is not an eval output, the settings differ or rows overlap.
        ConfigError: ``out_dir`` holds the rows of a run (one of ``folders`` included): nothing is written.
    """
    if not folders:
        raise ValueError("nothing to merge")
    runs = [(Path(f), *_run_of(Path(f))) for f in folders]
    for i, (first, run_a, _, _) in enumerate(runs):  # every pair: what two runs share, a third may not use
        for folder, run, _, _ in runs[i + 1 :]:
            diff = _run_diff(run_a, run)
            if diff:
                raise ValueError(f"{first} and {folder} were run with other settings ({', '.join(diff)})")
            if {"generator"} <= set(run_a) & set(run) and run_a["generator"] != run["generator"]:
                raise ValueError(
                    f"{first} and {folder} ran on scenes of other generator code "
                    "(wbp.synth.generator_digest): their rows are of other scenes"
                )
    # Each setting as the first run that uses it ran it (those no method uses: the first run's).
    base = {
        k: next((r["settings"].get(k, v) for _, r, _, _ in runs if k in _used_settings(r["methods"])), v)
        for k, v in runs[0][1]["settings"].items()
        if k not in MERGE_FREE
    }
    rows: list[dict] = []
    seen: dict[tuple, Path] = {}
    notes = []
    excluded: dict[str, int] = {}
    for folder, run, run_rows, partial in runs:
        for r in run_rows:
            key = (r["method"], r["scene"], r["object"])
            if key in seen:
                raise ValueError(f"{key[0]} on {key[1]} ({key[2]}) is in both {seen[key]} and {folder}")
            seen[key] = folder
        rows += run_rows
        excluded.update(run.get("excluded", {}))
        counts = ", ".join(
            f"{m} {len({r['scene'] for r in run_rows if r['method'] == m})}"
            for m in EVAL_METHODS
            if any(r["method"] == m for r in run_rows)
        )
        state = "partial" if partial else "complete"
        unknown = (
            "" if "solver_defaults" in run else "; solver defaults not on record (made before they were)"
        )
        overrides = run["settings"].get("config") or ()
        given = f"; --config {' '.join(overrides)}" if overrides else ""
        notes.append(
            f"- {folder} ({state}, {run['device']}): scenes per method: {counts or 'none'}{given}{unknown}"
        )
    methods = [m for m in EVAL_METHODS if any(r["method"] == m for r in rows)]
    devices = list(dict.fromkeys(run["device"] for _, run, _, _ in runs))
    scenes = sorted({r["scene"] for r in rows})
    n_excluded = (
        sum(excluded.get(s, 0) for s in scenes)
        if excluded
        else runs[0][1]["settings"].get("excluded_instances", 0)
    )
    sett = {**base, "scenes": len(scenes), "excluded_instances": n_excluded}
    out = Path(out_dir)
    check_new_out(out, "merge into another --out")  # an input folder too: its record would be written over
    out.mkdir(parents=True, exist_ok=True)
    order = {m: i for i, m in enumerate(EVAL_METHODS)}
    # A run's order: its scenes as benchmark_scenes lists them (uncluttered first), each scene's methods.
    rows.sort(key=lambda r: (r["clutter"] != "uncluttered", r["scene"], order[r["method"]]))
    with open(out / "results.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    dev = " + ".join(devices)
    merged = {"device": dev, "settings": sett, "methods": methods, "excluded": excluded}
    solving = [run for _, run, _, _ in runs if _solvers(run["methods"])] or [run for _, run, _, _ in runs]
    recorded = [run["solver_defaults"] for run in solving if "solver_defaults" in run]
    if len(recorded) == len(solving) and all(r == recorded[0] for r in recorded):
        merged["solver_defaults"] = recorded[0]  # kept where every input that ran a solver agrees on them
    if all("solver_configs" in run for _, run, _, _ in runs):  # each solver's as the run of it ran it
        merged["solver_configs"] = {
            m: next((r for r in solving if m in _solvers(r["methods"])), solving[0])["solver_configs"][m]
            for m in runs[0][1]["solver_configs"]
        }
    (out / RUN_FILE).write_text(json.dumps(merged, indent=1))
    t1, t2 = write_tables(rows, methods, out, dev, sett, ["Merged from:", *notes])
    return {"table1": t1, "table2": t2, "rows": rows, "excluded": n_excluded}
