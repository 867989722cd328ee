"""Object models from URDF: ``load_object`` parses a URDF with yourdfpy, loads the link geometry with
trimesh and folds links without geometry into the joints around them (see ``wbp.model``)."""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from pathlib import Path

import numpy as np
import trimesh
import yourdfpy
from lxml import etree

from ..geometry import bounding_box, bounding_sphere
from ..model import Joint, ObjectModel, Part
from ..types import JointType, ModelError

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
        ValueError: ``n_points`` is no integer >= 1.
    """
    if isinstance(n_points, bool) or not isinstance(n_points, numbers.Integral) or n_points < 1:
        raise ValueError(f"n_points must be an integer >= 1, got {n_points!r}")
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
    moved_by: dict[str, str] = {}  # moving URDF joint -> the part it moves
    for name in part_order[1:]:
        parent = ancestors[name]
        if parent is not None:
            between = chain[name][len(chain[parent]) :]
            pre = np.eye(4)
        else:
            # A second part hanging from the geometry-less base: reach it from the root part through the base.
            parent, between, pre = root, chain[name], np.linalg.inv(root_offset)
        for jn in between:
            if steps[jn].type == JointType.FIXED:
                continue
            if jn in moved_by:
                # Folded into both parts' joints it would become two independent joints.
                raise ModelError(
                    f"{path}: joint {jn!r} moves links {moved_by[jn]!r} and {name!r} through a link without "
                    "geometry; give that link the geometry (a part), or join the two by fixed joints"
                )
            moved_by[jn] = name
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
        if getattr(j, "mimic", None) is not None and type_ != JointType.FIXED:
            # Loaded as a free joint it would lose the coupling: the solver has no coupled joints.
            raise ModelError(
                f"{path}: joint {j.name!r} mimics joint {j.mimic.joint!r}; coupled (<mimic>) joints are not "
                "supported"
            )
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
        if not np.all(np.isfinite(origin)):
            raise ModelError(f"{path}: joint {j.name!r} has an <origin> that is not finite")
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
            if not (math.isfinite(lower) and math.isfinite(upper)):
                raise ModelError(
                    f"{path}: joint {j.name!r} has a limit that is not finite ({lower}, {upper}); a joint "
                    "that turns without limits is type continuous"
                )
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
    if not moving:  # named after its last joint, the child part's own (unique: a link has one parent joint)
        s = between[-1]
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
    xacro = "http://www.ros.org/wiki/xacro"
    if any(isinstance(e.tag, str) and e.tag.startswith("{" + xacro + "}") for e in root.iter()) or (
        xacro in root.nsmap.values()
    ):
        raise ModelError(
            f"{path}: a xacro file; expand it to plain URDF first (xacro {path.name} > out.urdf)"
        )
    if root.tag != "robot":
        raise ModelError(f"{path}: the root element is <{root.tag}>, not <robot>")
    _check_elements(root, path)
    try:
        return yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    except Exception as e:  # yourdfpy raises KeyError/ValueError/TypeError on missing attributes and tags
        raise ModelError(f"{path}: malformed URDF: {type(e).__name__}: {e}") from e


def _check_elements(root, path: Path) -> None:
    """What yourdfpy would fail on with a bare KeyError or TypeError, said in URDF terms: a link or joint
    without a name, a joint without its parent or child link, a visual or collision without a geometry."""
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise ModelError(f"{path}: a <link> without a name")
        for kind in ("visual", "collision"):
            for element in link.findall(kind):
                geometry = element.find("geometry")
                if geometry is None or not any(isinstance(g.tag, str) for g in geometry):
                    raise ModelError(f"{path}: link {name!r} has a <{kind}> without a <geometry> shape")
    for joint in root.findall("joint"):
        name = joint.get("name")
        if not name:
            raise ModelError(f"{path}: a <joint> without a name")
        for end in ("parent", "child"):
            e = joint.find(end)
            if e is None or not e.get("link"):
                raise ModelError(f"{path}: joint {name!r} has no <{end} link=...>")


def _link_mesh(link: yourdfpy.Link, path: Path) -> trimesh.Trimesh | None:
    """All visual (else collision) geometry of a link merged into one mesh in the link frame, or None."""
    elements = link.visuals if link.visuals else link.collisions
    pieces = []
    for element in elements:
        if element.geometry is None:
            continue
        mesh = _geometry_mesh(element.geometry, link.name, path)
        if element.origin is not None:
            origin = np.asarray(element.origin, dtype=np.float64)
            if not np.all(np.isfinite(origin)):
                raise ModelError(f"{path}: link {link.name!r} has a geometry <origin> that is not finite")
            mesh.apply_transform(origin)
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
        # No ROS package index here. In order: a folder named after the package on $ROS_PACKAGE_PATH, or
        # among the URDF's folder and its ancestors, or beside one of them; last, the path without the
        # package name under each of them (a URDF copied out of its package with its mesh folders).
        ups = [urdf_dir, *urdf_dir.parents]
        roots = [Path(r) for r in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if r]
        candidates = [r / rest for r in roots]
        candidates += [f / sub for f in ups if f.name == package]
        candidates += [f / rest for f in ups]
        candidates += [f / sub for f in ups]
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
        # Not processed here: _link_mesh merges the vertices of all its pieces once (twice took most of the
        # load of a big mesh, 1.3M triangles: 4.7 of 10.6 s).
        loaded = trimesh.load(str(found), force="scene", skip_materials=True, process=False)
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
    center, radius = bounding_sphere(mesh.vertices)
    return Part(
        name=name,
        mesh=mesh,
        points=np.asarray(points, dtype=np.float64),
        center=center,
        radius=radius,
        bbox=bounding_box(mesh.vertices),
    )
