"""Ray-cast RGB-D rendering of posed triangle meshes: depth, mesh label and camera-facing normals.

``Renderer`` holds one ``wp.Mesh`` (BVH) per mesh and renders all pixels in one launch (on the CPU, rows
split over host threads: ``wbp.parallel``); every pixel's ray is tested against every mesh whose bounding
sphere it meets, and the nearest hit wins. ``render`` takes NumPy
poses and returns NumPy images; ``render_device`` reads device poses and writes preallocated device images,
with no host copy, for callers that render every iteration.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import trimesh
import warp as wp

from wbp.kernels.render import make_render_kernel, sphere_rects

from .geometry import bounding_sphere, matrix_to_pq, pixel_intrinsics
from .parallel import cpu_ranges, run_parallel


@dataclasses.dataclass
class RenderResult:
    """One rendered RGB-D view (host arrays)."""

    depth: np.ndarray
    """Depth, shape (H, W), float32, metres: camera-frame z of the nearest hit; 0 where no mesh is hit."""
    label: np.ndarray
    """Index of the mesh hit, shape (H, W), int32; -1 where no mesh is hit."""
    normal: np.ndarray
    """Camera-frame unit normal of the face hit, flipped to face the camera, shape (H, W, 3), float32; 0 where
    no mesh is hit."""


def build_warp_mesh(mesh: trimesh.Trimesh, device: str | wp.context.Device) -> wp.Mesh:
    """A ``wp.Mesh`` (float32 points, int32 triangle indices, BVH built) of a triangle mesh.

    Warp frees the mesh, and invalidates its ``id``, when the returned object is garbage collected: keep a
    reference for as long as any kernel uses the id.

    Args:
        mesh: A triangle mesh with at least one face, in its own frame [m].
        device: Device that holds the mesh.

    Returns:
        The Warp mesh; it keeps its ``points`` and ``indices`` arrays alive.
    """
    faces = np.asarray(mesh.faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"a mesh to render needs at least one triangle, got faces of shape {faces.shape}")
    points = wp.array(np.asarray(mesh.vertices, dtype=np.float32), dtype=wp.vec3, device=device)
    indices = wp.array(faces.astype(np.int32).reshape(-1), dtype=wp.int32, device=device)
    return wp.Mesh(points=points, indices=indices)


def poses_to_warp(poses: np.ndarray, device: str | wp.context.Device) -> wp.array:
    """Upload camera-from-mesh 4x4 poses as an array of ``wp.transform``.

    Args:
        poses: Rigid transforms, shape (n, 4, 4).
        device: Target device.

    Returns:
        A ``wp.array`` of shape (n,), dtype ``wp.transform`` (float32).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (n, 4, 4), got {poses.shape}")
    if len(poses) == 0:
        return wp.empty(0, dtype=wp.transform, device=device)
    return wp.array(matrix_to_pq(poses).astype(np.float32), dtype=wp.transform, device=device)


class Renderer:
    """Ray-casting renderer of a fixed list of meshes, each placed by its own pose at render time.

    Args:
        meshes: The meshes, each in its own frame [m]: ``trimesh.Trimesh`` objects (uploaded here) or
            ``wp.Mesh`` objects already on ``device`` (shared, not copied; e.g. the solver's part meshes).
            Label ``k`` in the output is ``meshes[k]``.
        device: Device to render on (``"cpu"``, ``"cuda:0"``).
        cull: Skip a mesh's BVH query for pixels whose ray misses the mesh's bounding sphere (same images,
            faster with many meshes).
    """

    def __init__(
        self,
        meshes: Sequence[trimesh.Trimesh | wp.Mesh],
        device: str | wp.context.Device = "cpu",
        cull: bool = True,
    ) -> None:
        self.device = wp.get_device(device)
        self.warp_meshes: list[wp.Mesh] = []
        """The Warp meshes, referenced for the renderer's lifetime so that their ids stay valid."""
        centres, radii = [], []
        for k, mesh in enumerate(meshes):
            if isinstance(mesh, wp.Mesh):
                if mesh.device != self.device:
                    raise ValueError(f"mesh {k} is on {mesh.device}, the renderer on {self.device}")
                vertices = mesh.points.numpy()
                wmesh = mesh
            else:
                vertices = np.asarray(mesh.vertices)
                wmesh = build_warp_mesh(mesh, self.device)
            centre, radius = bounding_sphere(vertices)
            self.warp_meshes.append(wmesh)
            centres.append(centre)
            radii.append(radius)
        n = len(self.warp_meshes)
        self.mesh_ids = wp.array([m.id for m in self.warp_meshes], dtype=wp.uint64, device=self.device)
        """Ids of the Warp meshes, shape (n_meshes,)."""
        self.sphere_centres = wp.array(
            np.asarray(centres, dtype=np.float32).reshape(n, 3), dtype=wp.vec3, device=self.device
        )
        """Bounding-sphere centres in each mesh's frame, shape (n_meshes,)."""
        self.sphere_radii = wp.array(np.asarray(radii, dtype=np.float32), dtype=float, device=self.device)
        """Bounding-sphere radii [m], shape (n_meshes,)."""
        self._kernel = make_render_kernel(bool(cull))
        self.cull = bool(cull)
        self._rects = wp.zeros(n, dtype=wp.vec4i, device=self.device)  # sphere_rects' output, per render
        # render()'s device images, kept for the last image size only (callers may render many crop sizes).
        self._buffers: tuple[wp.array, wp.array, wp.array] | None = None

    @property
    def n_meshes(self) -> int:
        """Number of meshes."""
        return len(self.warp_meshes)

    def allocate(self, width: int, height: int) -> tuple[wp.array, wp.array, wp.array]:
        """New device images for ``render_device``: depth float32, label int32, normal vec3, each (H, W)."""
        shape = (int(height), int(width))
        return (
            wp.zeros(shape, dtype=float, device=self.device),
            wp.zeros(shape, dtype=wp.int32, device=self.device),
            wp.zeros(shape, dtype=wp.vec3, device=self.device),
        )

    def render_device(
        self,
        poses: wp.array,
        K: np.ndarray,
        width: int,
        height: int,
        depth_out: wp.array,
        label_out: wp.array,
        normal_out: wp.array,
    ) -> None:
        """Render into preallocated device images, with no host copy or allocation (CUDA-graph capturable).

        One render at a time per renderer: the spheres' pixel rectangles live in the renderer (a buffer
        allocated once), so threads that render at once each want their own ``Renderer`` (they may share the
        ``wp.Mesh`` objects).

        Args:
            poses: Camera-from-mesh poses, ``wp.array`` of ``wp.transform``, shape (n_meshes,), on the device.
            K: Pinhole intrinsics (3, 3) (OpenCV; skew ignored).
            width: Image width W [px].
            height: Image height H [px].
            depth_out: Depth [m], ``wp.array2d`` float32 (H, W); 0 = no hit.
            label_out: Mesh index, ``wp.array2d`` int32 (H, W); -1 = no hit.
            normal_out: Camera-facing unit normal, ``wp.array2d`` vec3 (H, W); 0 = no hit.
        """
        if poses.dtype != wp.transform or poses.shape != (self.n_meshes,):
            raise ValueError(
                f"poses must be a wp.array of wp.transform of shape ({self.n_meshes},), "
                f"got dtype {poses.dtype} shape {poses.shape}"
            )
        if poses.device != self.device:
            raise ValueError(f"poses are on {poses.device}, the renderer on {self.device}")
        shape = (int(height), int(width))
        for name, arr, dtype in (
            ("depth_out", depth_out, wp.float32),
            ("label_out", label_out, wp.int32),
            ("normal_out", normal_out, wp.vec3),
        ):
            if arr.shape != shape or arr.dtype != dtype or arr.device != self.device:
                raise ValueError(
                    f"{name} must be ({shape[0]}, {shape[1]}) {dtype.__name__} on {self.device}, "
                    f"got {arr.shape} {arr.dtype.__name__} on {arr.device}"
                )
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        intrinsics = list(pixel_intrinsics(K))
        spheres = [poses, self.sphere_centres, self.sphere_radii]
        if self.cull and self.n_meshes:
            wp.launch(
                sphere_rects,
                dim=self.n_meshes,
                inputs=[*spheres, *intrinsics, shape[1], shape[0]],
                outputs=[self._rects],
                device=self.device,
            )
        inputs = [self.mesh_ids, *spheres, self._rects, *intrinsics]

        # On the CPU, thread k of T renders rows k, k + T, ... (interleaved: the objects' rows, which hold the
        # work, are shared alike), T being as many as wbp.parallel would slice the rows into; on CUDA T = 1.
        n_threads = len(cpu_ranges(self.device, shape[0], None, self._kernel))

        def launch(k: int) -> None:
            wp.launch(
                self._kernel,
                dim=((shape[0] - k + n_threads - 1) // n_threads, shape[1]),
                inputs=[*inputs, k, n_threads],
                outputs=[depth_out, label_out, normal_out],
                device=self.device,
            )

        run_parallel(launch, [(k,) for k in range(n_threads)])

    def render(self, poses: np.ndarray | wp.array, K: np.ndarray, width: int, height: int) -> RenderResult:
        """Render depth, label and normal images of the meshes at the given poses.

        Args:
            poses: Camera-from-mesh poses: NumPy (n_meshes, 4, 4) rigid transforms, or a ``wp.array`` of
                ``wp.transform`` (n_meshes,) on the renderer's device.
            K: Pinhole intrinsics (3, 3) (OpenCV; skew ignored).
            width: Image width W [px].
            height: Image height H [px].

        Returns:
            The images as host arrays (copies, not views of the renderer's buffers).
        """
        if not isinstance(poses, wp.array):
            poses = np.asarray(poses, dtype=np.float64)
            if poses.shape != (self.n_meshes, 4, 4):
                raise ValueError(f"poses must have shape ({self.n_meshes}, 4, 4), got {poses.shape}")
            poses = poses_to_warp(poses, self.device)
        if self._buffers is None or self._buffers[0].shape != (int(height), int(width)):
            self._buffers = self.allocate(width, height)
        depth, label, normal = self._buffers
        self.render_device(poses, K, width, height, depth, label, normal)
        return RenderResult(
            depth=self._to_host(depth), label=self._to_host(label), normal=self._to_host(normal)
        )

    def _to_host(self, arr: wp.array) -> np.ndarray:
        # On the CPU, .numpy() is a view of the buffer that the next render overwrites; on CUDA it is a copy.
        host = arr.numpy()
        return host.copy() if self.device.is_cpu else host
