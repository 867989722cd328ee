"""Tests of the shipped tool assets (wbp/assets) and of their generator, scripts/make_tools.py.

The URDFs are read with yourdfpy and the meshes with trimesh directly, independently of wbp's loader.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy

from wbp.assets import TOOL_COLORS, TOOLS, tool_dir, tool_urdf

REPO_ROOT = Path(__file__).resolve().parents[1]

# Tool -> {link: (joint type to its parent or None for the root, parent link)}.
STRUCTURE = {
    "clamp": {
        "clamp_bar": (None, None),
        "clamp_top": ("fixed", "clamp_bar"),
        "clamp_bottom": ("prismatic", "clamp_bar"),
        "clamp_handle": ("fixed", "clamp_bottom"),
    },
    **{
        name: {f"{name}_left": (None, None), f"{name}_right": ("revolute", f"{name}_left")}
        for name in ("longnose_pliers", "lineman_pliers_a", "lineman_pliers_b")
    },
    "hammer": {"hammer_handle": (None, None), "hammer_head": ("fixed", "hammer_handle")},
    "boxcutter": {"boxcutter_handle": (None, None), "boxcutter_blade": ("fixed", "boxcutter_handle")},
    "flashlight": {"flashlight_body": (None, None), "flashlight_head": ("fixed", "flashlight_body")},
    "screwdriver": {"screwdriver_handle": (None, None), "screwdriver_tip": ("fixed", "screwdriver_handle")},
}

# Nominal overall length [m] of each tool (closed / at joint value 0).
LENGTH = {
    "clamp": 0.30,
    "longnose_pliers": 0.20,
    "lineman_pliers_a": 0.23,
    "lineman_pliers_b": 0.18,
    "hammer": 0.30,
    "boxcutter": 0.16,
    "flashlight": 0.18,
    "screwdriver": 0.20,
}


def _load(tool: str) -> yourdfpy.URDF:
    return yourdfpy.URDF.load(str(tool_urdf(tool)), load_meshes=False, build_scene_graph=True)


def _mesh(tool: str, link: str) -> trimesh.Trimesh:
    return trimesh.load(tool_dir(tool) / "meshes" / f"{link}.stl", force="mesh")


def _posed(tool: str, fraction: float) -> dict[str, trimesh.Trimesh]:
    """Every part in the root link frame with each moving joint at lower + fraction * (upper - lower)."""
    urdf = _load(tool)
    cfg = []
    for name in urdf.actuated_joint_names:
        lim = urdf.joint_map[name].limit
        cfg.append(lim.lower + fraction * (lim.upper - lim.lower))
    if cfg:
        urdf.update_cfg(np.asarray(cfg))
    out = {}
    for link in STRUCTURE[tool]:
        m = _mesh(tool, link)
        m.apply_transform(urdf.get_transform(link))
        out[link] = m
    return out


def _to_manifold(mesh: trimesh.Trimesh):
    import manifold3d as mf

    return mf.Manifold(
        mf.Mesh(
            vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
            tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint32),
        )
    )


def test_registry():
    """TOOLS lists the eight tools in order, paths resolve, colours are distinct and unknown names raise."""
    assert TOOLS == tuple(STRUCTURE)
    assert set(TOOL_COLORS) == set(TOOLS)
    assert len(set(TOOL_COLORS.values())) == len(TOOLS)
    for rgb in TOOL_COLORS.values():
        assert len(rgb) == 3 and all(isinstance(c, int) and 0 <= c <= 255 for c in rgb)
    for tool in TOOLS:
        assert tool_urdf(tool) == tool_dir(tool) / f"{tool}.urdf"
        assert tool_urdf(tool).is_file()
    with pytest.raises(KeyError, match="lineman_pliers_a"):
        tool_urdf("wrench")
    with pytest.raises(KeyError):
        tool_dir("wrench")


@pytest.mark.parametrize("tool", TOOLS)
def test_urdf_structure(tool):
    """The URDF has the expected links, joint types and parents, limits, inertials and mesh references."""
    urdf = _load(tool)
    assert urdf.robot.name == tool
    assert urdf.base_link == next(iter(STRUCTURE[tool]))
    assert {link.name for link in urdf.robot.links} == set(STRUCTURE[tool])
    assert sum(len(s) for s in STRUCTURE.values()) == 18
    joints = {j.child: j for j in urdf.robot.joints}
    assert len(joints) == len(STRUCTURE[tool]) - 1
    for link, (jtype, parent) in STRUCTURE[tool].items():
        if jtype is None:
            assert link not in joints
            continue
        j = joints[link]
        assert (j.type, j.parent) == (jtype, parent)
        assert j.name == f"{link}_joint"
        if jtype == "revolute":
            np.testing.assert_allclose(np.abs(j.axis), [0.0, 0.0, 1.0])
        if jtype == "prismatic":
            np.testing.assert_allclose(np.abs(j.axis), [1.0, 0.0, 0.0])
        if jtype != "fixed":
            assert j.limit.lower == 0.0 and j.limit.upper > 0.0
            assert j.limit.effort > 0.0 and j.limit.velocity > 0.0
    for link in urdf.robot.links:
        inertial = link.inertial
        assert 0.001 < inertial.mass < 1.0
        eig = np.linalg.eigvalsh(inertial.inertia)
        assert eig.min() > 0.0
        # Triangle inequality of principal moments, true of any physical body.
        assert eig[2] <= eig[0] + eig[1] + 1e-12
        for geoms in (link.visuals, link.collisions):
            assert len(geoms) == 1
            assert geoms[0].geometry.mesh.filename == f"meshes/{link.name}.stl"
            np.testing.assert_allclose(geoms[0].origin, np.eye(4))


@pytest.mark.parametrize("tool", TOOLS)
def test_meshes_closed(tool):
    """Every part mesh is a watertight, consistently wound solid of positive volume with few triangles."""
    total_mass = 0.0
    urdf = _load(tool)
    for link in STRUCTURE[tool]:
        m = _mesh(tool, link)
        assert m.is_watertight, link
        assert m.is_winding_consistent, link
        assert m.is_volume, link
        assert m.volume > 1e-7, link  # more than 0.1 cm^3
        assert 12 <= len(m.faces) <= 2500, link
        # The inertial was computed from this mesh: its centre of mass lies at the mesh's.
        inertial = urdf.link_map[link].inertial
        np.testing.assert_allclose(inertial.origin[:3, 3], m.center_mass, atol=1e-5)
        total_mass += inertial.mass
    assert 0.05 < total_mass < 1.0


@pytest.mark.parametrize("fraction", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("tool", TOOLS)
def test_rests_flat(tool, fraction):
    """At any joint value the tool lies on z = 0, long along x, thinnest along z, with real-world size."""
    parts = _posed(tool, fraction)
    lo = np.min([m.bounds[0] for m in parts.values()], axis=0)
    hi = np.max([m.bounds[1] for m in parts.values()], axis=0)
    ext = hi - lo
    assert abs(lo[2]) < 2e-3
    assert ext[2] <= ext[1] <= ext[0]
    assert ext[2] < 0.04
    if fraction == 0.0:
        assert 0.12 <= ext[0] <= 0.40
        assert abs(ext[0] - LENGTH[tool]) < 0.15 * LENGTH[tool]


def test_pliers_proportions():
    """The two lineman's pliers differ in size and proportions; the long-nose has the longest jaws."""
    dims = {}
    for tool in ("longnose_pliers", "lineman_pliers_a", "lineman_pliers_b"):
        left = _posed(tool, 0.0)[f"{tool}_left"]
        # The root frame's origin is the pivot: jaw length = max x, handle length = -min x.
        dims[tool] = (left.bounds[1][0], -left.bounds[0][0])
    jaw = {t: d[0] for t, d in dims.items()}
    ratio = {t: d[0] / d[1] for t, d in dims.items()}
    assert jaw["longnose_pliers"] > 1.3 * max(jaw["lineman_pliers_a"], jaw["lineman_pliers_b"])
    assert sum(dims["lineman_pliers_a"]) > sum(dims["lineman_pliers_b"]) + 0.03
    assert abs(ratio["lineman_pliers_a"] - ratio["lineman_pliers_b"]) > 0.05


@pytest.mark.parametrize("tool", ["longnose_pliers", "lineman_pliers_a", "lineman_pliers_b"])
def test_pliers_pivot(tool):
    """The revolute axis passes through the pivot boss, where each half keeps one half of the thickness."""
    urdf = _load(tool)
    joint = urdf.joint_map[f"{tool}_right_joint"]
    pivot = joint.origin[:3, 3]
    np.testing.assert_allclose(pivot[:2], 0.0, atol=1e-9)  # the root frame sits on the pivot
    parts = _posed(tool, 0.0)
    left, right = parts[f"{tool}_left"], parts[f"{tool}_right"]
    steel = 0.002  # well inside either half of the boss
    above, below = pivot + [0.0, 0.0, steel], pivot - [0.0, 0.0, steel]
    assert right.contains([above])[0] and not right.contains([below])[0]
    assert left.contains([below])[0] and not left.contains([above])[0]
    # Opening: the right half turns about the pivot; its jaw tip moves to +y.
    tip_closed = _posed(tool, 0.0)[f"{tool}_right"]
    tip_open = _posed(tool, 1.0)[f"{tool}_right"]
    i = np.argmax(tip_closed.vertices[:, 0])
    q = joint.limit.upper
    rot = trimesh.transformations.rotation_matrix(q, [0, 0, 1], pivot)
    np.testing.assert_allclose(
        tip_open.vertices[i], trimesh.transform_points(tip_closed.vertices[[i]], rot)[0], atol=1e-7
    )
    assert tip_open.vertices[i, 1] > tip_closed.vertices[i, 1] + 0.02


@pytest.mark.parametrize("tool", ["flashlight", "screwdriver"])
def test_coaxial_parts(tool):
    """Flashlight head and screwdriver shaft are solids of revolution about the root part's long axis."""
    child = next(link for link, (jtype, _) in STRUCTURE[tool].items() if jtype)
    m = _mesh(tool, child)
    v = m.vertices
    # The generator turns profiles with 30 segments: a turn by 12 degrees about the link's x axis maps
    # every vertex onto a vertex.
    rot = trimesh.transformations.rotation_matrix(2.0 * np.pi / 30.0, [1.0, 0.0, 0.0])
    turned = trimesh.transform_points(v, rot)
    nearest = np.min(np.linalg.norm(turned[:, None, :] - v[None, :, :], axis=2), axis=1)
    assert nearest.max() < 1e-6
    root = _posed(tool, 0.0)[next(iter(STRUCTURE[tool]))]
    origin = _load(tool).get_transform(child)[:3, 3]
    # The root part is symmetric about the same axis: it passes through the middle of its box in y and z.
    np.testing.assert_allclose(origin[1:], root.bounds.mean(axis=0)[1:], atol=1e-6)


@pytest.mark.parametrize("tool", TOOLS)
def test_no_interpenetration(tool):
    """No two parts overlap at joint values across the range (the pliers halves meet in a lap joint)."""
    pytest.importorskip("manifold3d")
    for fraction in (0.0, 0.3, 0.7, 1.0):
        parts = [_to_manifold(m) for m in _posed(tool, fraction).values()]
        for a in range(len(parts)):
            for b in range(a + 1, len(parts)):
                assert (parts[a] ^ parts[b]).volume() < 1e-9  # 1 mm^3


_NUMBER = re.compile(r"-?\d+(?:\.\d*)?(?:e[-+]?\d+)?")


def _same_geometry(fresh: Path, shipped: Path) -> None:
    """The meshes within 0.05 mm of each other both ways; the URDF's text the same but for its numbers, which
    agree closely (the mass properties follow the triangulation)."""
    if fresh.suffix == ".stl":
        a, b = trimesh.load(fresh), trimesh.load(shipped)
        for x, y in ((a, b), (b, a)):
            assert np.abs(trimesh.proximity.signed_distance(y, x.vertices)).max() < 5e-5, fresh
        assert a.volume == pytest.approx(b.volume, rel=1e-4), fresh
    else:
        text_a, text_b = fresh.read_text(), shipped.read_text()
        assert _NUMBER.sub("#", text_a) == _NUMBER.sub("#", text_b), fresh
        for line_a, line_b in zip(text_a.splitlines(), text_b.splitlines(), strict=True):
            na = np.array([float(x) for x in _NUMBER.findall(line_a)])
            nb = np.array([float(x) for x in _NUMBER.findall(line_b)])
            # Inertia [kg m^2] is 1e-6..1e-4 here; lengths [m] and masses [kg] agree to 10 um and 10 mg.
            atol = 1e-9 if "<inertia" in line_a else 1e-5
            np.testing.assert_allclose(na, nb, rtol=1e-3, atol=atol, err_msg=f"{fresh}: {line_a}")


def test_generator_reproduces_assets(tmp_path):
    """Re-running scripts/make_tools.py gives files byte-identical to the shipped assets under manifold3d 3.x,
    which made them; 4.x triangulates differently, and its files must give the same solids."""
    mf = pytest.importorskip("manifold3d")
    subprocess.run(
        [sys.executable, str(REPO_ROOT / "scripts" / "make_tools.py"), "--out", str(tmp_path), "--quiet"],
        check=True,
        cwd=REPO_ROOT,
    )
    shipped = sorted(p.relative_to(tool_dir(TOOLS[0]).parent) for p in tool_dir(TOOLS[0]).parent.rglob("*.*"))
    fresh = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.*"))
    assert fresh == shipped
    assert len(fresh) == len(TOOLS) + 18
    for rel in fresh:
        if hasattr(mf, "FillRule"):  # 3.x
            assert (tmp_path / rel).read_bytes() == (tool_dir(TOOLS[0]).parent / rel).read_bytes(), rel
        else:
            _same_geometry(tmp_path / rel, tool_dir(TOOLS[0]).parent / rel)
