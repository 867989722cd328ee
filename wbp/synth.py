"""Synthetic RGB-D scenes of the hand tools lying on a table, with exact ground truth and simulated heatmaps.

A scene is built in the world frame (table top at z = 0, z up) and rendered with ``wbp.render.Renderer``:

- Layout. Each tool rests flat on the table: its root frame's z axis up (or, with ``flip_probability``, turned
  180 degrees about its long x axis), a random yaw, random joint values within the limits, and then lowered
  until its lowest vertex touches z = 0. With ``clutter="none"`` the tools lie apart within a disk around
  the look-at point: their XY bounding circles do not overlap, nor do the convex hulls of their images, and
  every tool lies wholly inside the image. With ``clutter="high"`` tools and distractor boxes and cylinders
  are dropped around the look-at point in random order onto a height map of what is already there: each
  body falls straight down until it touches the table or the highest thing beneath it (no tilting, a 4 mm
  height-map grid), and is placed elsewhere unless its centre of mass lies over what it touches; so
  bodies stack and occlude each other without interpenetrating. Every tool is wholly inside the image;
  when a layout fails the camera is moved back (and the disk widened) and the layout redrawn.
- Camera. A pinhole camera (fx = fy = 525 px at 640 x 480) 0.6 - 1.2 m from a look-at point near the table
  centre, looking down at 30 - 70 degrees below the horizontal, at a random azimuth.
- RGB. Lambertian shading of the renderer's normals under a random directional light (direction and
  intensity) plus ambient light, Blinn-Phong highlights on metal, albedo from ``TOOL_COLORS`` (metal parts
  grey) modulated by value noise in each part's own frame (so texture moves with the part), a wood-grain
  or checker table, and Gaussian sensor noise. No cast shadows.
- Depth. ``wbp.synth_sensor.simulate_depth``: a structured-light sensor (see its docstring).
- Heatmaps. ``wbp.synth_sensor.simulate_heatmaps``: a stand-in for the segmentation network (see its
  docstring).

``generate_scene`` returns a ``SynthResult``: the ``Scene`` (what ``wbp localize`` reads) plus ground truth
that a scene folder does not hold (label image, visible masks and fractions, clean depth). Every random
draw comes from the seed; layout, RGB, depth and heatmaps draw from separate streams, so changing the
heatmap quality changes nothing else.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import shutil
from pathlib import Path

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from .assets import TOOLS, tool_urdf
from .geometry import pixel_intrinsics
from .io import load_object, quantize_heatmap, write_scene
from .model import ObjectModel, axis_angle_matrix
from .render import Renderer
from .synth_sensor import shade_rgb, similar_parts, simulate_depth, simulate_heatmaps
from .types import Frame, Scene, SceneError, SceneObject

CLUTTER_LEVELS = ("none", "high")
"""Accepted values of ``SynthConfig.clutter``."""

MAX_IMAGE_SIDE = 4096
"""Largest image width or height [px] ``SynthConfig`` takes: a frame holds several float buffers per pixel,
and a size past this is more likely a typo than a camera (20000 x 15000 failed deep in Warp's allocator)."""


class LayoutError(ValueError):
    """The tools of a scene could not be laid out in its view (too many for the image size)."""


_HIDDEN = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.0e3], [0, 0, 0, 1.0]])
"""Camera-from-mesh pose that puts a mesh far behind the camera, so that no ray reaches it."""


@dataclasses.dataclass
class SynthConfig:
    """Every number of the synthetic-scene generator."""

    # Camera.
    width: int = 640
    """Image width W [px]."""
    height: int = 480
    """Image height H [px]."""
    focal: float = 525.0
    """Focal length fx = fy [px] of a 640 px wide image, scaled by width / 640; cx, cy at the image centre."""
    distance: tuple[float, float] = (0.6, 1.2)
    """Range [m] of the distance from the camera to the look-at point on the table."""
    elevation: tuple[float, float] = (30.0, 70.0)
    """Range [deg] of the viewing direction's angle below the horizontal."""
    look_at_offset: float = 0.05
    """Largest offset [m] of the look-at point from the table centre along world x and y."""

    # Objects.
    n_tools: int = 6
    """Tools per scene, drawn without replacement from ``wbp.assets.TOOLS`` (at most 8)."""
    tools: tuple[str, ...] | None = None
    """The tools to place, overriding n_tools; None draws them at random."""
    clutter: str = "none"
    """Clutter level: "none" (tools lie apart, unoccluded) or "high" (tools pile up among distractors)."""
    flip_probability: float = 0.25
    """Probability that a tool lies turned over (180 degrees about its long x axis)."""
    gap: float = 0.01
    """Clearance [m] between the XY bounding circles of two tools (clutter "none")."""
    layout_radius: float = 0.4
    """Radius [m] around the look-at point that eight tools are spread over (clutter "none"); it scales
    with the square root of the number of tools."""
    pile_spread: float = 0.1
    """Standard deviation [m] of the body positions around the look-at point (clutter "high")."""
    n_distractors: tuple[int, int] = (3, 6)
    """Range (inclusive) of the number of distractor boxes and cylinders (clutter "high")."""

    # Heatmaps.
    quality: float = 0.5
    """Heatmap quality in [0, 1]: 1 = the visible mask slightly blurred, 0.5 = moderate noise, 0 = worst."""

    # Depth sensor (a structured-light camera).
    depth_noise: float = 1.5e-3
    """k [1/m]: standard deviation of the axial depth noise is k * z^2 (1.5 mm at 1 m)."""
    sensor_focal: float = 525.0
    """Focal length [px] of the sensor's disparity image (independent of the rendered width)."""
    baseline: float = 0.075
    """Projector-camera baseline b [m]: disparity = sensor_focal * b / z."""
    subpixel: int = 8
    """Disparity steps per pixel: disparity is rounded to 1 / subpixel px."""
    edge_jump: float = 0.02
    """Depth jump [m] between neighbouring pixels that marks a depth discontinuity."""
    edge_drop: float = 0.5
    """Probability that a pixel within one pixel of a discontinuity reads as missing."""
    grazing_cos: float = 0.2
    """|cos| of the angle between the surface normal and the ray below which depth is missing."""
    dropout: float = 0.002
    """Probability of a missing pixel anywhere (isolated dropouts; small missing blobs come on top)."""
    depth_range: tuple[float, float] = (0.35, 3.5)
    """Range [m] of the depths the sensor reports; others read as missing."""
    depth_scale: float = 0.001
    """Metres per unit of depth.png; depth is quantised to it."""

    # RGB.
    rgb_noise: float = 2.5
    """Standard deviation of the Gaussian sensor noise, in 8-bit levels."""
    table_size: float = 2.5
    """Side [m] of the square table (a thin box whose top face is the plane z = 0)."""

    seed: int = 0
    """Seed of the scene (``generate_scene``'s seed argument overrides it)."""

    def __post_init__(self) -> None:
        if self.clutter not in CLUTTER_LEVELS:
            raise ValueError(f"clutter must be one of {CLUTTER_LEVELS}, got {self.clutter!r}")
        if not 0.0 <= self.quality <= 1.0:
            raise ValueError(f"quality must lie in [0, 1], got {self.quality}")
        if self.tools is None and not 1 <= self.n_tools <= len(TOOLS):
            raise ValueError(f"n_tools must lie in [1, {len(TOOLS)}], got {self.n_tools}")
        if self.tools is not None:
            unknown = [t for t in self.tools if t not in TOOLS]
            if unknown or len(set(self.tools)) != len(self.tools) or not self.tools:
                raise ValueError(f"tools must be distinct names from {TOOLS}, got {self.tools}")
        for name in ("width", "height", "n_tools", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"image size must be at least 8 x 8, got {self.width} x {self.height}")
        if max(self.width, self.height) > MAX_IMAGE_SIDE:
            raise ValueError(
                f"image size must be at most {MAX_IMAGE_SIDE} px a side, got {self.width} x {self.height}"
            )
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        for name in ("distance", "elevation", "n_distractors", "depth_range"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be a range (low, high) with 0 <= low <= high, got {(lo, hi)}")

    @property
    def K(self) -> np.ndarray:
        """Pinhole intrinsics (3, 3), OpenCV's: fx = fy = focal * width / 640, principal point at the image
        centre ((W - 1) / 2, (H - 1) / 2)."""
        f = self.focal * self.width / 640.0
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


@dataclasses.dataclass
class SynthResult:
    """A synthetic scene and the ground truth a scene folder does not hold."""

    scene: Scene
    """The scene: frame (rgb, depth, K, heatmaps), objects and gt (camera-from-part poses)."""
    label: np.ndarray
    """Instance label image (H, W), int32: index into ``legend`` of the surface seen; -1 where none is."""
    legend: list[str | tuple[str, str]]
    """Meaning of each label: ``(object, part)``, ``"table"`` or ``"distractor"``."""
    visible_masks: dict[str, dict[str, np.ndarray]]
    """Visible pixels of each part, (H, W) bool, by object and part name."""
    visible_fraction: dict[str, dict[str, float]]
    """Visible pixels / pixels of the part rendered alone (within the image); 0 for a part out of view."""
    depth_clean: np.ndarray
    """Noise-free rendered depth (H, W), float32 [m], 0 where nothing is hit."""
    camera_from_world: np.ndarray
    """Camera-from-world transform (4, 4); the world's z = 0 plane is the table top."""
    joint_values: dict[str, dict[str, float]]
    """Joint value [rad or m] by object and joint name."""
    meshes: list[trimesh.Trimesh]
    """Every rendered mesh in its own frame, in label order (``legend``)."""
    mesh_poses: np.ndarray
    """Camera-from-mesh pose of each mesh, (n_meshes, 4, 4)."""
    seed: int
    """Seed the scene was generated from."""

    def metadata(self) -> dict:
        """JSON-ready summary: seed, camera, legend, joint values and visible fractions."""
        return {
            "seed": int(self.seed),
            "camera_from_world": self.camera_from_world.tolist(),
            "legend": [list(x) if isinstance(x, tuple) else x for x in self.legend],
            "joint_values": self.joint_values,
            "visible_fraction": self.visible_fraction,
        }


# ---------------------------------------------------------------------------------------------------------
# Layout
# ---------------------------------------------------------------------------------------------------------


@functools.cache
def tool_model(name: str) -> ObjectModel:
    """The object model of a tool from ``wbp.assets`` (loaded once per process)."""
    return load_object(tool_urdf(name))


def _rot_z(angle: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), angle)
    return m


def _rot_x(angle: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), angle)
    return m


def _translation(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


@dataclasses.dataclass
class _Body:
    """A rigid arrangement of meshes (a posed tool, or a distractor) seated at the origin of the table."""

    meshes: list[trimesh.Trimesh]
    local: list[np.ndarray]
    """World-oriented pose of each mesh with the body's lowest point at z = 0 and its XY box centred at 0."""
    vertices: np.ndarray
    """Every vertex in that frame, (n, 3)."""
    radius: float
    """Radius [m] of the XY bounding circle around the origin."""
    offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    """World translation chosen by the layout."""

    @classmethod
    def seat(cls, meshes: list[trimesh.Trimesh], poses: list[np.ndarray]) -> _Body:
        """Seat meshes posed by ``poses`` (rotation part used as is) on z = 0, centred in XY."""
        v = np.concatenate(
            [np.asarray(m.vertices) @ p[:3, :3].T + p[:3, 3] for m, p in zip(meshes, poses, strict=True)]
        )
        lo, hi = v.min(axis=0), v.max(axis=0)
        shift = _translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        local = [shift @ p for p in poses]
        v = v + shift[:3, 3]
        return cls(meshes, local, v, float(np.linalg.norm(v[:, :2], axis=1).max()))

    def world(self) -> list[np.ndarray]:
        """World-from-mesh pose of each mesh at the chosen offset."""
        t = _translation(self.offset)
        return [t @ p for p in self.local]


def _tool_body(model: ObjectModel, rng: np.random.Generator, flip_probability: float) -> tuple[_Body, dict]:
    """A tool at random joint values, yaw and side, seated on the table; returns it and its joint values."""
    q = model.random_joint_values(rng)
    base = _rot_z(rng.uniform(0.0, 2.0 * math.pi))
    if rng.random() < flip_probability:
        base = base @ _rot_x(math.pi)
    poses = model.part_poses(base, q)
    return _Body.seat([p.mesh for p in model.parts], [poses[p.name] for p in model.parts]), q


def _distractor_body(rng: np.random.Generator) -> _Body:
    """A box or a cylinder (standing or lying) of random size and yaw."""
    if rng.random() < 0.5:
        mesh = trimesh.creation.box(
            extents=[rng.uniform(0.04, 0.12), rng.uniform(0.03, 0.09), rng.uniform(0.02, 0.07)]
        )
        pose = np.eye(4)
    else:
        mesh = trimesh.creation.cylinder(
            radius=rng.uniform(0.015, 0.04), height=rng.uniform(0.04, 0.10), sections=32
        )
        pose = _rot_x(math.pi / 2) if rng.random() < 0.5 else np.eye(4)
    return _Body.seat([mesh], [_rot_z(rng.uniform(0.0, 2.0 * math.pi)) @ pose])


def _look_at_camera(rng: np.random.Generator, cfg: SynthConfig, min_distance: float) -> np.ndarray:
    """World-from-camera pose (OpenCV axes) looking at a point near the table centre."""
    elevation = math.radians(rng.uniform(*cfg.elevation))
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    distance = rng.uniform(min(min_distance, cfg.distance[1]), cfg.distance[1])
    o = cfg.look_at_offset
    target = np.array([rng.uniform(-o, o), rng.uniform(-o, o), 0.0])
    back = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    forward = -back
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, down, forward])
    pose[:3, 3] = target + distance * back
    return pose


def _project(points: np.ndarray, camera_from_world: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Pixel-area coordinates (n, 2) of world points (``wbp.geometry``: pixel (u, v) covers [u, u + 1) x
    [v, v + 1)); None when one lies behind (or nearly at) the camera."""
    p = points @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    if np.any(p[:, 2] < 0.05):
        return None
    fx, fy, cx, cy = pixel_intrinsics(K)
    return np.column_stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy])


def _inside(uv: np.ndarray | None, cfg: SynthConfig, margin: float) -> bool:
    return (
        uv is not None
        and uv[:, 0].min() >= margin
        and uv[:, 1].min() >= margin
        and uv[:, 0].max() <= cfg.width - margin
        and uv[:, 1].max() <= cfg.height - margin
    )


def _unit_circle(rng: np.random.Generator) -> tuple[float, float]:
    angle = rng.uniform(0.0, 2.0 * math.pi)
    return math.cos(angle), math.sin(angle)


def _look_at_point(world_from_camera: np.ndarray) -> np.ndarray:
    """World XY where the camera's optical axis meets the table plane."""
    eye, forward = world_from_camera[:3, 3], world_from_camera[:3, 2]
    return eye[:2] + forward[:2] * (-eye[2] / forward[2])


def _layout_apart(
    rng: np.random.Generator,
    cfg: SynthConfig,
    bodies: list[_Body],
    world_from_camera: np.ndarray,
    grow: float,
) -> bool:
    """Place bodies on the table apart from each other (XY circles and image hulls disjoint), all in view,
    within a disk around the look-at point (its radius times ``grow``)."""
    K = cfg.K
    camera_from_world = np.linalg.inv(world_from_camera)
    margin = 0.01 * cfg.width
    hulls: list[np.ndarray] = []
    centre = _look_at_point(world_from_camera)
    radius = grow * cfg.layout_radius * math.sqrt(len(bodies) / len(TOOLS))
    placed: list[_Body] = []
    # Largest first: they are the hardest to fit.
    for body in sorted(bodies, key=lambda b: -b.radius):
        for _ in range(200):
            xy = centre + radius * math.sqrt(rng.random()) * np.array(_unit_circle(rng))
            if any(np.linalg.norm(xy - b.offset[:2]) < body.radius + b.radius + cfg.gap for b in placed):
                continue
            uv = _project(body.vertices + [xy[0], xy[1], 0.0], camera_from_world, K)
            if not _inside(uv, cfg, margin):
                continue
            hull = cv2.convexHull(uv.astype(np.float32))
            if any(cv2.intersectConvexConvex(hull, h)[0] > 0.0 for h in hulls):
                continue
            body.offset = np.array([xy[0], xy[1], 0.0])
            hulls.append(hull)
            placed.append(body)
            break
        else:
            return False
    return True


_CELL = 0.004
"""Cell size [m] of the height map used to stack bodies (clutter "high")."""


def _height_maps(body: _Body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top and bottom surface heights of a body over an XY grid of _CELL cells (bottom = inf off the body).

    Returns (top, bottom, origin): maps of shape (ny, nx) and the cell index of the body's XY origin.
    """
    tris = []
    for mesh, pose in zip(body.meshes, body.local, strict=True):
        v = np.asarray(mesh.vertices) @ pose[:3, :3].T + pose[:3, 3]
        tris.append(v[np.asarray(mesh.faces)])
    tris = np.concatenate(tris)
    lo = np.floor(tris[..., :2].reshape(-1, 2).min(axis=0) / _CELL).astype(int) - 1
    hi = np.ceil(tris[..., :2].reshape(-1, 2).max(axis=0) / _CELL).astype(int) + 1
    nx, ny = hi - lo + 1
    top = np.zeros((ny, nx), np.float32)
    bottom = np.full((ny, nx), np.inf, np.float32)
    shift = 4  # sub-cell precision bits of cv2's fixed-point polygon coordinates
    pix = np.rint((tris[..., :2] / _CELL - lo - 0.5) * (1 << shift)).astype(np.int32)
    z_hi, z_lo = tris[..., 2].max(axis=1), tris[..., 2].min(axis=1)
    # Painter's order: later (higher top, lower bottom) triangles overwrite, leaving the max / min per cell.
    for k in np.argsort(z_hi):
        cv2.fillConvexPoly(top, pix[k], float(z_hi[k]), lineType=cv2.LINE_8, shift=shift)
    for k in np.argsort(-z_lo):
        cv2.fillConvexPoly(bottom, pix[k], float(z_lo[k]), lineType=cv2.LINE_8, shift=shift)
    return top, bottom, -lo


def _stable(
    top: np.ndarray, bottom: np.ndarray, footprint: np.ndarray, under: np.ndarray, lift: float
) -> bool:
    """Whether a body lowered by ``lift`` onto ``under`` would stay put rather than topple.

    Stable when its centre of mass (the centroid of its footprint weighted by its thickness) lies inside the
    convex hull of the cells where it touches, or nearly touches (within 1 cm), what is beneath it.
    """
    ys, xs = np.nonzero(footprint & (bottom + lift - under <= 0.01))
    if len(xs) < 3:
        return False
    hull = cv2.convexHull(np.column_stack([xs, ys]).astype(np.int32))
    fy, fx = np.nonzero(footprint)
    w = (top - bottom)[footprint].astype(np.float64) + 1e-6
    com = (float(np.sum(fx * w) / np.sum(w)), float(np.sum(fy * w) / np.sum(w)))
    return cv2.pointPolygonTest(hull, com, False) >= 0


def _layout_pile(
    rng: np.random.Generator,
    cfg: SynthConfig,
    bodies: list[_Body],
    must_see: list[bool],
    world_from_camera: np.ndarray,
) -> bool:
    """Drop bodies in random order around the look-at point onto what lies beneath them (clutter "high")."""
    K = cfg.K
    camera_from_world = np.linalg.inv(world_from_camera)
    centre = _look_at_point(world_from_camera)
    # Height of what lies on the table; cell (j, i) spans centre + [i - half, i - half + 1] x [j - half, ...]
    # cells, and a body's map cell (b, a) at offset centre + c cells spans [c + a - origin, ...] cells.
    half = int(math.ceil(1.0 / _CELL))
    ground = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    maps = [_height_maps(b) for b in bodies]
    for k in rng.permutation(len(bodies)):
        body, (top, bottom, origin) = bodies[k], maps[k]
        footprint = np.isfinite(bottom)
        for _ in range(100):
            cell = np.rint(rng.normal(0.0, cfg.pile_spread, size=2) / _CELL).astype(int)
            i0, j0 = cell + half - origin
            if i0 < 0 or j0 < 0 or i0 + top.shape[1] > ground.shape[1] or j0 + top.shape[0] > ground.shape[0]:
                continue
            under = ground[j0 : j0 + top.shape[0], i0 : i0 + top.shape[1]]
            lift = max(0.0, float(np.max(under[footprint] - bottom[footprint])))
            if lift > 0.0 and not _stable(top, bottom, footprint, under, lift):
                continue
            offset = np.array([centre[0] + cell[0] * _CELL, centre[1] + cell[1] * _CELL, lift])
            uv = _project(body.vertices + offset, camera_from_world, K)
            if must_see[k] and not _inside(uv, cfg, 0.0):
                continue
            if not must_see[k] and (uv is None or not _inside(uv.mean(axis=0, keepdims=True), cfg, 0.0)):
                continue
            body.offset = offset
            under[footprint] = np.maximum(under[footprint], top[footprint] + lift)
            break
        else:
            return False
    return True


# ---------------------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------------------


def _alone_pixels(
    renderer: Renderer, poses: np.ndarray, k: int, mesh: trimesh.Trimesh, K: np.ndarray, cfg: SynthConfig
) -> int:
    """Pixels mesh k covers when rendered alone, counted by rendering only the crop its bounding box spans."""
    lo, hi = mesh.bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    p = corners @ poses[k][:3, :3].T + poses[k][:3, 3]
    u0, v0, u1, v1 = 0, 0, cfg.width, cfg.height
    if np.all(p[:, 2] > 1e-3):
        fx, fy, cx, cy = pixel_intrinsics(K)
        u, v = fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy
        u0, u1 = max(0, int(math.floor(u.min())) - 1), min(cfg.width, int(math.ceil(u.max())) + 1)
        v0, v1 = max(0, int(math.floor(v.min())) - 1), min(cfg.height, int(math.ceil(v.max())) + 1)
    if u1 <= u0 or v1 <= v0:
        return 0
    alone = np.broadcast_to(_HIDDEN, poses.shape).copy()
    alone[k] = poses[k]
    crop = K.copy()
    crop[0, 2] -= u0
    crop[1, 2] -= v0
    return int(np.count_nonzero(renderer.render(alone, crop, u1 - u0, v1 - v0).label == k))


GENERATOR_MODULES = (
    "wbp.synth",
    "wbp.synth_sensor",
    "wbp.geometry",
    "wbp.model",
    "wbp.render",
    "wbp.kernels.render",
    "wbp.io.scene",
    "wbp.io.urdf",
)
"""The modules whose code makes a synthetic scene (with the tool assets: ``generator_digest``)."""


@functools.cache
def generator_digest() -> str:
    """SHA-256 over the source of ``GENERATOR_MODULES`` and the tool assets (``wbp.assets``' code and its
    tools/ folder; not the segmentation weights beside them, which make no scene): what a cache of
    generated scenes (``wbp.eval.benchmark_scenes``) is keyed by, so that scenes made by other generator code
    (another wbp, or an edit of it) are never taken for this code's."""
    import hashlib
    import importlib

    from . import assets

    root = Path(assets.__file__).parent
    files = [Path(importlib.import_module(name).__file__) for name in GENERATOR_MODULES] + [
        root / "__init__.py"
    ]
    files += sorted(f for f in (root / "tools").rglob("*") if f.is_file() and "__pycache__" not in f.parts)
    h = hashlib.sha256()
    for f in files:
        name = f.relative_to(root).as_posix() if f.is_relative_to(root) else f.name
        h.update(f"{name}\0{f.stat().st_size}\0".encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def scene_seed(seed: int, index: int) -> int:
    """Seed of scene ``index`` of a data set generated with ``seed`` (independent streams per scene)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def generate_scene(
    seed: int | None = None, config: SynthConfig | None = None, device: str = "cpu"
) -> SynthResult:
    """Generate one synthetic scene (see the module docstring).

    Args:
        seed: Seed of every random draw; None takes ``config.seed``.
        config: Generator settings; None takes the defaults.
        device: Warp device to render on.

    Returns:
        The scene and its extra ground truth. Depth and heatmaps are already quantised as a scene folder
        stores them, so ``write_scene`` / ``read_scene`` give back the same arrays.

    Raises:
        LayoutError: The tools do not fit in the view (too many for clutter "none" at this image size); a
            ``ValueError``.
    """
    cfg = config or SynthConfig()
    seed = cfg.seed if seed is None else int(seed)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    rng_layout, rng_rgb, rng_depth, rng_heat = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    K = cfg.K
    if cfg.tools is not None:
        names = list(cfg.tools)
    else:
        names = [TOOLS[i] for i in sorted(rng_layout.choice(len(TOOLS), cfg.n_tools, replace=False))]
    models = {n: tool_model(n) for n in names}
    tools = [_tool_body(models[n], rng_layout, cfg.flip_probability) for n in names]
    bodies = [t[0] for t in tools]
    distractors = []
    if cfg.clutter == "high":
        distractors = [
            _distractor_body(rng_layout)
            for _ in range(rng_layout.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1))
        ]

    # On failure, retry with a farther camera (it sees more of the table) and more room for the tools.
    for attempt in range(40):
        min_distance = cfg.distance[0] + 0.1 * attempt * (cfg.distance[1] - cfg.distance[0])
        world_from_camera = _look_at_camera(rng_layout, cfg, min_distance)
        if cfg.clutter == "none":
            placed = _layout_apart(rng_layout, cfg, bodies, world_from_camera, 1.0 + 0.1 * attempt)
        else:
            must_see = [True] * len(bodies) + [False] * len(distractors)
            placed = _layout_pile(rng_layout, cfg, bodies + distractors, must_see, world_from_camera)
        if placed:
            break
    else:
        raise LayoutError(
            f"could not lay out {names} (clutter {cfg.clutter!r}) in a {cfg.width}x{cfg.height} view"
        )
    camera_from_world = np.linalg.inv(world_from_camera)

    table = trimesh.creation.box(extents=[cfg.table_size, cfg.table_size, 0.04])
    meshes: list[trimesh.Trimesh] = [table]
    world: list[np.ndarray] = [_translation([0.0, 0.0, -0.02])]
    legend: list[str | tuple[str, str]] = ["table"]
    for name, body in zip(names, bodies, strict=True):
        meshes += body.meshes
        world += body.world()
        legend += [(name, p.name) for p in models[name].parts]
    for body in distractors:
        meshes += body.meshes
        world += body.world()
        legend += ["distractor"]
    mesh_poses = np.stack([camera_from_world @ w for w in world])
    renderer = Renderer(meshes, device)
    render = renderer.render(mesh_poses, K, cfg.width, cfg.height)

    gt: dict[str, dict[str, np.ndarray]] = {n: {} for n in names}
    masks: dict[str, dict[str, np.ndarray]] = {n: {} for n in names}
    fraction: dict[str, dict[str, float]] = {n: {} for n in names}
    for k, what in enumerate(legend):
        if isinstance(what, tuple):
            obj, part = what
            gt[obj][part] = mesh_poses[k]
            masks[obj][part] = render.label == k
            seen = int(np.count_nonzero(masks[obj][part]))
            alone = max(seen, _alone_pixels(renderer, mesh_poses, k, meshes[k], K, cfg)) if seen else 0
            fraction[obj][part] = seen / alone if alone else 0.0

    depth = simulate_depth(render.depth, render.normal, K, rng_depth, cfg)
    rgb = shade_rgb(render, legend, mesh_poses, world_from_camera, cfg, rng_rgb)
    heat = simulate_heatmaps(masks, cfg.quality, rng_heat, similar_parts(models))
    heat = {o: {p: quantize_heatmap(h) for p, h in parts.items()} for o, parts in heat.items()}
    joint_values = {n: {j: float(v) for j, v in t[1].items()} for n, t in zip(names, tools, strict=True)}
    scene = Scene(
        frame=Frame(rgb=rgb, depth=depth, K=K, heatmaps=heat),
        objects=[SceneObject(name=n, urdf=str(tool_urdf(n))) for n in names],
        gt=gt,
        depth_scale=cfg.depth_scale,
    )
    return SynthResult(
        scene=scene,
        label=render.label.astype(np.int32),
        legend=legend,
        visible_masks=masks,
        visible_fraction=fraction,
        depth_clean=render.depth.astype(np.float32),
        camera_from_world=camera_from_world,
        joint_values=joint_values,
        meshes=meshes,
        mesh_poses=mesh_poses,
        seed=seed,
    )


def render_device(device: str, option: str = "device") -> str:
    """``device`` as Warp names it, checked before any scene is generated.

    Args:
        device: Warp device name (cpu, cuda, cuda:0).
        option: What the messages call it (``wbp synth``: ``--device``).

    Raises:
        SceneError: Warp has no such device here; for a CUDA name on a machine without one, it says so.
    """
    import warp as wp

    try:
        return str(wp.get_device(device))
    except (RuntimeError, ValueError) as e:
        cuda = str(device).lower().startswith("cuda")
        why = "Warp sees no CUDA device here; give cpu" if cuda and not wp.is_cuda_available() else str(e)
        raise SceneError(f"{option} {device!r} is not available ({why})") from None


def write_synth_extras(folder: str | Path, result: SynthResult, dataset: dict | None = None) -> None:
    """Write the ground truth a scene folder does not hold.

    ``labels.png``: the label image as uint16, label + 1 (0 = nothing hit); ``synth.json``:
    ``SynthResult.metadata()`` (seed, camera pose, legend, joint values, visible fractions), plus ``dataset``
    under that key when given (``generate_dataset``: the data set's settings, which ``resume`` compares).

    Args:
        folder: The scene folder.
        result: The generated scene.
        dataset: JSON-ready settings of the data set the scene belongs to; None leaves the key out.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "labels.png"), (result.label + 1).astype(np.uint16))
    meta = result.metadata() if dataset is None else {**result.metadata(), "dataset": dataset}
    (folder / "synth.json").write_text(json.dumps(meta, indent=1))


def _dataset_settings(seed: int, index: int, cfg: SynthConfig) -> dict:
    """synth.json's ``dataset`` entry of scene ``index``: the base seed, the index and every setting."""
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "seed"}
    return json.loads(json.dumps({"seed": int(seed), "index": int(index), "config": config}))


def _kept_scene(folder: Path, settings: dict) -> None:
    """Check that an existing scene folder is scene ``settings["index"]`` of this data set (``resume``).

    Raises:
        SceneError: Its synth.json is missing or unreadable, or holds other settings.
    """
    file = folder / "synth.json"
    try:
        found = json.loads(file.read_text()).get("dataset")
    except (OSError, ValueError, AttributeError):
        raise SceneError(f"{file}: missing or unreadable: not a scene of wbp synth to resume") from None
    if found is None:
        raise SceneError(f"{file}: no 'dataset' settings (written by an older wbp synth): cannot resume")
    if found != settings:
        have, want = found.get("config") or {}, settings["config"]
        diff = [(k, found.get(k), settings[k]) for k in ("seed", "index") if found.get(k) != settings[k]]
        diff += [
            (k, have.get(k), want.get(k)) for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)
        ]
        what = ", ".join(f"{k} {a!r} (this run: {b!r})" for k, a, b in diff)
        raise SceneError(f"{file}: made with {what}: resume with the options of the run that made it")


def generate_dataset(
    out_dir: str | Path,
    n_scenes: int,
    clutter: str = "none",
    seed: int = 0,
    n_tools: int | None = None,
    quality: float | None = None,
    config: SynthConfig | None = None,
    device: str = "cpu",
    progress: bool = True,
    resume: bool = False,
) -> list[Path]:
    """Generate scene folders ``out_dir/scene_0000`` ... (README, "Scene folders"; with gt.json, plus the
    extras of ``write_synth_extras``, whose synth.json records the data set's settings).

    Each scene folder is written whole or not at all: into a hidden sibling (``.scene_0000.partial``) that is
    renamed when complete, so a run that is interrupted or fails leaves only complete scene folders (and, if
    killed outright, a hidden partial one without camera.json, which the next run into the folder removes).

    Args:
        out_dir: Folder to write into (created if missing).
        n_scenes: Number of scenes.
        clutter: "none" or "high".
        seed: Data-set seed; scene i is ``generate_scene(scene_seed(seed, i), ...)``.
        n_tools: Tools per scene (None keeps the config's).
        quality: Heatmap quality (None keeps the config's).
        config: Base settings; None takes the defaults.
        device: Warp device to render on.
        progress: Show a progress bar (tqdm) when there is more than one scene.
        resume: Keep the scene folders already there (each checked to be this data set's scene, by its
            synth.json) and write only the missing ones; False replaces them.

    Returns:
        The scene folders, ``n_scenes`` of them.

    Raises:
        LayoutError: A scene could not be laid out; the message names it and the complete folders before it.
        SceneError: ``resume`` found a scene folder of other settings.
    """
    changes: dict = {"clutter": clutter}
    if n_tools is not None:
        changes["n_tools"] = n_tools
    if quality is not None:
        changes["quality"] = quality
    cfg = dataclasses.replace(config or SynthConfig(), **changes)
    out = Path(out_dir)
    for left in sorted(out.glob(".scene_*.partial*")) if out.is_dir() else ():  # a run killed outright's
        shutil.rmtree(left, ignore_errors=True)
    folders = []
    for i in tqdm(range(n_scenes), desc="wbp synth", unit="scene", disable=not progress or n_scenes < 2):
        folder = out / f"scene_{i:04d}"
        settings = _dataset_settings(seed, i, cfg)
        folders.append(folder)
        if resume and folder.is_dir():
            _kept_scene(folder, settings)
            continue
        s = scene_seed(seed, i)
        try:
            result = generate_scene(s, cfg, device)
        except LayoutError as e:
            done = sum(1 for f in folders[:-1] if f.is_dir())
            raise LayoutError(
                f"{folder.name} (seed {s}): {e} (fewer tools or a larger image lay out); the {done} scene "
                f"folder(s) before it in {out} are complete"
            ) from None
        partial = out / f".{folder.name}.partial"
        partial.mkdir(parents=True)
        try:
            write_synth_extras(partial, result, settings)
            write_scene(partial, result.scene)  # camera.json last
            if folder.exists():
                shutil.rmtree(folder)
            partial.rename(folder)
        except BaseException:  # an interrupt too: no half scene is left behind
            shutil.rmtree(partial, ignore_errors=True)
            raise
    return folders
