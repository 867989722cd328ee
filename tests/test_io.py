"""Tests of wbp.io: URDF loading (structure, geometry, FK vs yourdfpy, errors) and scene folders."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy

from wbp.io import (
    load_object,
    load_scene_models,
    quantize_depth,
    quantize_heatmap,
    read_scene,
    validate_scene,
    write_scene,
)
from wbp.model import axis_angle_matrix
from wbp.types import Frame, JointType, ModelError, Scene, SceneError, SceneObject

DATA = Path(__file__).parent / "data"
ARTICULATED = DATA / "articulated.urdf"
TWO_BRANCHES = DATA / "two_branches.urdf"


def _rpy(xyz, rpy):
    """URDF <origin> as a 4x4 (fixed-axis roll, pitch, yaw), written independently of yourdfpy."""
    r, p, y = rpy
    T = np.eye(4)
    T[:3, :3] = (
        axis_angle_matrix([0, 0, 1], y) @ axis_angle_matrix([0, 1, 0], p) @ axis_angle_matrix([1, 0, 0], r)
    )
    T[:3, 3] = xyz
    return T


def _random_pose(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def _write_urdf(tmp_path, body, name="robot.urdf"):
    path = tmp_path / name
    path.write_text(f'<?xml version="1.0"?>\n<robot name="t">\n{body}\n</robot>\n')
    return path


BOX_LINK = '<link name="{}"><visual><geometry><box size="0.01 0.02 0.03"/></geometry></visual></link>'


# ---------------------------------------------------------------------------------------------------------
# load_object: structure and geometry
# ---------------------------------------------------------------------------------------------------------


def test_structure_of_folded_model():
    """Parts are the links with geometry (root first), folded joints keep the moving joint's name and type."""
    m = load_object(ARTICULATED, n_points=50)
    assert m.name == "fixture_tool"
    assert m.part_names == ["base", "arm", "slider", "wheel", "cap"]
    joints = {j.name: j for j in m.joints}
    assert set(joints) == {"hinge", "slide", "spin", "cap_joint"}
    idx = m.part_index
    expected = {
        "hinge": (JointType.REVOLUTE, "base", "arm"),
        "slide": (JointType.PRISMATIC, "arm", "slider"),
        "spin": (JointType.CONTINUOUS, "base", "wheel"),
        "cap_joint": (JointType.FIXED, "base", "cap"),
    }
    for name, (jtype, parent, child) in expected.items():
        assert (joints[name].type, joints[name].parent, joints[name].child) == (
            jtype,
            idx(parent),
            idx(child),
        )
    placed = {m.root}
    for j in m.joints:
        assert j.parent in placed, "a joint's parent part must come before its child"
        placed.add(j.child)
    np.testing.assert_allclose(m.root_offset, _rpy([0.1, -0.2, 0.3], [0.3, -0.2, 0.5]), atol=1e-12)
    # Folding: the fixed joint before 'slide' enters its origin, the one after 'spin' its child_offset.
    np.testing.assert_allclose(
        joints["slide"].origin,
        _rpy([0.06, 0, 0.01], [-0.4, 0.1, 0.7]) @ _rpy([0.01, 0.02, 0], [0.5, 0, -0.2]),
        atol=1e-12,
    )
    np.testing.assert_allclose(joints["slide"].child_offset, np.eye(4), atol=0)
    np.testing.assert_allclose(
        joints["spin"].origin, _rpy([-0.03, 0.02, 0.01], [1.0, -0.5, 0.25]), atol=1e-12
    )
    np.testing.assert_allclose(
        joints["spin"].child_offset, _rpy([0.02, 0, -0.01], [0.3, 0.6, -0.9]), atol=1e-12
    )


def test_joint_axes_and_limits():
    """Axes are normalised; limits come from <limit>, continuous takes [-pi, pi] and fixed [0, 0]."""
    joints = {j.name: j for j in load_object(ARTICULATED, n_points=10).joints}
    np.testing.assert_allclose(joints["hinge"].axis, np.array([0.3, -1, 2]) / np.linalg.norm([0.3, -1, 2]))
    np.testing.assert_allclose(joints["spin"].axis, [0, 1, 0])
    np.testing.assert_allclose(joints["slide"].axis, [0.6, 0, 0.8])
    assert (joints["hinge"].lower, joints["hinge"].upper) == (-0.8, 1.2)
    assert (joints["slide"].lower, joints["slide"].upper) == (-0.01, 0.05)
    assert (joints["spin"].lower, joints["spin"].upper) == (-np.pi, np.pi)
    assert (joints["cap_joint"].lower, joints["cap_joint"].upper) == (0.0, 0.0)


def test_prismatic_non_unit_axis_moves_by_joint_value(tmp_path):
    """A prismatic joint with axis (0, 0, 2) moves its child by q metres along z (the axis is normalised)."""
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a")
        + BOX_LINK.format("b")
        + '<joint name="p" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="0 0 2"/>'
        '<limit lower="0" upper="1"/></joint>',
    )
    poses = load_object(path, n_points=10).part_poses(np.eye(4), {"p": 0.25})
    np.testing.assert_allclose(poses["b"][:3, 3], [0, 0, 0.25], atol=1e-15)


@pytest.mark.parametrize("urdf", [ARTICULATED, TWO_BRANCHES], ids=lambda p: p.stem)
def test_forward_kinematics_matches_yourdfpy(urdf, rng):
    """part_poses equals yourdfpy's forward kinematics on random joint values and random base poses."""
    model = load_object(urdf, n_points=10)
    ref = yourdfpy.URDF.load(str(urdf), build_scene_graph=True, load_meshes=False)
    for _ in range(20):
        q = model.random_joint_values(rng)
        base = _random_pose(rng)
        ref.update_cfg(q)
        ours = model.part_poses(base, q)
        for name, pose in ours.items():
            expected = base @ ref.get_transform(frame_to=name, frame_from=ref.base_link)
            np.testing.assert_allclose(pose, expected, atol=1e-12, err_msg=f"part {name}, q={q}")


def test_mesh_scale_origin_and_primitives():
    """Mesh files get <mesh scale> then the visual <origin>; primitives take their URDF sizes."""
    m = load_object(ARTICULATED, n_points=10)
    arm = m.parts[m.part_index("arm")]
    tetra = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0, 0, 0.02]]) * [0.5, 1, 2]
    T = _rpy([0.08, 0, 0], [0.1, 0.2, 0.3])
    expected = tetra @ T[:3, :3].T + T[:3, 3]
    # Every transformed tetrahedron corner is a vertex of the merged arm mesh.
    d = np.linalg.norm(arm.mesh.vertices[None] - expected[:, None], axis=2).min(axis=1)
    np.testing.assert_allclose(d, 0, atol=1e-12)
    # The cylinder along x (rotated z axis), radius 0.01, length 0.08 starting at x = 0.
    assert arm.bbox[0, 0] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(arm.bbox[0, 1:], [-0.01, -0.01], atol=1e-9)
    slider = m.parts[m.part_index("slider")]
    np.testing.assert_allclose(slider.center, [0, 0, 0.005], atol=1e-12)
    assert slider.radius == pytest.approx(0.008, rel=1e-9)


def test_collision_fallback_package_path_and_collada_units():
    """A link without visuals uses its collision mesh (package://); COLLADA <unit meter> scales the mesh."""
    m = load_object(ARTICULATED, n_points=10)
    wheel = m.parts[m.part_index("wheel")]
    stl = trimesh.load(DATA / "meshes" / "wedge.stl", force="mesh")
    T = _rpy([0.001, 0.002, 0.003], [0, 0, 0.5])
    expected = np.asarray(stl.vertices) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(np.sort(wheel.mesh.vertices, axis=0), np.sort(expected, axis=0), atol=1e-12)
    cap = m.parts[m.part_index("cap")]
    np.testing.assert_allclose(cap.bbox, [[-0.01, -0.02, -0.03], [0.01, 0.02, 0.03]], atol=1e-12)


def test_package_path_prefers_the_named_package(tmp_path, monkeypatch):
    """package://pkg/meshes/m.stl resolves to the folder named pkg (an ancestor of the URDF, or on
    $ROS_PACKAGE_PATH) before the package-less guess beside the URDF."""
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    for folder, size in (("pkg_a/meshes", 0.1), ("pkg_a/urdf/meshes", 0.3), ("ros/pkg_b/meshes", 0.2)):
        (tmp_path / folder).mkdir(parents=True)
        trimesh.creation.box([size] * 3).export(tmp_path / folder / "m.stl")
    mesh = '<mesh filename="package://{}/meshes/m.stl"/>'
    link = f'<link name="l"><visual><geometry>{mesh}</geometry></visual></link>'
    a = _write_urdf(tmp_path / "pkg_a" / "urdf", link.format("pkg_a"))
    extent = load_object(a, n_points=10).parts[0].bbox
    np.testing.assert_allclose(extent[1] - extent[0], [0.1] * 3, atol=1e-9)
    (tmp_path / "elsewhere").mkdir()
    b = _write_urdf(tmp_path / "elsewhere", link.format("pkg_b"))
    with pytest.raises(ModelError, match="package://pkg_b"):
        load_object(b, n_points=10)
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "ros"))
    extent = load_object(b, n_points=10).parts[0].bbox
    np.testing.assert_allclose(extent[1] - extent[0], [0.2] * 3, atol=1e-9)


def test_samples_bounding_sphere_and_bbox():
    """Sample points lie on the surface, are seeded, and the sphere and AABB contain every vertex tightly."""
    a = load_object(ARTICULATED, n_points=200, seed=3)
    b = load_object(ARTICULATED, n_points=200, seed=3)
    c = load_object(ARTICULATED, n_points=200, seed=4)
    for pa, pb, pc in zip(a.parts, b.parts, c.parts, strict=True):
        assert pa.points.shape == (200, 3)
        np.testing.assert_array_equal(pa.points, pb.points)
        assert not np.allclose(pa.points, pc.points)
        _, dist, _ = trimesh.proximity.closest_point(pa.mesh, pa.points)
        np.testing.assert_allclose(dist, 0, atol=1e-9)
        v = pa.mesh.vertices
        np.testing.assert_allclose(pa.bbox, [v.min(axis=0), v.max(axis=0)], atol=0)
        r = np.linalg.norm(v - pa.center, axis=1)
        assert r.max() <= pa.radius + 1e-15
        assert r.max() == pytest.approx(pa.radius, rel=1e-12)


# ---------------------------------------------------------------------------------------------------------
# load_object: errors
# ---------------------------------------------------------------------------------------------------------


def test_missing_urdf(tmp_path):
    """A missing URDF raises ModelError naming the file."""
    path = tmp_path / "nope.urdf"
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*not found"):
        load_object(path)


@pytest.mark.parametrize(
    ("text", "what"),
    [
        ('<robot name="t"><link name="a"></robot>', "malformed XML"),
        ('<robot name="t"><link/></robot>', "a <link> without a name"),
        ('<model name="t"><link name="a"/></model>', "not <robot>"),
        # Unexpanded xacro: yourdfpy drops the macro's links and joints, so it loaded as a smaller object.
        (
            '<robot name="t" xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:macro name="m"/>'
            '<link name="a"/></robot>',
            "a xacro file; expand it to plain URDF first",
        ),
        (
            '<robot name="t" xmlns:xacro="http://www.ros.org/wiki/xacro"><link name="a"/></robot>',
            "a xacro file",
        ),
        (
            '<robot name="t"><link name="a"><visual><origin xyz="0 0 nan"/><geometry><box size="1 1 1"/>'
            "</geometry></visual></link></robot>",
            "link 'a' has a geometry <origin> that is not finite",
        ),
        (
            f'<robot name="t">{BOX_LINK.format("a")}{BOX_LINK.format("b")}<joint name="j" type="fixed">'
            '<origin xyz="0 0 nan"/><parent link="a"/><child link="b"/></joint></robot>',
            "joint 'j' has an <origin> that is not finite",
        ),
        # yourdfpy's own errors named none of these ("'NoneType' object is not subscriptable", ...).
        ('<robot name="t"><link name="a"><visual/></link></robot>', "link 'a' has a <visual> without a"),
        (
            '<robot name="t"><link name="a"><collision><geometry/></collision></link></robot>',
            "<collision> without",
        ),
        (
            f'<robot name="t">{BOX_LINK.format("a")}<joint name="j" type="fixed"><parent link="a"/>'
            "</joint></robot>",
            "joint 'j' has no <child link=...>",
        ),
        (f'<robot name="t">{BOX_LINK.format("a")}<joint type="fixed"/></robot>', "a <joint> without a name"),
    ],
    ids=[
        "xml",
        "no name",
        "not robot",
        "xacro macro",
        "xacro namespace",
        "nan visual origin",
        "nan joint origin",
        "visual without geometry",
        "empty geometry",
        "joint without child",
        "joint without name",
    ],
)
def test_malformed_urdf(tmp_path, text, what):
    """Malformed XML, a link without a name, a wrong root element, an unexpanded xacro file and a
    non-finite origin raise ModelError naming the file (a NaN joint origin read and solved silently)."""
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*" + what):
        load_object(path)


def test_missing_mesh_names_mesh_and_link(tmp_path):
    """A missing mesh file raises ModelError naming the URDF, the mesh filename and the link."""
    path = _write_urdf(
        tmp_path,
        '<link name="handle"><visual><geometry><mesh filename="meshes/gone.stl"/></geometry></visual></link>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*meshes/gone.stl.*'handle'"):
        load_object(path)


@pytest.mark.parametrize("jtype", ["floating", "planar", "ball"])
def test_unsupported_joint_type(tmp_path, jtype):
    """floating, planar and unknown joint types raise ModelError naming the joint."""
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a") + BOX_LINK.format("b") + f'<joint name="odd_joint" type="{jtype}">'
        '<parent link="a"/><child link="b"/></joint>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + f".*'odd_joint'.*{jtype}"):
        load_object(path)


@pytest.mark.parametrize(("lower", "upper"), [("-inf", "inf"), ("0", "inf"), ("nan", "1")])
def test_limits_not_finite(tmp_path, lower, upper):
    """A revolute or prismatic limit that is not finite raises ModelError naming the joint (an infinite
    range loaded, then failed in the joint sampling)."""
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a") + BOX_LINK.format("b") + '<joint name="hinge" type="revolute">'
        f'<parent link="a"/><child link="b"/><axis xyz="0 0 1"/><limit lower="{lower}" upper="{upper}"/>'
        "</joint>",
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*'hinge'.*not finite"):
        load_object(path)


def test_mesh_without_triangles(tmp_path):
    """A mesh file with vertices but no faces raises ModelError naming the mesh and the link."""
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    path = _write_urdf(
        tmp_path,
        '<link name="cloud"><visual><geometry><mesh filename="points.obj"/></geometry></visual></link>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*points.obj.*'cloud'.*no triangles"):
        load_object(path)


def test_no_link_with_geometry(tmp_path):
    """A URDF whose links all lack geometry raises ModelError naming the file."""
    path = _write_urdf(
        tmp_path,
        '<link name="a"/><link name="b"/>'
        '<joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*no link has geometry"):
        load_object(path)


@pytest.mark.parametrize("role", ["parent", "child"])
def test_joint_with_missing_link(tmp_path, role):
    """A joint naming a link that does not exist raises ModelError naming the joint and the link."""
    links = {"parent": "a", "child": "b"}
    links[role] = "ghost"
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a")
        + BOX_LINK.format("b")
        + f'<joint name="j1" type="fixed"><parent link="{links["parent"]}"/>'
        f'<child link="{links["child"]}"/></joint>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + f".*'j1'.*{role}.*'ghost'"):
        load_object(path)


def test_two_moving_joints_through_geometryless_link(tmp_path):
    """Two non-fixed joints between two parts (via a link without geometry) raise ModelError naming both."""
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a")
        + '<link name="mid"/>'
        + BOX_LINK.format("b")
        + '<joint name="r1" type="continuous"><parent link="a"/><child link="mid"/></joint>'
        '<joint name="r2" type="continuous"><parent link="mid"/><child link="b"/></joint>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*'r1', 'r2'"):
        load_object(path)


def test_one_moving_joint_to_two_parts_through_geometryless_link(tmp_path):
    """A moving joint into a link without geometry that branches by fixed joints to two parts would fold into
    two independent joints: ModelError naming the joint and both links (the parts must move together)."""
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a")
        + '<link name="hub"/>'
        + BOX_LINK.format("b")
        + BOX_LINK.format("c")
        + '<joint name="j" type="continuous"><parent link="a"/><child link="hub"/></joint>'
        '<joint name="f1" type="fixed"><parent link="hub"/><child link="b"/><origin xyz="0.1 0 0"/></joint>'
        '<joint name="f2" type="fixed"><parent link="hub"/><child link="c"/><origin xyz="0 0.1 0"/></joint>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*'j' moves links 'b' and 'c'"):
        load_object(path)
    # The same tree with fixed joints only is one rigid object of three parts.
    rigid = path.read_text().replace('type="continuous"', 'type="fixed"')
    path.write_text(rigid)
    model = load_object(path)
    assert model.part_names == ["a", "b", "c"] and all(j.type == JointType.FIXED for j in model.joints)


def test_mimic_joint_refused(tmp_path):
    """A <mimic> joint (coupled to another) raises ModelError naming both joints rather than loading as a free
    joint."""
    limit = '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/>'
    path = _write_urdf(
        tmp_path,
        BOX_LINK.format("a")
        + BOX_LINK.format("b")
        + BOX_LINK.format("c")
        + f'<joint name="j1" type="revolute"><parent link="a"/><child link="b"/>{limit}</joint>'
        f'<joint name="j2" type="revolute"><parent link="a"/><child link="c"/>{limit}'
        '<mimic joint="j1" multiplier="-1"/></joint>',
    )
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*'j2' mimics joint 'j1'"):
        load_object(path)


@pytest.mark.parametrize(
    ("body", "pattern"),
    [
        (BOX_LINK.format("a") + BOX_LINK.format("b"), "several root links"),
        (
            BOX_LINK.format("a")
            + BOX_LINK.format("b")
            + BOX_LINK.format("c")
            + '<joint name="j1" type="fixed"><parent link="a"/><child link="c"/></joint>'
            '<joint name="j2" type="fixed"><parent link="b"/><child link="c"/></joint>',
            "'c' is the child of two joints",
        ),
        (
            '<link name="world"/>'
            + BOX_LINK.format("a")
            + '<joint name="slider" type="continuous"><parent link="world"/><child link="a"/></joint>',
            "fixed joints only.*'slider'",
        ),
        (
            BOX_LINK.format("a")
            + BOX_LINK.format("b")
            + '<joint name="hinge" type="revolute"><parent link="a"/><child link="b"/></joint>',
            "'hinge' .*no <limit>",
        ),
    ],
    ids=["two-roots", "two-parents", "moving-root", "no-limit"],
)
def test_bad_link_tree(tmp_path, body, pattern):
    """A URDF that is not one tree, has a moving root or a revolute joint without limits raises ModelError."""
    path = _write_urdf(tmp_path, body)
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*" + pattern):
        load_object(path)


# ---------------------------------------------------------------------------------------------------------
# Scene folders
# ---------------------------------------------------------------------------------------------------------


def _random_scene(rng, folder, W=64, H=48):
    """A random scene with two objects: one URDF copied inside the scene folder, one outside (absolute)."""
    (folder / "models").mkdir(parents=True)
    inside = folder / "models" / "two_branches.urdf"
    shutil.copy(TWO_BRANCHES, inside)
    K = np.array(
        [[rng.uniform(50, 80), 0.0, W / 2 + rng.normal()], [0.0, rng.uniform(50, 80), H / 2], [0, 0, 1]]
    )
    depth = rng.uniform(0.2, 2.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0.0
    heat = {
        "tool": {p: rng.random((H, W)).astype(np.float32) for p in ("base", "arm", "slider")},
        "clamp": {"body": rng.random((H, W)).astype(np.float32)},
    }
    heat["tool"]["base"][0, :2] = [0.0, 1.0]  # both ends of the range
    frame = Frame(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth, K=K, heatmaps=heat)
    gt = {
        "tool": {p: _random_pose(rng) for p in ("base", "arm", "slider", "wheel", "cap")},
        "clamp": {p: _random_pose(rng) for p in ("body", "jaw")},
    }
    objects = [SceneObject("tool", str(ARTICULATED)), SceneObject("clamp", str(inside))]
    return Scene(frame=frame, objects=objects, gt=gt, depth_scale=0.0005)


def test_scene_round_trip(tmp_path, rng):
    """write then read gives identical rgb, K and gt, quantised depth and heatmaps, and stable PNG bytes."""
    scene = _random_scene(rng, tmp_path / "a")
    write_scene(tmp_path / "a", scene)
    back = read_scene(tmp_path / "a")
    f, g = scene.frame, back.frame
    np.testing.assert_array_equal(g.rgb, f.rgb)
    assert g.rgb.dtype == np.uint8 and g.depth.dtype == np.float32
    np.testing.assert_array_equal(g.K, f.K)
    np.testing.assert_array_equal(g.depth, quantize_depth(f.depth, scene.depth_scale))
    np.testing.assert_allclose(g.depth, f.depth, atol=scene.depth_scale / 2 + 1e-6)
    assert set(g.heatmaps) == set(f.heatmaps)
    for obj, parts in f.heatmaps.items():
        assert set(g.heatmaps[obj]) == set(parts)
        for part, h in parts.items():
            np.testing.assert_array_equal(g.heatmaps[obj][part], quantize_heatmap(h))
            np.testing.assert_allclose(g.heatmaps[obj][part], h, atol=0.5 / 255 + 1e-7)
    assert back.depth_scale == scene.depth_scale
    assert [(o.name, Path(o.urdf)) for o in back.objects] == [
        ("tool", ARTICULATED.absolute()),
        ("clamp", (tmp_path / "a" / "models" / "two_branches.urdf").absolute()),
    ]
    for obj, parts in scene.gt.items():
        for part, T in parts.items():
            np.testing.assert_array_equal(back.gt[obj][part], T)
    entries = json.loads((tmp_path / "a" / "objects.json").read_text())
    assert entries[1]["urdf"] == "models/two_branches.urdf"
    assert Path(entries[0]["urdf"]).is_absolute()
    # write(read(write(x))) == write(x), byte for byte in the images.
    write_scene(tmp_path / "b", back)
    files = [p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.png")]
    assert len(files) == 6
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_rewrite_removes_stale_scene_files(tmp_path, rng):
    """Writing a scene over an older one removes heatmaps and gt.json the new scene does not have."""
    scene = _random_scene(rng, tmp_path)
    write_scene(tmp_path, scene)
    del scene.frame.heatmaps["clamp"]
    scene.gt = None
    write_scene(tmp_path, scene)
    back = read_scene(tmp_path)
    assert set(back.frame.heatmaps) == {"tool"} and back.gt is None


@pytest.mark.parametrize("error", [KeyboardInterrupt, SceneError])
def test_interrupted_write_of_a_new_folder_leaves_nothing(tmp_path, rng, monkeypatch, error):
    """A write into a new folder that stops midway (Ctrl-C, or a full disk's SceneError) leaves no folder and
    no hidden partial one: it was a folder with camera.json, rgb, depth and objects.json but no heatmaps or
    gt.json, which read_scene took for a complete scene without ground truth."""
    import wbp.io.scene

    scene = _random_scene(rng, tmp_path / "src")
    real = wbp.io.scene._write_image

    def stop(file, image):
        if "heatmaps" in str(file):
            raise error("disk full") if error is SceneError else error
        return real(file, image)

    monkeypatch.setattr(wbp.io.scene, "_write_image", stop)
    with pytest.raises(error):
        write_scene(tmp_path / "new", scene)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]
    monkeypatch.setattr(wbp.io.scene, "_write_image", real)
    write_scene(tmp_path / "new", scene)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new", "src"]
    assert read_scene(tmp_path / "new").gt is not None


def test_write_scene_writes_camera_json_last(tmp_path, rng, monkeypatch):
    """camera.json, which makes a folder a scene (read_scene, localize's batch), is written last: a process
    killed outright mid-write leaves a folder that does not read as a scene."""
    import wbp.io.scene

    order = []
    for name in ("_write_image", "_write_json"):
        real = getattr(wbp.io.scene, name)
        monkeypatch.setattr(wbp.io.scene, name, lambda f, x, real=real: (order.append(f.name), real(f, x))[1])
    scene = _random_scene(rng, tmp_path / "src")
    write_scene(tmp_path / "new", scene)
    assert order[-1] == "camera.json" and order.count("camera.json") == 1 and "gt.json" in order
    order.clear()
    write_scene(tmp_path / "new", scene)  # into an existing folder, in place
    assert order[-1] == "camera.json"


def test_write_scene_refuses_a_file_for_a_folder(tmp_path, rng):
    scene = _random_scene(rng, tmp_path / "src")
    (tmp_path / "f").write_text("")
    with pytest.raises(SceneError, match="is a file, not a scene folder"):
        write_scene(tmp_path / "f", scene)


def test_quantize_known_values():
    """quantize_depth rounds to multiples of depth_scale, quantize_heatmap to multiples of 1/255."""
    d = np.array([[0.0, 0.0012, 0.0016, 1.2344]], dtype=np.float32)
    np.testing.assert_allclose(quantize_depth(d, 0.001), [[0.0, 0.001, 0.002, 1.234]], rtol=1e-7)
    h = np.array([0.0, 0.3 / 255, 0.7 / 255, 1.0])
    np.testing.assert_allclose(quantize_heatmap(h), [0.0, 0.0, 1 / 255, 1.0], rtol=1e-7)


def test_load_scene_models_and_validate(tmp_path, rng):
    """Scene models load by object name; a heatmap or gt part the URDF lacks raises SceneError naming it."""
    scene = _random_scene(rng, tmp_path)
    write_scene(tmp_path, scene)
    scene = read_scene(tmp_path)
    models = load_scene_models(scene, n_points=10)
    assert models["tool"].part_names[0] == "base" and models["clamp"].part_names == ["body", "jaw"]
    validate_scene(scene, models, tmp_path)
    scene.frame.heatmaps["clamp"]["handle"] = np.zeros((48, 64), np.float32)
    file = tmp_path / "heatmaps" / "clamp" / "handle.png"
    with pytest.raises(SceneError, match=re.escape(str(file)) + ".*'handle'.*body, jaw"):
        validate_scene(scene, models, tmp_path)
    del scene.frame.heatmaps["clamp"]["handle"]
    scene.gt["tool"]["blade"] = np.eye(4)
    with pytest.raises(SceneError, match=re.escape(str(tmp_path / "gt.json")) + ".*'blade'"):
        validate_scene(scene, models, tmp_path)
    del scene.gt["tool"]["blade"]
    del scene.gt["clamp"]["body"]  # ADD runs over every part: a partial ground truth is refused
    with pytest.raises(SceneError, match=re.escape(str(tmp_path / "gt.json")) + ".*'clamp'.*no pose.*body"):
        validate_scene(scene, models, tmp_path)


@pytest.fixture
def scene_dir(tmp_path, rng):
    """A valid scene folder on disk."""
    folder = tmp_path / "scene"
    write_scene(folder, _random_scene(rng, folder))
    return folder


def _edit_json(file, edit):
    data = json.loads(file.read_text())
    data = edit(data) or data
    file.write_text(json.dumps(data))


def test_read_missing_folder(tmp_path):
    """A missing scene folder raises SceneError naming it."""
    with pytest.raises(SceneError, match=re.escape(str(tmp_path / "nope")) + ".*not found"):
        read_scene(tmp_path / "nope")


@pytest.mark.parametrize("name", ["camera.json", "rgb.png", "depth.png", "objects.json"])
def test_read_missing_required_file(scene_dir, name):
    """A missing required file raises SceneError naming it."""
    (scene_dir / name).unlink()
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / name)) + ".*missing"):
        read_scene(scene_dir)


@pytest.mark.parametrize("name", ["rgb.png", "depth.png", "heatmaps/tool/arm.png"])
def test_read_unreadable_image(scene_dir, name):
    """An image file that is not an image raises SceneError naming it."""
    (scene_dir / name).write_bytes(b"not a png")
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / name)) + ".*unreadable"):
        read_scene(scene_dir)


@pytest.mark.parametrize("name", ["rgb.png", "depth.png", "heatmaps/clamp/body.png"])
def test_read_wrong_image_size(scene_dir, name):
    """An image whose size differs from camera.json raises SceneError naming it."""
    import cv2

    image = cv2.imread(str(scene_dir / name), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(scene_dir / name), image[:, :-1])
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / name)) + ".*63x48.*64x48"):
        read_scene(scene_dir)


def test_read_depth_wrong_type(scene_dir):
    """An 8-bit depth.png raises SceneError naming it."""
    import cv2

    cv2.imwrite(str(scene_dir / "depth.png"), np.zeros((48, 64), np.uint8))
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "depth.png")) + ".*16-bit"):
        read_scene(scene_dir)


@pytest.mark.parametrize(
    "K",
    [
        [[60, 0, 32], [0, 60, 24]],
        [[60, 0, 32, 0], [0, 60, 24, 0], [0, 0, 1, 0]],
        [[-60, 0, 32], [0, 60, 24], [0, 0, 1]],
        [[60, 0, 32], [0, 0, 24], [0, 0, 1]],
        [[60, 0, 32], [0, 60, 24], [0, 0, 2]],
        [[60, 0, 32], [0, 60, 24], [0.1, 0, 1]],
        "K",
    ],
)
def test_read_bad_K(scene_dir, K):
    """A K that is not a 3x3 pinhole matrix raises SceneError naming camera.json."""
    _edit_json(scene_dir / "camera.json", lambda c: c.update(K=K))
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "camera.json")) + ".*K"):
        read_scene(scene_dir)


@pytest.mark.parametrize("scale", [0, -0.001, "1mm"])
def test_read_bad_depth_scale(scene_dir, scale):
    """A depth_scale that is not a positive number raises SceneError naming camera.json."""
    _edit_json(scene_dir / "camera.json", lambda c: c.update(depth_scale=scale))
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "camera.json")) + ".*depth_scale"):
        read_scene(scene_dir)


@pytest.mark.parametrize(
    "objects",
    [{"name": "tool"}, [{"name": "tool"}], [{"urdf": "x.urdf"}], [{"name": "a/b", "urdf": "x.urdf"}], "{"],
    ids=["not-list", "no-urdf", "no-name", "bad-name", "bad-json"],
)
def test_read_malformed_objects(scene_dir, objects):
    """A malformed objects.json raises SceneError naming it."""
    file = scene_dir / "objects.json"
    file.write_text(objects if isinstance(objects, str) else json.dumps(objects))
    with pytest.raises(SceneError, match=re.escape(str(file))):
        read_scene(scene_dir)


def test_read_missing_object_urdf(scene_dir):
    """An object whose URDF does not exist raises SceneError naming objects.json, the object and the path."""
    _edit_json(scene_dir / "objects.json", lambda o: o[1].update(urdf="models/lost.urdf"))
    pattern = (
        re.escape(str(scene_dir / "objects.json"))
        + ".*'clamp'.*"
        + re.escape(str(scene_dir / "models/lost.urdf"))
    )
    with pytest.raises(SceneError, match=pattern):
        read_scene(scene_dir)


@pytest.mark.parametrize(
    "T", [np.eye(3).tolist(), np.eye(4)[:3].tolist(), np.eye(4).T.tolist() + [[0] * 4], "x"]
)
def test_read_gt_not_4x4(scene_dir, T):
    """A gt.json pose that is not a 4x4 matrix raises SceneError naming gt.json and the part."""
    _edit_json(scene_dir / "gt.json", lambda g: g["tool"].update(arm=T))
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "gt.json")) + ".*tool/arm"):
        read_scene(scene_dir)


@pytest.mark.parametrize(
    "R", [np.diag([1.0, 1.0, -1.0]), np.diag([1.0, 1.1, 1.0]), [[1, 0.01, 0], [0, 1, 0], [0, 0, 1]]]
)
def test_read_gt_not_a_rotation(scene_dir, R):
    """A gt.json pose whose rotation block is mirrored, scaled or sheared raises SceneError naming gt.json and
    the part (it would skew every ADD against it); one orthonormal to float32 precision is read."""
    T = np.eye(4)
    T[:3, :3] = R
    _edit_json(scene_dir / "gt.json", lambda g: g["tool"].update(arm=T.tolist()))
    with pytest.raises(
        SceneError, match=re.escape(str(scene_dir / "gt.json")) + ".*tool/arm.*not a rotation"
    ):
        read_scene(scene_dir)
    c, s = np.cos(0.3), np.sin(0.3)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32)
    _edit_json(scene_dir / "gt.json", lambda g: g["tool"].update(arm=T.tolist()))
    np.testing.assert_allclose(read_scene(scene_dir).gt["tool"]["arm"], T)


def test_read_heatmaps_of_unknown_object(scene_dir):
    """A heatmap folder of an object objects.json does not list raises SceneError naming the folder."""
    shutil.copytree(scene_dir / "heatmaps" / "clamp", scene_dir / "heatmaps" / "stranger")
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "heatmaps" / "stranger"))):
        read_scene(scene_dir)


def test_read_stray_heatmap_files(scene_dir):
    """A file under heatmaps/ that is no heatmaps/<object>/<part>.png raises SceneError naming it (it would
    otherwise be skipped and its part, or its object, left to the network); hidden files are ignored."""
    (scene_dir / "heatmaps" / "clamp" / ".DS_Store").write_bytes(b"")
    read_scene(scene_dir)
    for stray in ("heatmaps/clamp/body.PNG", "heatmaps/tool/arm.jpg", "heatmaps/loose.png"):
        (scene_dir / stray).write_bytes(b"")
        with pytest.raises(SceneError, match=re.escape(str(scene_dir / stray)) + ".*expected only"):
            read_scene(scene_dir)
        (scene_dir / stray).unlink()


def test_read_empty_objects_and_skewed_K(scene_dir):
    """An empty objects.json and a K with skew (which the pinhole model would drop) raise SceneError."""
    _edit_json(scene_dir / "camera.json", lambda c: c["K"][0].__setitem__(1, 0.5))
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "camera.json")) + ".*no skew"):
        read_scene(scene_dir)
    _edit_json(scene_dir / "camera.json", lambda c: c["K"][0].__setitem__(1, 0.0))
    (scene_dir / "objects.json").write_text("[]")
    with pytest.raises(SceneError, match=re.escape(str(scene_dir / "objects.json")) + ".*non-empty"):
        read_scene(scene_dir)


def test_write_depth_scale_types(tmp_path, rng):
    """write_scene takes any real depth_scale (a NumPy float too) up to 1 cm per unit, and refuses a bool, a
    coarser scale (it would round the depth away) and a missing URDF."""
    scene = _random_scene(rng, tmp_path / "src")
    scene.depth_scale = np.float32(0.0005)
    write_scene(tmp_path / "a", scene)
    assert read_scene(tmp_path / "a").depth_scale == pytest.approx(0.0005)
    scene.depth_scale = True
    with pytest.raises(SceneError, match="depth_scale"):
        write_scene(tmp_path / "b", scene)
    scene.depth_scale = 1.0  # "the depth is metres already": depth.png would hold whole metres
    with pytest.raises(SceneError, match=r"depth_scale 1.0 m per depth.png unit rounds every depth to that"):
        write_scene(tmp_path / "b", scene)
    scene.depth_scale = 0.0005
    scene.objects[0] = SceneObject("tool", str(tmp_path / "lost.urdf"))
    with pytest.raises(SceneError, match=re.escape(str(tmp_path / "c" / "objects.json")) + ".*'tool'.*lost"):
        write_scene(tmp_path / "c", scene)
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def _bad_depth(value):
    def edit(scene):
        scene.frame.depth[3, 4] = value

    return edit


def _edit_heat(value):
    def edit(scene):
        scene.frame.heatmaps["tool"]["arm"][5, 6] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "file", "pattern"),
    [
        (_bad_depth(np.nan), "depth.png", "NaN"),
        (_bad_depth(-0.1), "depth.png", "negative"),
        (_bad_depth(100.0), "depth.png", "uint16 range"),
        (_edit_heat(1.5), "heatmaps/tool/arm.png", r"\[0, 1\]"),
        (_edit_heat(-0.01), "heatmaps/tool/arm.png", r"\[0, 1\]"),
        (_edit_heat(np.nan), "heatmaps/tool/arm.png", "1 NaN values"),
        (lambda s: setattr(s, "depth_scale", 0.0), "camera.json", "depth_scale"),
        (lambda s: setattr(s.frame, "K", np.eye(4)), "camera.json", "K"),
        (lambda s: setattr(s.frame, "rgb", s.frame.rgb[:, :-1]), "rgb.png", "uint8 like the depth"),
        (lambda s: setattr(s.frame, "rgb", s.frame.rgb.astype(np.float32)), "rgb.png", "uint8"),
        (lambda s: s.frame.heatmaps["tool"].update(arm=np.zeros((4, 4))), "heatmaps/tool/arm.png", "shape"),
        (lambda s: s.gt["tool"].update(arm=np.eye(3)), "gt.json", "4x4"),
        (lambda s: s.objects.append(SceneObject("tool", "x.urdf")), "objects.json", "unique"),
        (lambda s: s.frame.heatmaps.update(ghost={}), "heatmaps/ghost", "not in the scene"),
    ],
)
def test_write_rejects_invalid_scene(tmp_path, rng, edit, file, pattern):
    """write_scene raises SceneError naming the file an invalid value would go to, and writes nothing."""
    folder = tmp_path / "out"
    scene = _random_scene(rng, tmp_path / "src")
    edit(scene)
    with pytest.raises(SceneError, match=re.escape(str(folder / file)) + ".*" + pattern):
        write_scene(folder, scene)
    assert not folder.exists()


def test_estimate_round_trip_strict_json(tmp_path, rng):
    """estimate.json is strict JSON (a non-finite pose entry, joint or score is null, not a bare NaN token)
    and reads back to the values written, null as NaN; an entry that is not a number is refused."""
    from wbp.io import read_estimate, write_estimate
    from wbp.solver import Estimate

    T = np.eye(4)
    T[:3] = rng.normal(size=(3, 4))
    bad = T.copy()
    bad[1, 3] = np.nan
    est = {"pliers": Estimate(parts={"a": T, "b": bad}, joints={"j": -0.25, "k": np.inf}, score=-3.5)}
    path = tmp_path / "out" / "estimate.json"
    write_estimate(path, est)

    def refuse(token):
        raise AssertionError(f"non-JSON token {token}")

    raw = json.loads(path.read_text(), parse_constant=refuse)
    assert raw["pliers"]["parts"]["b"][1][3] is None and raw["pliers"]["joints"]["k"] is None
    back = read_estimate(path)["pliers"]
    np.testing.assert_array_equal(back["parts"]["a"], T)  # bitwise: floats round-trip through repr
    np.testing.assert_array_equal(back["parts"]["b"], bad)  # NaN where NaN was
    assert back["joints"]["j"] == -0.25 and np.isnan(back["joints"]["k"]) and back["score"] == -3.5
    raw["pliers"]["joints"]["j"] = "open"
    path.write_text(json.dumps(raw))
    with pytest.raises(SceneError, match="joint 'j' is not a number"):
        read_estimate(path)
    # Another shape: a SceneError naming the file (a bare KeyError or AttributeError before).
    for other in ([raw], {"pliers": {"parts": raw["pliers"]["parts"]}}, {"pliers": [1, 2]}):
        path.write_text(json.dumps(other))
        with pytest.raises(SceneError, match=re.escape(str(path)) + ".*expected"):
            read_estimate(path)


def test_zero_distortion_coefficients_are_read_past(scene_dir):
    """camera.json with all-zero distortion coefficients (ROS camera_info's D of a rectified image) reads as
    without them; non-zero ones are refused (test_cli)."""
    camera = json.loads((scene_dir / "camera.json").read_text())
    before = read_scene(scene_dir)
    (scene_dir / "camera.json").write_text(
        json.dumps({**camera, "D": [0.0] * 5, "distortion_model": "plumb_bob"})
    )
    after = read_scene(scene_dir)
    np.testing.assert_array_equal(before.frame.K, after.frame.K)


@pytest.mark.parametrize("tool", ["clamp", "longnose_pliers", "boxcutter"])
def test_joint_residuals_of_known_offsets(tool, rng):
    """Poses from forward kinematics have zero joint residuals; moving a leaf part by a known transform in
    the frame the joint places it in gives that transform's translation and angle at its joint alone."""
    from wbp.assets import tool_urdf
    from wbp.model import axis_angle_matrix

    model = load_object(tool_urdf(tool))
    q = model.random_joint_values(rng)
    q.update({j.name: 0.0 for j in model.joints if j.name not in q})
    base = np.eye(4)
    base[:3, :3] = axis_angle_matrix(rng.normal(size=3) / np.sqrt(3), rng.uniform(0, np.pi))
    base[:3, 3] = rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.8]
    poses = model.part_poses(base, q)
    for dt, dr in model.joint_residuals(poses, q).values():
        assert dt < 1e-9 and dr < 1e-6
    parents = {j.parent for j in model.joints}
    joint = next(j for j in model.joints if j.child not in parents)
    d, angle = rng.uniform(0.005, 0.05), rng.uniform(0.05, 2.0)
    shift = np.eye(4)
    shift[:3, :3] = axis_angle_matrix(rng.normal(size=3), angle)
    direction = rng.normal(size=3)
    shift[:3, 3] = d * direction / np.linalg.norm(direction)
    moved = dict(poses)
    child = model.parts[joint.child].name
    moved[child] = poses[child] @ shift
    res = model.joint_residuals(moved, q)
    assert res[joint.name] == pytest.approx((d, angle), rel=1e-6)
    for name, (dt, dr) in res.items():
        if name != joint.name:
            assert dt < 1e-9 and dr < 1e-6


def test_bundled_tools_are_package_references_that_travel(tmp_path):
    """write_scene refers to a URDF shipped with wbp as package://wbp/..., so that a synthesised scene folder
    copied elsewhere (another machine, another install) still reads; a URDF inside the folder stays relative,
    one elsewhere absolute; another package's package:// is refused with a one-line reason."""
    import shutil

    from wbp.assets import tool_urdf
    from wbp.synth import generate_scene

    scene = generate_scene(seed=4, device="cpu").scene
    write_scene(tmp_path / "a", scene)
    refs = [o["urdf"] for o in json.loads((tmp_path / "a" / "objects.json").read_text())]
    assert refs == [f"package://wbp/assets/tools/{o.name}/{o.name}.urdf" for o in scene.objects]
    shutil.copytree(tmp_path / "a", tmp_path / "moved" / "b")
    back = read_scene(tmp_path / "moved" / "b")
    assert [Path(o.urdf).resolve() for o in back.objects] == [
        tool_urdf(o.name).resolve() for o in scene.objects
    ]

    objects = json.loads((tmp_path / "a" / "objects.json").read_text())
    name = scene.objects[0].name
    shutil.copytree(tool_urdf(name).parent, tmp_path / "a" / "mine")
    objects[0]["urdf"] = str(tmp_path / "a" / "mine" / f"{name}.urdf")  # absolute, inside the folder
    (tmp_path / "a" / "objects.json").write_text(json.dumps(objects))
    write_scene(tmp_path / "a", read_scene(tmp_path / "a"))
    refs = [o["urdf"] for o in json.loads((tmp_path / "a" / "objects.json").read_text())]
    assert refs[0] == f"mine/{name}.urdf" and refs[1].startswith("package://wbp/assets/tools/")
    other = json.loads((tmp_path / "a" / "objects.json").read_text())
    other[1]["urdf"] = "package://other_pkg/robot.urdf"
    (tmp_path / "a" / "objects.json").write_text(json.dumps(other))
    with pytest.raises(
        SceneError, match=r"package://other_pkg/robot.urdf: only package://wbp/... is resolved"
    ):
        read_scene(tmp_path / "a")


@pytest.mark.parametrize(
    "heatmaps, message",
    [
        (
            {"a": np.ones((4, 5))},
            r"Frame.heatmaps must be a dict \{object: \{part: \(H, W\) array\}\}, got dict of",
        ),
        (None, r"Frame.heatmaps must be a dict .*, got NoneType"),
        ({3: {"p": np.ones((4, 5))}}, r"Frame.heatmaps\[3\]\['p'\] is keyed by a non-string"),
        ({"a": {"p": np.full((4, 5), np.nan)}}, r"Frame.heatmaps\['a'\]\['p'\] has 20 NaN values"),
    ],
    ids=["flat dict", "None", "int key", "NaN"],
)
def test_frame_check_names_malformed_heatmaps(heatmaps, message, tmp_path):
    """Frame.check refuses heatmaps that are no {object: {part: array}} of str keys, or hold NaN, with a
    SceneError naming them (they failed inside the check, or a NaN read as a range within [0, 1])."""
    depth = np.ones((4, 5), np.float32)
    K = np.array([[5.0, 0, 2], [0, 5, 1.5], [0, 0, 1]])
    frame = Frame(rgb=np.zeros((4, 5, 3), np.uint8), depth=depth, K=K, heatmaps=heatmaps)
    with pytest.raises(SceneError, match=message):
        frame.check()
    from wbp.assets import tool_urdf

    scene = Scene(frame=frame, objects=[SceneObject("a", str(tool_urdf("hammer")))])
    with pytest.raises(SceneError, match=r"heatmaps"):  # write_scene names the file or folder alike
        write_scene(tmp_path / "s", scene)


def test_write_estimate_takes_back_what_read_estimate_gives(tmp_path):
    """read_estimate's dicts written again give the same file; a localize result instead of its estimates
    is a TypeError that says so."""
    import types

    from wbp.io import read_estimate, write_estimate
    from wbp.solver import Estimate

    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.7]
    est = {
        "pliers": Estimate(parts={"a": T}, joints={"j": 0.25}, score=-3.5, joint_residuals={"j": (0.01, 0.2)})
    }
    write_estimate(tmp_path / "a.json", est)
    write_estimate(tmp_path / "b.json", read_estimate(tmp_path / "a.json"))
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()
    with pytest.raises(TypeError, match=r"a localize result's are its .estimates"):
        write_estimate(tmp_path / "c.json", types.SimpleNamespace(estimates=est))
    # What reads estimates takes an estimate.json's dicts as it takes Estimates (joint_notes and error_rows
    # read attributes only: an AttributeError on a file read back).
    from wbp.checks import JOINT_RESIDUAL_NOTE, joint_notes

    far = {"pliers": Estimate(parts={"a": T}, joints={}, score=0.0, joint_residuals={"j": (0.05, 0.0)})}
    assert JOINT_RESIDUAL_NOTE < 0.05
    write_estimate(tmp_path / "far.json", far)
    assert joint_notes(read_estimate(tmp_path / "far.json")) == joint_notes(far) != []


def test_fixed_branches_through_a_link_without_geometry_keep_their_names(tmp_path):
    """Two fixed branches through one link without geometry (body -> mount -> left, right) fold into two
    joints named after their last URDF joint, the child part's own: both named after the shared first
    one, estimate.json held one joint and one residual, and a moved branch went unseen."""
    box = BOX_LINK.format
    joint = '<joint name="{}" type="fixed"><origin xyz="{}"/><parent link="{}"/><child link="{}"/></joint>'
    path = _write_urdf(
        tmp_path,
        box("body")
        + '<link name="mount"/>'
        + box("left")
        + box("right")
        + joint.format("to_mount", "0 0 0.05", "body", "mount")
        + joint.format("to_left", "-0.03 0 0", "mount", "left")
        + joint.format("to_right", "0.03 0 0", "mount", "right"),
    )
    m = load_object(path, n_points=10)
    assert sorted(m.joint_names) == ["to_left", "to_right"]
    poses = m.part_poses(np.eye(4))
    moved = dict(poses)
    moved["left"] = poses["left"].copy()
    moved["left"][:3, 3] += [0.05, 0.0, 0.0]
    residuals = m.joint_residuals(moved, {j: 0.0 for j in m.joint_names})
    assert residuals["to_left"][0] == pytest.approx(0.05, abs=1e-9) and residuals["to_right"][0] < 1e-9


def test_write_scene_refuses_hidden_part_names(tmp_path, rng):
    """A part named ".right" would be written as heatmaps/<object>/.right.png, which read_scene skips as a
    hidden file: write_scene refuses the name."""
    scene = _random_scene(rng, tmp_path / "src")
    obj = scene.objects[0].name
    part = sorted(scene.frame.heatmaps[obj])[0]
    scene.frame.heatmaps[obj] = {".right": scene.frame.heatmaps[obj][part]}
    with pytest.raises(SceneError, match=r"name '\.right' cannot be used as a file name"):
        write_scene(tmp_path / "s", scene)


def test_frame_of_nested_lists_is_judged_as_arrays():
    """rgb, depth and K given as nested lists are arrays from construction on (they passed Frame.check, which
    reads them through np.asarray, and broke the solver's set-up on .shape); a list of integer millimetres is
    refused as an integer array is; an ndarray stays the caller's own object, not a copy."""
    depth = np.ones((4, 5), np.float32)
    K = [[5.0, 0, 2], [0, 5, 1.5], [0, 0, 1]]
    rgb = np.zeros((4, 5, 3), np.uint8)
    frame = Frame(rgb=rgb, depth=depth.tolist(), K=K)
    assert isinstance(frame.depth, np.ndarray) and isinstance(frame.K, np.ndarray)
    assert (frame.height, frame.width) == (4, 5) and frame.rgb is rgb
    frame.check()
    with pytest.raises(SceneError, match=r"Frame.depth must be float metres, got int64"):
        Frame(rgb=rgb, depth=[[1000] * 5] * 4, K=K).check()


def test_package_exports_the_entry_points_without_importing_warp():
    """``wbp.Solver`` and the other entry points resolve from the package; ``import wbp`` alone imports
    neither Warp nor trimesh (the CLI starts through it); submodules list what they export."""
    code = (
        "import sys, wbp; assert 'warp' not in sys.modules and 'trimesh' not in sys.modules; "
        "from wbp.solver import Solver; from wbp.localize import LocalizeResult; "
        "from wbp.model import ObjectModel; "
        "assert (wbp.Solver, wbp.LocalizeResult, wbp.ObjectModel) == (Solver, LocalizeResult, ObjectModel); "
        "import wbp.solver as s, wbp.localize as l, wbp.metrics as m; "
        "assert 'np' not in s.__all__ and all(hasattr(x, n) for x in (s, l, m) for n in x.__all__); "
        "print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "ok", out.stderr
