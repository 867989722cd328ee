"""The loader module: URDF and meshes in, scene folders in and out. Nothing else in wbp reads files.

Object models: ``load_object`` parses a URDF with yourdfpy, loads the link geometry with trimesh and
folds links without geometry into the joints around them (see ``wbp.model``).

Scene folders (DESIGN.md, "Scene directory"): ``read_scene`` / ``write_scene`` convert between a folder
and a ``Scene``. A round trip is loss-free up to the storage quantisation, which ``quantize_depth`` and
``quantize_heatmap`` reproduce in memory.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import trimesh
import yourdfpy
from lxml import etree

from .model import Joint, ObjectModel, Part
from .types import Frame, JointType, ModelError, Scene, SceneError, SceneObject

_JOINT_TYPES = {
    "fixed": JointType.FIXED,
    "revolute": JointType.REVOLUTE,
    "continuous": JointType.CONTINUOUS,
    "prismatic": JointType.PRISMATIC,
}

# ---------------------------------------------------------------------------------------------------------
# Object models
# ---------------------------------------------------------------------------------------------------------


def load_object(urdf_path: str | os.PathLike, n_points: int = 500, seed: int = 0) -> ObjectModel:
    """Load an articulated object from a URDF.

    Parts are the links with geometry (``<visual>``, or ``<collision>`` when a link has no visual), each
    merged into one mesh in the link frame. Links without geometry are folded into the joints around them;
    a chain of such links between two parts may hold at most one non-fixed joint. Geometry-less links
    above the first part compose into ``ObjectModel.root_offset``; geometry-less leaves are dropped.

    Args:
        urdf_path: Path of the URDF file. Mesh filenames are resolved against its folder (relative names)
            and its ancestor folders (``package://`` names).
        n_points: Surface sample points per part (for ADD).
        seed: Seed of the surface sampling.

    Returns:
        The object model, parts in URDF order with the root first, joints parent before child.

    Raises:
        ModelError: The URDF or a mesh is missing or malformed; the message names the file.
    """
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    path = Path(urdf_path).absolute()
    robot = _parse_urdf(path).robot
    links, steps, chain = _link_tree(robot, path)
    base = next(name for name, c in chain.items() if not c)

    meshes = {name: _link_mesh(link, path) for name, link in links.items()}
    part_links = [name for name in links if meshes[name] is not None]
    if not part_links:
        raise ModelError(f"{path}: no link has geometry (<visual> or <collision>)")

    def part_ancestor(link_name: str) -> str | None:
        for jn in reversed(chain[link_name]):
            if meshes[steps[jn].parent] is not None:
                return steps[jn].parent
        return None

    ancestors = {name: part_ancestor(name) for name in part_links}
    tops = [name for name in part_links if ancestors[name] is None]
    fixed_tops = [name for name in tops if all(steps[jn].type == JointType.FIXED for jn in chain[name])]
    if not fixed_tops:
        moving = next(jn for jn in chain[tops[0]] if steps[jn].type != JointType.FIXED)
        raise ModelError(
            f"{path}: no link with geometry is attached to the base link {base!r} through fixed joints only "
            f"(joint {moving!r} moves link {tops[0]!r}); the root part's offset must be constant"
        )
    root = fixed_tops[0]
    root_offset = _compose([steps[jn].origin for jn in chain[root]])
    part_order = [root] + [name for name in part_links if name != root]
    index = {name: i for i, name in enumerate(part_order)}

    joints: dict[str, Joint] = {}
    for name in part_order[1:]:
        parent = ancestors[name]
        if parent is not None:
            between = chain[name][len(chain[parent]) :]
            pre = np.eye(4)
        else:
            # A second part hanging from the geometry-less base: reach it from the root part through the base.
            parent, between, pre = root, chain[name], np.linalg.inv(root_offset)
        joints[name] = _fold_chain([steps[jn] for jn in between], index[parent], index[name], pre, path)

    # Breadth-first over the part tree so that every joint's parent part is placed before its child.
    ordered: list[Joint] = []
    placed = [root]
    while placed:
        p = index[placed.pop(0)]
        for name in part_order:
            if name in joints and joints[name].parent == p:
                ordered.append(joints[name])
                placed.append(name)

    rng = np.random.default_rng(seed)
    parts = [_make_part(name, meshes[name], n_points, rng, path) for name in part_order]
    return ObjectModel(
        name=robot.name, parts=parts, joints=ordered, root=0, root_offset=root_offset, urdf_path=str(path)
    )


def _link_tree(
    robot: yourdfpy.Robot, path: Path
) -> tuple[dict[str, yourdfpy.Link], dict[str, _JointStep], dict[str, list[str]]]:
    """Links by name, checked joints by name, and the joint chain from the base link to every link."""
    links = {}
    for link in robot.links:
        if link.name in links:
            raise ModelError(f"{path}: link {link.name!r} is defined twice")
        links[link.name] = link
    steps: dict[str, _JointStep] = {}
    parent_joint: dict[str, str] = {}
    children: dict[str, list[str]] = {name: [] for name in links}
    for j in robot.joints:
        if j.name in steps:
            raise ModelError(f"{path}: joint {j.name!r} is defined twice")
        steps[j.name] = _JointStep.from_urdf(j, path)
        for role, link_name in (("parent", j.parent), ("child", j.child)):
            if link_name not in links:
                raise ModelError(
                    f"{path}: joint {j.name!r} names {role} link {link_name!r}, which does not exist"
                )
        if j.child in parent_joint:
            raise ModelError(
                f"{path}: link {j.child!r} is the child of two joints ({parent_joint[j.child]!r}, {j.name!r})"
            )
        parent_joint[j.child] = j.name
        children[j.parent].append(j.name)

    roots = [name for name in links if name not in parent_joint]
    if len(roots) != 1:
        what = "no root link (the joints form a cycle)" if not roots else f"several root links {roots}"
        raise ModelError(f"{path}: the URDF has {what}; it must be one tree of links")
    chain: dict[str, list[str]] = {roots[0]: []}
    queue = [roots[0]]
    while queue:
        link_name = queue.pop(0)
        for jn in children[link_name]:
            chain[steps[jn].child] = chain[link_name] + [jn]
            queue.append(steps[jn].child)
    unreachable = [name for name in links if name not in chain]
    if unreachable:
        # One parent per link and one root: links off the root's tree sit on a cycle.
        raise ModelError(
            f"{path}: links {unreachable} are not connected to the base link {roots[0]!r} (a cycle)"
        )
    return links, steps, chain


@dataclasses.dataclass
class _JointStep:
    """One URDF joint, checked and converted: type, origin, unit axis and limits."""

    name: str
    type: JointType
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float

    @classmethod
    def from_urdf(cls, j: yourdfpy.Joint, path: Path) -> _JointStep:
        if j.type not in _JOINT_TYPES:
            raise ModelError(
                f"{path}: joint {j.name!r} has unsupported type {j.type!r} "
                f"(supported: {', '.join(_JOINT_TYPES)})"
            )
        type_ = _JOINT_TYPES[j.type]
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
        axis = np.asarray(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=np.float64).reshape(-1)
        norm = float(np.linalg.norm(axis)) if axis.shape == (3,) else 0.0
        if not np.isfinite(norm) or norm < 1e-12:
            if type_ != JointType.FIXED:
                raise ModelError(f"{path}: joint {j.name!r} has an invalid axis {axis.tolist()}")
            axis, norm = np.array([1.0, 0.0, 0.0]), 1.0
        axis = axis / norm
        if type_ == JointType.FIXED:
            lower = upper = 0.0
        elif type_ == JointType.CONTINUOUS:
            lower, upper = -math.pi, math.pi
        else:
            if j.limit is None:
                raise ModelError(f"{path}: joint {j.name!r} ({j.type}) has no <limit>")
            # URDF: lower and upper default to 0.
            lower = 0.0 if j.limit.lower is None else float(j.limit.lower)
            upper = 0.0 if j.limit.upper is None else float(j.limit.upper)
            if not lower <= upper:
                raise ModelError(f"{path}: joint {j.name!r} has lower limit {lower} > upper limit {upper}")
        return cls(j.name, type_, j.parent, j.child, origin, axis, lower, upper)


def _compose(transforms: list[np.ndarray]) -> np.ndarray:
    out = np.eye(4)
    for t in transforms:
        out = out @ t
    return out


def _fold_chain(between: list[_JointStep], parent: int, child: int, pre: np.ndarray, path: Path) -> Joint:
    """One model joint from the URDF joints between two parts (geometry-less links in between)."""
    moving = [k for k, s in enumerate(between) if s.type != JointType.FIXED]
    if len(moving) > 1:
        names = [between[k].name for k in moving]
        raise ModelError(
            f"{path}: links {between[0].parent!r} and {between[-1].child!r} are connected through links "
            f"without geometry by {len(names)} moving joints {names}; at most one is supported"
        )
    k = moving[0] if moving else len(between) - 1
    s = between[k]
    origin = pre @ _compose([t.origin for t in between[: k + 1]])
    child_offset = _compose([t.origin for t in between[k + 1 :]])
    if not moving:
        s = between[0]
    return Joint(
        name=s.name,
        type=s.type,
        parent=parent,
        child=child,
        origin=origin,
        axis=s.axis.copy(),
        lower=s.lower,
        upper=s.upper,
        child_offset=child_offset,
    )


def _parse_urdf(path: Path) -> yourdfpy.URDF:
    if not path.is_file():
        raise ModelError(f"{path}: URDF file not found")
    try:
        root = etree.parse(str(path)).getroot()
    except (etree.XMLSyntaxError, OSError) as e:
        raise ModelError(f"{path}: malformed XML: {e}") from e
    if root.tag != "robot":
        raise ModelError(f"{path}: the root element is <{root.tag}>, not <robot>")
    try:
        return yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    except Exception as e:  # yourdfpy raises KeyError/ValueError/TypeError on missing attributes and tags
        raise ModelError(f"{path}: malformed URDF: {type(e).__name__}: {e}") from e


def _link_mesh(link: yourdfpy.Link, path: Path) -> trimesh.Trimesh | None:
    """All visual (else collision) geometry of a link merged into one mesh in the link frame, or None."""
    elements = link.visuals if link.visuals else link.collisions
    pieces = []
    for element in elements:
        if element.geometry is None:
            continue
        mesh = _geometry_mesh(element.geometry, link.name, path)
        if element.origin is not None:
            mesh.apply_transform(np.asarray(element.origin, dtype=np.float64))
        pieces.append(mesh)
    if not pieces:
        return None
    vertices = np.concatenate([m.vertices for m in pieces])
    offsets = np.cumsum([0] + [len(m.vertices) for m in pieces[:-1]])
    faces = np.concatenate([m.faces + o for m, o in zip(pieces, offsets, strict=True)])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=True)


def _geometry_mesh(geometry: yourdfpy.Geometry, link_name: str, path: Path) -> trimesh.Trimesh:
    """One URDF <geometry> as a plain triangle mesh in its element's frame (before the <origin>)."""
    where = f"{path}: link {link_name!r}"
    if geometry.box is not None:
        size = np.asarray(geometry.box.size, dtype=np.float64)
        if size.shape != (3,) or not np.all(size > 0):
            raise ModelError(f"{where}: <box size> must be three positive numbers, got {size.tolist()}")
        return trimesh.creation.box(extents=size)
    if geometry.cylinder is not None:
        r, h = float(geometry.cylinder.radius), float(geometry.cylinder.length)
        if not (r > 0 and h > 0):
            raise ModelError(f"{where}: <cylinder> radius and length must be positive, got {r}, {h}")
        return trimesh.creation.cylinder(radius=r, height=h, sections=32)
    if geometry.sphere is not None:
        r = float(geometry.sphere.radius)
        if not r > 0:
            raise ModelError(f"{where}: <sphere radius> must be positive, got {r}")
        return trimesh.creation.icosphere(subdivisions=3, radius=r)
    if geometry.mesh is not None:
        mesh = _load_mesh_file(geometry.mesh.filename, link_name, path)
        if geometry.mesh.scale is not None:
            scale = np.asarray(geometry.mesh.scale, dtype=np.float64).reshape(-1)
            if scale.size not in (1, 3) or not np.all(np.isfinite(scale)) or np.any(scale == 0):
                raise ModelError(f"{where}: invalid <mesh scale> {scale.tolist()}")
            mesh.apply_transform(np.diag(np.append(np.broadcast_to(scale, (3,)), 1.0)))
        return mesh
    raise ModelError(f"{where}: <geometry> has none of box, cylinder, sphere, mesh")


def _resolve_mesh_path(filename: str, urdf_dir: Path) -> tuple[Path | None, list[Path]]:
    """The file a URDF mesh filename refers to (or None) and the candidates that were tried."""
    if filename.startswith("file://"):
        filename = filename[len("file://") :]
    if filename.startswith("package://"):
        rest = Path(filename[len("package://") :])
        package, sub = rest.parts[0], Path(*rest.parts[1:]) if len(rest.parts) > 1 else Path()
        # No ROS package index here: look for the package folder among the URDF's folder and its ancestors.
        candidates = []
        for folder in [urdf_dir, *urdf_dir.parents]:
            if folder.name == package:
                candidates.append(folder / sub)
            candidates += [folder / rest, folder / sub]
    else:
        p = Path(filename)
        candidates = [p if p.is_absolute() else urdf_dir / p]
    for c in candidates:
        if c.is_file():
            return c, candidates
    return None, candidates


def _load_mesh_file(filename: str | None, link_name: str, path: Path) -> trimesh.Trimesh:
    if not filename:
        raise ModelError(f"{path}: link {link_name!r} has a <mesh> without a filename")
    found, tried = _resolve_mesh_path(filename, path.parent)
    if found is None:
        raise ModelError(
            f"{path}: mesh file {filename!r} of link {link_name!r} not found (tried {tried[0]}"
            + (f" and {len(tried) - 1} more)" if len(tried) > 1 else ")")
        )
    try:
        loaded = trimesh.load(str(found), force="scene", skip_materials=True)
        geometry = loaded.to_mesh() if len(loaded.geometry) else trimesh.Trimesh()
    except Exception as e:  # trimesh raises many types on corrupt files
        raise ModelError(f"{path}: cannot read mesh file {str(found)!r} of link {link_name!r}: {e}") from e
    faces = np.asarray(getattr(geometry, "faces", np.zeros((0, 3))))
    if len(faces) == 0:
        raise ModelError(f"{path}: mesh file {str(found)!r} of link {link_name!r} has no triangles")
    mesh = trimesh.Trimesh(
        vertices=np.asarray(geometry.vertices, dtype=np.float64), faces=faces, process=False
    )
    if found.suffix.lower() == ".dae":
        # COLLADA states its length unit; ROS tools (assimp, RViz) apply it, trimesh does not.
        unit = _collada_unit(found)
        if unit != 1.0:
            mesh.apply_scale(unit)
    return mesh


def _collada_unit(path: Path) -> float:
    """Metres per unit of a COLLADA file (<asset><unit meter=...>), 1.0 when absent."""
    try:
        for _, element in etree.iterparse(str(path), events=("end",)):
            if etree.QName(element).localname == "unit" and element.get("meter"):
                return float(element.get("meter"))
            if etree.QName(element).localname == "asset":
                break
    except (etree.XMLSyntaxError, ValueError):
        pass
    return 1.0


def _make_part(name: str, mesh: trimesh.Trimesh, n_points: int, rng: np.random.Generator, path: Path) -> Part:
    if not mesh.area > 0:
        raise ModelError(f"{path}: the geometry of link {name!r} has zero surface area")
    points, _ = trimesh.sample.sample_surface(mesh, n_points, seed=rng)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(mesh.vertices - center, axis=1).max())
    return Part(
        name=name,
        mesh=mesh,
        points=np.asarray(points, dtype=np.float64),
        center=center,
        radius=radius,
        bbox=np.stack([lo, hi]),
    )


# ---------------------------------------------------------------------------------------------------------
# Scene folders
# ---------------------------------------------------------------------------------------------------------

_UINT16_MAX = 65535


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


def read_scene(path: str | os.PathLike) -> Scene:
    """Read a scene folder (DESIGN.md, "Scene directory").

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
        for obj_dir in sorted(p for p in heat_dir.iterdir() if p.is_dir()):
            if obj_dir.name not in names:
                raise SceneError(
                    f"{obj_dir}: heatmaps of object {obj_dir.name!r}, which objects.json does not list"
                )
            for file in sorted(obj_dir.glob("*.png")):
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
    """Write a scene folder (DESIGN.md, "Scene directory"); everything is checked before anything is written.

    Depth is stored in units of ``scene.depth_scale`` and heatmaps in 1/255 steps (see ``quantize_depth``,
    ``quantize_heatmap``). A URDF path is written relative to the folder when it lies inside it, else
    absolute; a relative ``SceneObject.urdf`` is taken as relative to the folder. Scene files left in the
    folder by an earlier write (heatmaps, gt.json) that this scene does not have are removed.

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
    if not (isinstance(depth_scale, int | float) and math.isfinite(depth_scale) and depth_scale > 0):
        raise SceneError(
            f"{folder / 'camera.json'}: depth_scale must be a positive number, got {depth_scale!r}"
        )

    rgb = np.asarray(frame.rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise SceneError(f"{folder / 'rgb.png'}: rgb must be (H, W, 3) uint8, got {_describe(rgb)}")
    height, width = rgb.shape[:2]
    depth = np.asarray(frame.depth)
    if depth.shape != (height, width):
        raise SceneError(f"{folder / 'depth.png'}: depth has shape {depth.shape}, rgb is {height}x{width}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise SceneError(f"{folder / 'depth.png'}: depth must be a float array in metres, got {depth.dtype}")
    if not np.all(np.isfinite(depth)):
        raise SceneError(
            f"{folder / 'depth.png'}: depth has {int(np.sum(~np.isfinite(depth)))} NaN/inf values"
        )
    if np.any(depth < 0):
        raise SceneError(f"{folder / 'depth.png'}: depth has {int(np.sum(depth < 0))} negative values")
    if depth.size and float(depth.max()) / depth_scale >= _UINT16_MAX + 0.5:
        raise SceneError(
            f"{folder / 'depth.png'}: depth {float(depth.max())} m exceeds the uint16 range at "
            f"depth_scale {depth_scale} (max {_UINT16_MAX * depth_scale} m)"
        )

    names = [o.name for o in scene.objects]
    for o in scene.objects:
        _check_name(o.name, folder / "objects.json", "object")
    if len(set(names)) != len(names):
        raise SceneError(f"{folder / 'objects.json'}: object names are not unique: {names}")
    heat_files: dict[Path, np.ndarray] = {}
    for obj, parts in frame.heatmaps.items():
        if obj not in names:
            raise SceneError(
                f"{folder / 'heatmaps' / str(obj)}: heatmaps of object {obj!r}, which is not in the scene"
            )
        for part, h in parts.items():
            file = folder / "heatmaps" / obj / f"{part}.png"
            _check_name(part, file, "part")
            h = np.asarray(h)
            if h.shape != (height, width):
                raise SceneError(f"{file}: heatmap has shape {h.shape}, rgb is {height}x{width}")
            if not np.all(np.isfinite(h)) or h.min(initial=0.0) < 0.0 or h.max(initial=0.0) > 1.0:
                raise SceneError(f"{file}: heatmap values must lie in [0, 1]")
            heat_files[file] = _heat_to_uint8(h)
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

    folder.mkdir(parents=True, exist_ok=True)
    camera = {"K": K.tolist(), "depth_scale": float(depth_scale), "width": int(width), "height": int(height)}
    _write_json(folder / "camera.json", camera)
    _write_image(folder / "rgb.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    _write_image(folder / "depth.png", _depth_to_units(depth, depth_scale))
    objects_json = [{"name": o.name, "urdf": _urdf_for_json(o.urdf, folder)} for o in scene.objects]
    _write_json(folder / "objects.json", objects_json)

    heat_dir = folder / "heatmaps"
    if heat_dir.is_dir():
        for old in heat_dir.glob("*/*.png"):
            if old not in heat_files:
                old.unlink()
        for d in heat_dir.iterdir():
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
    for file, raw in heat_files.items():
        file.parent.mkdir(parents=True, exist_ok=True)
        _write_image(file, raw)
    if gt_json is not None:
        _write_json(folder / "gt.json", gt_json)
    elif (folder / "gt.json").exists():
        (folder / "gt.json").unlink()


def validate_scene(
    scene: Scene, models: dict[str, ObjectModel], path: str | os.PathLike | None = None
) -> None:
    """Check a scene against its object models: every heatmap and ground-truth part must exist in the model.

    Args:
        scene: The scene.
        models: Object model by object name (one per object of the scene).
        path: The scene folder, used only to name files in error messages.

    Raises:
        SceneError: An object has no model, or a heatmap or gt.json names a part its object lacks.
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
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SceneError(f"{file}: K must be a 3x3 matrix of numbers: {e}") from e
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise SceneError(f"{file}: K must be a finite 3x3 matrix, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise SceneError(
            f"{file}: K is not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: "
            f"{K.tolist()}"
        )
    return K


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
    return K, float(scale), size[0], size[1]


def _check_name(name, file: Path, what: str) -> None:
    if (
        not isinstance(name, str)
        or not name
        or name in (".", "..")
        or "/" in name
        or "\\" in name
        or "\0" in name
    ):
        raise SceneError(f"{file}: {what} name {name!r} cannot be used as a file name")


def _read_objects(file: Path, folder: Path) -> list[SceneObject]:
    data = _read_json(file)
    if not isinstance(data, list):
        raise SceneError(f"{file}: expected a list of {{'name': ..., 'urdf': ...}}")
    objects = []
    for i, entry in enumerate(data):
        if not isinstance(entry, dict) or not isinstance(entry.get("urdf"), str) or not entry["urdf"]:
            raise SceneError(f"{file}: entry {i} must be an object with a string 'name' and 'urdf'")
        _check_name(entry.get("name"), file, f"entry {i}:")
        urdf = Path(entry["urdf"])
        urdf = Path(os.path.normpath(urdf if urdf.is_absolute() else folder / urdf))
        if not urdf.is_file():
            raise SceneError(f"{file}: URDF of object {entry['name']!r} not found: {urdf}")
        objects.append(SceneObject(name=entry["name"], urdf=str(urdf)))
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise SceneError(f"{file}: object names are not unique: {names}")
    return objects


def _urdf_for_json(urdf: str, folder: Path) -> str:
    p = Path(urdf)
    p = Path(os.path.normpath(p if p.is_absolute() else folder / p))
    if p.is_relative_to(folder):
        return p.relative_to(folder).as_posix()
    return str(p)


def _check_pose(T, file: Path, obj: str, part: str) -> np.ndarray:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SceneError(f"{file}: pose of {obj}/{part} is not a 4x4 matrix of numbers: {e}") from e
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SceneError(f"{file}: pose of {obj}/{part} must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise SceneError(f"{file}: pose of {obj}/{part} has last row {T[3].tolist()}, expected [0, 0, 0, 1]")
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
