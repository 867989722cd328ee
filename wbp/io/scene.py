"""Scene folders (README, "Scene folders"): ``read_scene`` / ``write_scene`` convert between a folder
and a ``Scene``. A round trip is loss-free up to the storage quantisation, which ``quantize_depth`` and
``quantize_heatmap`` reproduce in memory."""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ..model import ObjectModel
from ..types import Frame, Scene, SceneError, SceneObject, pinhole_problem
from .urdf import load_object

_UINT16_MAX = 65535
_COARSEST_DEPTH_SCALE = 0.01
"""write_scene refuses a coarser depth_scale [m per unit]: depth.png would round the depth to it."""
_BROWSER_FILES = ("Thumbs.db", "desktop.ini")
_WBP_DIR = Path(__file__).resolve().parents[1]
_PACKAGE = "package://wbp/"
"""objects.json's prefix for a URDF shipped with wbp (the bundled tools), resolved against this install."""
_DISTORTION_KEYS = ("D", "d", "dist", "distortion", "dist_coeffs", "distortion_coefficients")
"""camera.json keys that hold lens distortion coefficients in common formats (ROS camera_info's D, OpenCV's
distCoeffs): all zero passes, anything else is refused."""


def quantize_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """The depth (metres) a scene round trip gives: rounded to a multiple of depth_scale.

    Args:
        depth: Depth image (H, W) in metres, 0 = missing; finite, non-negative.
        depth_scale: Metres per unit of depth.png.

    Returns:
        The quantised depth (H, W), float32, metres.
    """
    return _depth_from_units(_depth_to_units(np.asarray(depth), depth_scale), depth_scale)


def quantize_heatmap(heatmap: np.ndarray) -> np.ndarray:
    """The heatmap a scene round trip gives: rounded to a multiple of 1/255.

    Args:
        heatmap: Heatmap (H, W) with values in [0, 1].

    Returns:
        The quantised heatmap (H, W), float32.
    """
    return _heat_from_uint8(_heat_to_uint8(np.asarray(heatmap)))


def _depth_to_units(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    return np.rint(depth.astype(np.float64) / depth_scale).astype(np.uint16)


def _depth_from_units(units: np.ndarray, depth_scale: float) -> np.ndarray:
    return (units.astype(np.float64) * depth_scale).astype(np.float32)


def _heat_to_uint8(heatmap: np.ndarray) -> np.ndarray:
    return np.rint(heatmap.astype(np.float64) * 255.0).astype(np.uint8)


def _heat_from_uint8(raw: np.ndarray) -> np.ndarray:
    return (raw.astype(np.float64) / 255.0).astype(np.float32)


def scene_file_hashes(folder: str | os.PathLike) -> dict[str, str]:
    """SHA-256 of every file under a scene folder, by path relative to it (what a benchmark cache and a
    ``wbp localize`` run record hold, to tell whether a scene is still the one they were made from)."""
    root = Path(folder)
    return {
        f.relative_to(root).as_posix(): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(root.rglob("*"))
        if f.is_file()
    }


def read_scene(path: str | os.PathLike) -> Scene:
    """Read a scene folder (README, "Scene folders").

    Args:
        path: The scene folder.

    Returns:
        The scene; object URDF paths are absolute, depth is float32 metres, heatmaps float32 in [0, 1].

    Raises:
        SceneError: A file is missing or malformed; the message names the file.
    """
    folder = Path(path).absolute()
    if not folder.is_dir():
        raise SceneError(f"{folder}: scene folder not found")
    K, depth_scale, width, height = _read_camera(folder / "camera.json")

    rgb = _read_image(folder / "rgb.png", (height, width))
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise SceneError(f"{folder / 'rgb.png'}: expected an 8-bit colour image, got {_describe(rgb)}")
    rgb = np.ascontiguousarray(
        cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB if rgb.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    )

    raw_depth = _read_image(folder / "depth.png", (height, width))
    if raw_depth.dtype != np.uint16 or raw_depth.ndim != 2:
        raise SceneError(
            f"{folder / 'depth.png'}: expected a 16-bit single-channel image, got {_describe(raw_depth)}"
        )
    depth = _depth_from_units(raw_depth, depth_scale)

    objects = _read_objects(folder / "objects.json", folder)
    names = [o.name for o in objects]

    heatmaps: dict[str, dict[str, np.ndarray]] = {}
    heat_dir = folder / "heatmaps"
    if heat_dir.is_dir():
        for obj_dir in _listing(heat_dir):
            if not obj_dir.is_dir():
                raise SceneError(
                    f"{obj_dir}: expected only folders heatmaps/<object>/ holding <part>.png files"
                )
            if obj_dir.name not in names:
                raise SceneError(
                    f"{obj_dir}: heatmaps of object {obj_dir.name!r}, which objects.json does not list"
                )
            for file in _listing(obj_dir):
                if file.suffix != ".png" or not file.is_file():
                    raise SceneError(f"{file}: expected only <part>.png files in {obj_dir}")
                raw = _read_image(file, (height, width))
                if raw.dtype != np.uint8 or raw.ndim != 2:
                    raise SceneError(
                        f"{file}: expected an 8-bit single-channel heatmap, got {_describe(raw)}"
                    )
                heatmaps.setdefault(obj_dir.name, {})[file.stem] = _heat_from_uint8(raw)

    gt = _read_gt(folder / "gt.json", names)
    frame = Frame(rgb=rgb, depth=depth, K=K, heatmaps=heatmaps)
    return Scene(frame=frame, objects=objects, gt=gt, depth_scale=depth_scale)


def write_scene(path: str | os.PathLike, scene: Scene) -> None:
    """Write a scene folder (README, "Scene folders"); everything is checked before anything is written.

    Depth is stored in units of ``scene.depth_scale`` and heatmaps in 1/255 steps (see ``quantize_depth``,
    ``quantize_heatmap``). A URDF path is written relative to the folder when it lies inside it, else
    absolute; a relative ``SceneObject.urdf`` is taken as relative to the folder. Scene files left in the
    folder by an earlier write (heatmaps, gt.json) that this scene does not have are removed.

    A folder that does not exist yet is written whole or not at all: into a hidden sibling
    (``.<name>.partial-<pid>``), renamed when complete, so that an interrupted or failed write (a full disk)
    leaves no folder that reads as a scene (a process killed outright leaves the hidden sibling, without
    camera.json unless it got that far: camera.json is written last). An existing folder is written into
    file by file.

    Args:
        path: The scene folder (created if missing).
        scene: The scene to write.

    Raises:
        SceneError: The scene is invalid; the message names the file it would go to.
    """
    folder = Path(path).absolute()
    frame = scene.frame
    K = _check_K(frame.K, folder / "camera.json")
    depth_scale = scene.depth_scale
    if not (_is_number(depth_scale) and math.isfinite(depth_scale) and depth_scale > 0):
        raise SceneError(
            f"{folder / 'camera.json'}: depth_scale must be a positive number, got {depth_scale!r}"
        )

    if depth_scale > _COARSEST_DEPTH_SCALE:
        raise SceneError(
            f"{folder / 'camera.json'}: depth_scale {depth_scale} m per depth.png unit rounds every depth to "
            f"that: at most {_COARSEST_DEPTH_SCALE} (0.001 for millimetres; Frame.depth is metres either way)"
        )
    found = frame.problem()
    if found:
        field, what = found
        file = {"depth": "depth.png", "rgb": "rgb.png", "K": "camera.json"}.get(field[0])
        if file:
            where = folder / file
        else:  # ("heatmaps",) for the dict as a whole, else ("heatmaps", object, part)
            where = folder.joinpath("heatmaps", *map(str, field[1:2])) / (
                f"{field[2]}.png" if field[2:] else ""
            )
        raise SceneError(f"{where}: {'heatmap' if file is None else field[0]} {what}")
    depth = np.asarray(frame.depth)
    height, width = depth.shape
    if depth.size and float(depth.max()) / depth_scale >= _UINT16_MAX + 0.5:
        raise SceneError(
            f"{folder / 'depth.png'}: depth {float(depth.max())} m exceeds the uint16 range at "
            f"depth_scale {depth_scale} (max {_UINT16_MAX * depth_scale} m)"
        )

    names = [o.name for o in scene.objects]
    if not names:
        raise SceneError(f"{folder / 'objects.json'}: the scene has no objects")
    for o in scene.objects:
        _check_name(o.name, folder / "objects.json", "object")
    if len(set(names)) != len(names):
        raise SceneError(f"{folder / 'objects.json'}: object names are not unique: {names}")
    for o in scene.objects:
        urdf = Path(o.urdf) if Path(o.urdf).is_absolute() else folder / o.urdf
        if not urdf.is_file():
            raise SceneError(f"{folder / 'objects.json'}: URDF of object {o.name!r} not found: {urdf}")
    heat_files: dict[Path, np.ndarray] = {}
    for obj, parts in frame.heatmaps.items():
        if obj not in names:
            raise SceneError(
                f"{folder / 'heatmaps' / str(obj)}: heatmaps of object {obj!r}, which is not in the scene"
            )
        for part, h in parts.items():
            file = folder / "heatmaps" / obj / f"{part}.png"
            _check_name(part, file, "part")
            heat_files[file] = _heat_to_uint8(np.asarray(h))
    gt_json = None
    if scene.gt is not None:
        gt_json = {}
        for obj, parts in scene.gt.items():
            if obj not in names:
                raise SceneError(
                    f"{folder / 'gt.json'}: ground truth of object {obj!r}, which is not in the scene"
                )
            gt_json[obj] = {
                part: _check_pose(T, folder / "gt.json", obj, part).tolist() for part, T in parts.items()
            }

    camera = {"K": K.tolist(), "depth_scale": float(depth_scale), "width": int(width), "height": int(height)}
    objects_json = [{"name": o.name, "urdf": _urdf_for_json(o.urdf, folder)} for o in scene.objects]
    if folder.exists() and not folder.is_dir():
        raise SceneError(f"{folder}: is a file, not a scene folder to write into")
    if folder.exists():
        _write_scene_files(
            folder, folder, frame, depth, depth_scale, camera, objects_json, heat_files, gt_json
        )
        return
    folder.parent.mkdir(parents=True, exist_ok=True)
    partial = folder.with_name(f".{folder.name}.partial-{os.getpid()}")
    if partial.exists():
        shutil.rmtree(partial)
    try:
        partial.mkdir()
        _write_scene_files(
            partial, folder, frame, depth, depth_scale, camera, objects_json, heat_files, gt_json
        )
        partial.rename(folder)
    except BaseException:  # an interrupt too: nothing half-written is left
        shutil.rmtree(partial, ignore_errors=True)
        raise


def _write_scene_files(
    where: Path, folder: Path, frame, depth, depth_scale, camera, objects_json, heat_files, gt_json
) -> None:
    """Write ``write_scene``'s files into ``where`` (``folder``, or the hidden sibling it is renamed from;
    ``heat_files`` are keyed by their path in ``folder``), camera.json last."""
    _write_image(where / "rgb.png", cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2BGR))
    _write_image(where / "depth.png", _depth_to_units(depth, depth_scale))
    _write_json(where / "objects.json", objects_json)

    heat_dir = where / "heatmaps"
    wanted = {where / f.relative_to(folder) for f in heat_files}
    if heat_dir.is_dir():
        for old in heat_dir.glob("*/*.png"):
            if old not in wanted:
                old.unlink()
        for d in heat_dir.iterdir():
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
    for file, raw in heat_files.items():
        file = where / file.relative_to(folder)
        file.parent.mkdir(parents=True, exist_ok=True)
        _write_image(file, raw)
    if gt_json is not None:
        _write_json(where / "gt.json", gt_json)
    elif (where / "gt.json").exists():
        (where / "gt.json").unlink()
    _write_json(where / "camera.json", camera)


def validate_scene(
    scene: Scene, models: dict[str, ObjectModel], path: str | os.PathLike | None = None
) -> None:
    """Check a scene against its object models: every heatmap and ground-truth part must exist in the model,
    and an object with ground truth must have it for every part (ADD is over all of an object's parts).

    Args:
        scene: The scene.
        models: Object model by object name (one per object of the scene).
        path: The scene folder, used only to name files in error messages.

    Raises:
        SceneError: An object has no model, a heatmap or gt.json names a part its object lacks, or gt.json
            lacks a part of an object it lists.
    """
    folder = Path(path).absolute() if path is not None else Path()
    for o in scene.objects:
        if o.name not in models:
            raise SceneError(f"{folder / 'objects.json'}: no object model given for object {o.name!r}")
    for obj, parts in scene.frame.heatmaps.items():
        if obj not in models:
            raise SceneError(f"{folder / 'heatmaps' / obj}: no object model given for object {obj!r}")
        known = models[obj].part_names
        for part in parts:
            if part not in known:
                raise SceneError(
                    f"{folder / 'heatmaps' / obj / (part + '.png')}: object {obj!r} has no part {part!r} "
                    f"(parts: {', '.join(known)})"
                )
    for obj, parts in (scene.gt or {}).items():
        if obj not in models:
            raise SceneError(f"{folder / 'gt.json'}: no object model given for object {obj!r}")
        known = models[obj].part_names
        for part in parts:
            if part not in known:
                raise SceneError(
                    f"{folder / 'gt.json'}: object {obj!r} has no part {part!r} (parts: {', '.join(known)})"
                )
        missing = [p for p in known if p not in parts]
        if missing:
            raise SceneError(
                f"{folder / 'gt.json'}: object {obj!r} has no pose for part(s) {', '.join(missing)}"
            )


def load_scene_models(scene: Scene, n_points: int = 500, seed: int = 0) -> dict[str, ObjectModel]:
    """Load the object model of every object of a scene (each URDF once), keyed by object name.

    Args:
        scene: The scene (object URDF paths absolute, as ``read_scene`` gives them).
        n_points: Surface sample points per part.
        seed: Seed of the surface sampling.

    Returns:
        Object model by object name; objects with the same URDF share one model.

    Raises:
        ModelError: A URDF or mesh could not be loaded.
    """
    cache: dict[str, ObjectModel] = {}
    out = {}
    for o in scene.objects:
        key = str(Path(o.urdf).absolute())
        if key not in cache:
            cache[key] = load_object(key, n_points=n_points, seed=seed)
        out[o.name] = cache[key]
    return out


def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _listing(folder: Path) -> list[Path]:
    """The entries of a folder, sorted, without hidden ones (``.DS_Store``, editor files) and the thumbnail
    caches of file browsers (``Thumbs.db``, ``desktop.ini``)."""
    return sorted(p for p in folder.iterdir() if not p.name.startswith(".") and p.name not in _BROWSER_FILES)


def _describe(image: np.ndarray) -> str:
    return f"shape {image.shape}, {image.dtype}"


def _read_json(file: Path):
    if not file.is_file():
        raise SceneError(f"{file}: required file missing")
    try:
        return json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(f"{file}: malformed JSON: {e}") from e


def _write_json(file: Path, data) -> None:
    try:
        file.write_text(json.dumps(data, indent=2) + "\n")
    except OSError as e:
        raise SceneError(f"{file}: cannot write: {e}") from e


def _read_image(file: Path, size: tuple[int, int]) -> np.ndarray:
    if not file.is_file():
        raise SceneError(f"{file}: required file missing")
    image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SceneError(f"{file}: unreadable image")
    if image.shape[:2] != size:
        raise SceneError(
            f"{file}: image is {image.shape[1]}x{image.shape[0]} (WxH), camera.json says {size[1]}x{size[0]}"
        )
    return image


def _write_image(file: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(file), image):
        raise SceneError(f"{file}: cannot write image")


def _check_K(K, file: Path) -> np.ndarray:
    problem = pinhole_problem(K)
    if problem:
        raise SceneError(f"{file}: {problem}")
    return np.asarray(K, dtype=np.float64)


def _read_camera(file: Path) -> tuple[np.ndarray, float, int, int]:
    camera = _read_json(file)
    if not isinstance(camera, dict):
        raise SceneError(f"{file}: expected an object with keys K, depth_scale, width, height")
    missing = [k for k in ("K", "depth_scale", "width", "height") if k not in camera]
    if missing:
        raise SceneError(f"{file}: missing keys {missing}")
    K = _check_K(camera["K"], file)
    scale = camera["depth_scale"]
    if (
        isinstance(scale, bool)
        or not isinstance(scale, int | float)
        or not math.isfinite(scale)
        or scale <= 0
    ):
        raise SceneError(f"{file}: depth_scale must be a positive number, got {scale!r}")
    size = []
    for key in ("width", "height"):
        v = camera[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise SceneError(f"{file}: {key} must be a positive integer, got {v!r}")
        size.append(v)
    for key in _DISTORTION_KEYS:  # the rays are a pinhole's: distortion read past would bend every one
        if key in camera:
            try:
                coefficients = np.asarray(camera[key], dtype=np.float64).ravel()
            except (TypeError, ValueError):
                raise SceneError(f"{file}: {key} must be a list of numbers, got {camera[key]!r}") from None
            if np.any(coefficients != 0):
                raise SceneError(
                    f"{file}: {key} = {coefficients.tolist()}: wbp takes undistorted images (a pinhole K); "
                    "undistort rgb, depth and heatmaps first (e.g. cv2.undistort) and give their K"
                )
    return K, float(scale), size[0], size[1]


def _check_name(name, file: Path, what: str) -> None:
    if (
        not isinstance(name, str)
        or not name
        or name.startswith(".")  # a hidden file: read_scene skips those (.DS_Store)
        or "/" in name
        or "\\" in name
        or "\0" in name
    ):
        raise SceneError(f"{file}: {what} name {name!r} cannot be used as a file name")


def _read_objects(file: Path, folder: Path) -> list[SceneObject]:
    data = _read_json(file)
    if not isinstance(data, list) or not data:
        raise SceneError(f"{file}: expected a non-empty list of {{'name': ..., 'urdf': ...}}")
    objects = []
    for i, entry in enumerate(data):
        if not isinstance(entry, dict) or not all(isinstance(entry.get(k), str) for k in ("name", "urdf")):
            raise SceneError(f"{file}: entry {i} must be an object with a string 'name' and 'urdf'")
        if not entry["urdf"]:
            raise SceneError(f"{file}: entry {i} ({entry['name']!r}) has an empty 'urdf'")
        _check_name(entry["name"], file, f"entry {i}:")
        urdf = _urdf_from_json(entry["urdf"], folder, file)
        if not urdf.is_file():
            what = "is a folder, not a URDF file" if urdf.is_dir() else "not found"
            raise SceneError(f"{file}: URDF of object {entry['name']!r} {what}: {urdf}")
        objects.append(SceneObject(name=entry["name"], urdf=str(urdf)))
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise SceneError(f"{file}: object names are not unique: {names}")
    return objects


def _urdf_for_json(urdf: str, folder: Path) -> str:
    """objects.json's reference to a URDF: relative to the scene folder when inside it, ``package://wbp/...``
    when it is one of wbp's own (the bundled tools: the folder then reads on any machine with wbp), else the
    absolute path."""
    p = Path(urdf)
    p = Path(os.path.normpath(p if p.is_absolute() else folder / p))
    if p.is_relative_to(folder):
        return p.relative_to(folder).as_posix()
    if p.resolve().is_relative_to(_WBP_DIR):
        return _PACKAGE + p.resolve().relative_to(_WBP_DIR).as_posix()
    return str(p)


def _urdf_from_json(ref: str, folder: Path, file: Path) -> Path:
    """The URDF path of an objects.json reference (``_urdf_for_json``)."""
    if ref.startswith("package://"):
        if not ref.startswith(_PACKAGE):
            raise SceneError(f"{file}: {ref}: only {_PACKAGE}... is resolved (wbp's own files); give a path")
        return _WBP_DIR / ref[len(_PACKAGE) :]
    urdf = Path(ref)
    return Path(os.path.normpath(urdf if urdf.is_absolute() else folder / urdf))


def _check_pose(T, file: Path, obj: str, part: str) -> np.ndarray:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SceneError(f"{file}: pose of {obj}/{part} is not a 4x4 matrix of numbers: {e}") from e
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SceneError(f"{file}: pose of {obj}/{part} must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise SceneError(f"{file}: pose of {obj}/{part} has last row {T[3].tolist()}, expected [0, 0, 0, 1]")
    # A skewed or mirrored "rotation" would skew every ADD against it.
    R = T[:3, :3]
    off, det = float(np.abs(R @ R.T - np.eye(3)).max()), float(np.linalg.det(R))
    if off > 1e-5 or det < 0.0:
        raise SceneError(
            f"{file}: pose of {obj}/{part} has a rotation block that is not a rotation (|R R^T - I| = "
            f"{off:.2g}, det {det:.3g}); expected orthonormal with det +1 to 1e-5"
        )
    return T


def _read_gt(file: Path, names: list[str]) -> dict[str, dict[str, np.ndarray]] | None:
    if not file.exists():
        return None
    data = _read_json(file)
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise SceneError(f"{file}: expected {{object: {{part: 4x4}}}}")
    gt = {}
    for obj, parts in data.items():
        if obj not in names:
            raise SceneError(f"{file}: ground truth of object {obj!r}, which objects.json does not list")
        gt[obj] = {part: _check_pose(T, file, obj, part) for part, T in parts.items()}
    return gt
