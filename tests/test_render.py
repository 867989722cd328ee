"""Tests of the ray-casting renderer (wbp.render, wbp.kernels.render) and the pose helpers (wbp.geometry)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp
from reference import pixel_rays, raycast_reference
from trimesh.ray.ray_triangle import RayMeshIntersector

from wbp.geometry import matrix_to_pq, matrix_to_quat, pq_to_matrix, quat_to_matrix
from wbp.model import axis_angle_matrix
from wbp.render import Renderer, poses_to_warp

WIDTH, HEIGHT = 80, 60
# A 640x480 camera (f = 600 px) scaled down to 80x60.
K_SMALL = np.array([[75.0, 0.0, 40.0], [0.0, 75.0, 30.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A random rotation matrix (uniform quaternion direction)."""
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q))


def random_mesh(rng: np.random.Generator, kind: str) -> trimesh.Trimesh:
    """A closed primitive of random size, 3-10 cm across."""
    if kind == "box":
        return trimesh.creation.box(extents=rng.uniform(0.03, 0.10, size=3))
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=rng.uniform(0.015, 0.05), height=rng.uniform(0.03, 0.10))
    if kind == "icosphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.015, 0.05))
    return trimesh.creation.capsule(radius=rng.uniform(0.015, 0.03), height=rng.uniform(0.01, 0.04))


def random_scene(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], np.ndarray]:
    """Four random convex meshes 0.3-0.8 m in front of the camera, drawn until the image shows overlap.

    Mesh 1 lies wholly in front of mesh 0 and the projections of the balls inscribed in them share a pixel,
    so mesh 1 occludes mesh 0; meshes 2 and 3 are inside the image, clear of every other mesh.
    """
    f = K_SMALL[0, 0]
    kinds = ("box", "cylinder", "icosphere", "capsule")
    for _ in range(10000):
        meshes = [random_mesh(rng, kind) for kind in kinds]
        poses = np.tile(np.eye(4), (len(meshes), 1, 1))
        depths = [
            rng.uniform(0.55, 0.8),
            rng.uniform(0.3, 0.45),
            rng.uniform(0.3, 0.8),
            rng.uniform(0.3, 0.8),
        ]
        for k, (pose, z) in enumerate(zip(poses, depths, strict=True)):
            spread = (0.01, 0.01) if k < 2 else (0.4, 0.3)
            pose[:3, :3] = random_rotation(rng)
            pose[:3, 3] = [rng.uniform(-spread[0], spread[0]) * z, rng.uniform(-spread[1], spread[1]) * z, z]
        points = [m.vertices @ p[:3, :3].T + p[:3, 3] for m, p in zip(meshes, poses, strict=True)]
        centres = np.array([K_SMALL[:2, :2] @ (p[:2, 3] / p[2, 3]) + K_SMALL[:2, 2] for p in poses])
        pixels = [K_SMALL[:2, :2] @ (q[:, :2] / q[:, 2:]).T + K_SMALL[:2, 2:] for q in points]
        outer = np.array(
            [np.linalg.norm(px.T - c, axis=1).max() for px, c in zip(pixels, centres, strict=True)]
        )
        # A convex mesh around its centre contains the ball up to its nearest face plane.
        inner = np.array(
            [np.abs(np.einsum("ij,ij->i", m.face_normals, m.triangles[:, 0])).min() for m in meshes]
        )
        inner_px = 0.95 * f * inner / np.linalg.norm(poses[:, :3, 3], axis=1)
        gap = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        lens = min(inner_px[0], inner_px[1], (inner_px[0] + inner_px[1] - gap[0, 1]) / 2)
        occludes = points[1][:, 2].max() < points[0][:, 2].min() and lens >= 0.75
        clear = all(
            np.all(pixels[k] >= 0.0)
            and np.all(pixels[k] <= [[WIDTH], [HEIGHT]])
            and all(gap[k, j] > outer[k] + outer[j] for j in range(4) if j != k)
            for k in (2, 3)
        )
        if occludes and clear:
            return meshes, poses
    raise RuntimeError("no random scene met the overlap conditions")


def reference_normals(
    meshes: list[trimesh.Trimesh],
    poses: np.ndarray,
    label: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
) -> np.ndarray:
    """Camera-facing face normal (H, W, 3) of the nearest hit of the mesh ``label`` names, float64 trimesh."""
    dirs, _ = pixel_rays(K, width, height)
    normal = np.zeros((len(dirs), 3))
    flat = label.reshape(-1)
    for k, (mesh, pose) in enumerate(zip(meshes, poses, strict=True)):
        m = mesh.copy()
        m.apply_transform(pose)
        tri, ray, loc = RayMeshIntersector(m).intersects_id(
            np.zeros_like(dirs), dirs, multiple_hits=True, return_locations=True
        )
        t = np.einsum("ij,ij->i", loc, dirs[ray])
        order = np.lexsort((t, ray))
        tri, ray = tri[order], ray[order]
        first = np.r_[True, ray[1:] != ray[:-1]]
        tri, ray = tri[first], ray[first]
        mine = flat[ray] == k
        normal[ray[mine]] = m.face_normals[tri[mine]]
    facing = np.einsum("ij,ij->i", normal, dirs) > 0.0
    normal[facing] *= -1.0
    return normal.reshape(height, width, 3)


def test_matrix_to_quat_matches_axis_angle(rng):
    """matrix_to_pq gives the analytic axis-angle quaternion (up to 180 degrees); pq_to_matrix inverts it."""
    axes = rng.normal(size=(2, 6, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = rng.uniform(0.0, np.pi, size=(2, 6))
    angles[0, :3] = [0.0, np.pi, np.pi - 1e-7]
    axes[0, 1] = [0.0, 1.0, 0.0]
    m = np.tile(np.eye(4), (2, 6, 1, 1))
    for i, j in np.ndindex(2, 6):
        m[i, j, :3, :3] = axis_angle_matrix(axes[i, j], angles[i, j])
    m[..., :3, 3] = rng.normal(size=(2, 6, 3))
    pq = matrix_to_pq(m)
    half = angles[..., None] / 2
    expected_q = np.concatenate([axes * np.sin(half), np.cos(half)], axis=-1)
    # At exactly 180 degrees q and -q both have w = 0: compare up to sign.
    sign = np.where(np.sum(pq[..., 3:] * expected_q, axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    assert pq.shape == (2, 6, 7)
    np.testing.assert_allclose(pq[..., :3], m[..., :3, 3], atol=0.0)
    np.testing.assert_allclose(sign * pq[..., 3:], expected_q, atol=1e-12)
    assert np.all(pq[..., 6] >= 0.0)
    np.testing.assert_allclose(pq_to_matrix(pq), m, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(m[..., :3, :3])), m[..., :3, :3], atol=1e-12)


def test_render_matches_reference(device, rng):
    """Label, depth and normal images of overlapping random primitives match the float64 trimesh reference."""
    meshes, poses = random_scene(rng)
    result = Renderer(meshes, device).render(poses, K_SMALL, WIDTH, HEIGHT)
    ref_depth, ref_label = raycast_reference(meshes, list(poses), K_SMALL, WIDTH, HEIGHT)
    assert result.depth.shape == (HEIGHT, WIDTH) and result.depth.dtype == np.float32
    assert result.label.shape == (HEIGHT, WIDTH) and result.label.dtype == np.int32
    assert result.normal.shape == (HEIGHT, WIDTH, 3) and result.normal.dtype == np.float32
    assert len(np.unique(ref_label[ref_label >= 0])) >= 3, "the scene should show three meshes or more"

    assert np.mean(result.label == ref_label) >= 0.995
    foreground = (ref_label >= 0) | (result.label >= 0)
    assert np.mean(result.label[foreground] == ref_label[foreground]) >= 0.98
    same = (ref_label >= 0) & (result.label == ref_label)
    np.testing.assert_allclose(result.depth[same], ref_depth[same], atol=1e-4)
    assert np.all(result.depth[result.label < 0] == 0.0)
    assert np.all(result.normal[result.label < 0] == 0.0)

    dirs, _ = pixel_rays(K_SMALL, WIDTH, HEIGHT)
    hit = result.label >= 0
    n = result.normal.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n[hit], axis=-1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", n.reshape(-1, 3), dirs)[hit.reshape(-1)] < 0.0)
    ref_n = reference_normals(meshes, poses, ref_label, K_SMALL, WIDTH, HEIGHT)
    # A pixel whose ray passes within float32 rounding of a triangle edge may pick the neighbouring face.
    agree = np.einsum("ijk,ijk->ij", n, ref_n)[same] > 0.9999
    assert np.mean(agree) >= 0.99


def test_cpu_interleaved_rows_match_one_launch(rng, monkeypatch):
    """On the CPU, rows rendered from 2 or 3 host threads (wbp.parallel) give bitwise the images of
    one launch (interleaved rows), and every pixel is written."""
    meshes, poses = random_scene(rng)
    renderer = Renderer(meshes, "cpu")
    images = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("WBP_CPU_THREADS", threads)
        depth, label, normal = renderer.allocate(WIDTH, HEIGHT)
        label.fill_(7)  # no mesh has label 7: a pixel left unwritten keeps it
        renderer.render_device(poses_to_warp(poses, "cpu"), K_SMALL, WIDTH, HEIGHT, depth, label, normal)
        images.append((depth.numpy(), label.numpy(), normal.numpy()))
    assert (images[0][1] >= 0).any() and not (images[0][1] == 7).any()
    for other in images[1:]:
        for a, b in zip(other, images[0], strict=True):
            np.testing.assert_array_equal(a, b)


def test_rotated_box_known_answer(device, rng):
    """Box hits have the analytic face normal and face-plane depth, camera-facing whatever the winding."""
    extents = np.array([0.12, 0.08, 0.10])
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = [0.01, -0.01, 0.5]
    box = trimesh.creation.box(extents=extents)
    result = Renderer([box], device).render(pose[None], K_SMALL, WIDTH, HEIGHT)
    hit = result.label == 0
    assert hit.sum() > 100

    dirs, dz = pixel_rays(K_SMALL, WIDTH, HEIGHT)
    dirs, dz = dirs[hit.reshape(-1)], dz[hit.reshape(-1)]
    n = result.normal[hit].astype(np.float64)
    # Face normals of the box in the camera frame, +-R e_i, and their plane offsets n.c + h_i.
    faces = np.concatenate([pose[:3, :3].T, -pose[:3, :3].T])
    offsets = faces @ pose[:3, 3] + np.tile(extents / 2, 2)
    match = np.argmax(n @ faces.T, axis=1)
    np.testing.assert_allclose(n, faces[match], atol=1e-5)
    along = np.einsum("ij,ij->i", faces[match], dirs)
    t = offsets[match] / along
    # A float32 hit's depth error grows as 1 / cos of the incidence angle (seed 2018: 3.6e-5 m on a face
    # seen at a grazing angle), so the bound is 10 um at normal incidence, scaled by that.
    cos = np.abs(along) / np.linalg.norm(dirs, axis=1)
    assert (np.abs(result.depth[hit] - t * dz) <= 1e-5 / np.maximum(cos, 0.05)).all()

    axis_aligned = np.eye(4)
    axis_aligned[2, 3] = 0.5
    result = Renderer([box], device).render(axis_aligned[None], K_SMALL, WIDTH, HEIGHT)
    # The front face spans |x| < 0.06 m, |y| < 0.04 m at z = 0.45 m: pixels [30, 50) x [23, 37) lie inside.
    np.testing.assert_allclose(result.depth[24:36, 31:49], 0.45, atol=1e-6)
    np.testing.assert_allclose(result.normal[24:36, 31:49], np.broadcast_to([0.0, 0.0, -1.0], (12, 18, 3)))
    assert np.all(result.label[24:36, 31:49] == 0)
    assert np.all(result.label[:, :25] == -1) and np.all(result.label[:18] == -1)
    # Inward-wound faces have normals pointing away from the camera: the renderer must flip them.
    inverted = box.copy()
    inverted.invert()
    result = Renderer([inverted], device).render(axis_aligned[None], K_SMALL, WIDTH, HEIGHT)
    np.testing.assert_allclose(result.normal[24:36, 31:49], np.broadcast_to([0.0, 0.0, -1.0], (12, 18, 3)))


def test_empty_scenes(device):
    """No meshes, or meshes outside the field of view, render no hit (depth 0, label -1, normal 0)."""
    empty = Renderer([], device).render(np.zeros((0, 4, 4)), K_SMALL, WIDTH, HEIGHT)
    assert np.all(empty.depth == 0.0) and np.all(empty.label == -1) and np.all(empty.normal == 0.0)

    box = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    aside = np.tile(np.eye(4), (2, 1, 1))
    aside[:, :3, 3] = [[1.0, 0.0, 0.5], [0.0, -1.0, 0.5]]  # Far outside the ~56 degree view.
    result = Renderer([box, box], device).render(aside, K_SMALL, WIDTH, HEIGHT)
    assert np.all(result.depth == 0.0) and np.all(result.label == -1) and np.all(result.normal == 0.0)


def test_mesh_behind_camera(device):
    """A box behind the camera is not seen, while the same box mirrored in front of it fills the image."""
    box = trimesh.creation.box(extents=[1.0, 1.0, 0.1])
    renderer = Renderer([box], device)
    pose = np.eye(4)
    pose[2, 3] = -0.5
    behind = renderer.render(pose[None], K_SMALL, WIDTH, HEIGHT)
    assert np.all(behind.label == -1) and np.all(behind.depth == 0.0)
    pose[2, 3] = 0.5
    front = renderer.render(pose[None], K_SMALL, WIDTH, HEIGHT)
    assert np.all(front.label == 0)
    np.testing.assert_allclose(front.depth, 0.45, atol=1e-6)


def test_device_poses_and_shared_meshes(device, rng):
    """Device poses, render_device, shared wp.Mesh objects and the unculled kernel give identical images."""
    meshes, poses = random_scene(rng)
    renderer = Renderer(meshes, device)
    expected = renderer.render(poses, K_SMALL, WIDTH, HEIGHT)
    assert np.any(expected.label >= 0)

    from_device = renderer.render(poses_to_warp(poses, device), K_SMALL, WIDTH, HEIGHT)
    depth, label, normal = renderer.allocate(WIDTH, HEIGHT)
    renderer.render_device(poses_to_warp(poses, device), K_SMALL, WIDTH, HEIGHT, depth, label, normal)
    shared = Renderer(renderer.warp_meshes, device, cull=False)
    assert [m.id for m in shared.warp_meshes] == [m.id for m in renderer.warp_meshes]
    unculled = shared.render(poses, K_SMALL, WIDTH, HEIGHT)
    for other in (from_device, unculled):
        np.testing.assert_array_equal(other.label, expected.label)
        np.testing.assert_array_equal(other.depth, expected.depth)
        np.testing.assert_array_equal(other.normal, expected.normal)
    np.testing.assert_array_equal(label.numpy(), expected.label)
    np.testing.assert_array_equal(depth.numpy(), expected.depth)
    np.testing.assert_array_equal(normal.numpy(), expected.normal)


def random_spheres(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ball centres and radii of every kind: in view, at and beyond the image edges, around the
    camera, straddling its plane, beside and behind it."""
    centres = np.column_stack(
        [rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n), rng.uniform(-0.3, 1.0, n)]
    )
    radii = rng.uniform(0.005, 0.25, n)
    centres[:4] = [[0.0, 0.0, 0.05], [0.3, 0.0, -0.05], [0.0, 0.0, -0.5], [0.02, -0.01, 0.0]]
    radii[:4] = [0.1, 0.1, 0.2, 0.05]
    small = slice(4, 4 + n // 5)  # and small ones well inside the view
    z = rng.uniform(0.4, 1.0, n // 5)
    centres[small] = np.column_stack(
        [rng.uniform(-0.25, 0.25, n // 5) * z, rng.uniform(-0.2, 0.2, n // 5) * z, z]
    )
    radii[small] = rng.uniform(0.005, 0.05, n // 5)
    return centres, radii


def test_sphere_rects_bound_every_ray_that_meets_the_sphere(device, rng):
    """sphere_rects: every pixel whose ray meets the ball (float64 reference: the ray from the camera
    through the pixel centre crosses the sphere at some t >= 0) lies in the ball's rectangle; for balls
    whose image lies inside the frame, the rectangle is at most 3 px wider per side than those pixels (a
    pixel of sampling, one of rounding, one of margin)."""
    from wbp.kernels.render import SPHERE_PAD, sphere_rects

    width, height = 96, 72
    K = np.array([[90.0, 0.0, 47.0], [0.0, 88.0, 37.5], [0.0, 0.0, 1.0]])
    centres, radii = random_spheres(rng, 300)
    poses = np.tile(np.eye(4), (len(radii), 1, 1))
    rects = wp.zeros(len(radii), dtype=wp.vec4i, device=device)
    wp.launch(
        sphere_rects,
        dim=len(radii),
        inputs=[
            poses_to_warp(poses, device),
            wp.array(centres.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(radii.astype(np.float32), dtype=float, device=device),
            K[0, 0],
            K[1, 1],
            K[0, 2],
            K[1, 2],
            width,
            height,
        ],
        outputs=[rects],
        device=device,
    )
    rects = rects.numpy()
    d = pixel_rays(K, width, height)[0].reshape(height, width, 3)  # unit rays through the pixel centres
    rows, cols = np.mgrid[0:height, 0:width]
    tight = 0
    for c, r, (c0, r0, c1, r1) in zip(centres, radii + SPHERE_PAD, rects, strict=True):
        tc = d @ c
        off = c[None, None, :] - tc[..., None] * d
        gap = r * r - np.einsum("hwk,hwk->hw", off, off)
        hit = (gap >= 0.0) & (tc + np.sqrt(np.maximum(gap, 0.0)) >= 0.0)  # the far crossing is ahead
        inside = (cols >= c0) & (cols <= c1) & (rows >= r0) & (rows <= r1)
        assert not np.any(hit & ~inside), (c, r, (c0, r0, c1, r1))
        if c[2] > 1.5 * r and 0 < c0 and c1 < width - 1 and 0 < r0 and r1 < height - 1:
            hr, hc = np.nonzero(hit)  # the silhouette lies wholly in the image: the rectangle is tight
            if hit.any():
                assert hc.min() - 3 <= c0 and c1 <= hc.max() + 3 and hr.min() - 3 <= r0 and r1 <= hr.max() + 3
            else:  # a ball so small that it falls between pixel centres
                assert c1 - c0 <= 6 and r1 - r0 <= 6
            tight += 1
    assert tight > 50  # the tightness bound was checked on enough balls


def test_culling_keeps_edge_and_straddling_meshes(device, rng):
    """Culled and unculled renders are the same image for meshes across the image edges, around the camera
    and straddling its plane."""
    centres, _ = random_spheres(rng, 12)
    meshes = [trimesh.creation.icosphere(subdivisions=2, radius=0.08) for _ in centres]
    poses = np.tile(np.eye(4), (len(centres), 1, 1))
    poses[:, :3, :3] = [random_rotation(rng) for _ in centres]
    poses[:, :3, 3] = centres
    culled = Renderer(meshes, device).render(poses, K_SMALL, WIDTH, HEIGHT)
    unculled = Renderer(meshes, device, cull=False).render(poses, K_SMALL, WIDTH, HEIGHT)
    assert np.any(culled.label >= 0)
    np.testing.assert_array_equal(culled.label, unculled.label)
    np.testing.assert_array_equal(culled.depth, unculled.depth)


def test_render_result_is_a_copy(device):
    """A returned image stays as it was when the renderer renders again (no view of a reused buffer)."""
    box = trimesh.creation.box(extents=[1.0, 1.0, 0.1])
    renderer = Renderer([box], device)
    pose = np.eye(4)
    pose[2, 3] = 0.5
    first = renderer.render(pose[None], K_SMALL, WIDTH, HEIGHT)
    pose[2, 3] = 0.8
    second = renderer.render(pose[None], K_SMALL, WIDTH, HEIGHT)
    np.testing.assert_allclose(first.depth, 0.45, atol=1e-6)
    np.testing.assert_allclose(second.depth, 0.75, atol=1e-6)


def test_bad_inputs_raise(device):
    """Poses or buffers of the wrong shape or dtype raise ValueError naming the argument."""
    box = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    renderer = Renderer([box, box], device)
    with pytest.raises(ValueError, match="poses"):
        renderer.render(np.tile(np.eye(4), (3, 1, 1)), K_SMALL, WIDTH, HEIGHT)
    depth, label, normal = renderer.allocate(WIDTH, HEIGHT)
    poses = poses_to_warp(np.tile(np.eye(4), (2, 1, 1)), device)
    with pytest.raises(ValueError, match="depth_out"):
        renderer.render_device(poses, K_SMALL, WIDTH + 1, HEIGHT, depth, label, normal)
    with pytest.raises(ValueError, match="poses"):
        wrong = wp.zeros(2, dtype=wp.vec3, device=device)
        renderer.render_device(wrong, K_SMALL, WIDTH, HEIGHT, depth, label, normal)
