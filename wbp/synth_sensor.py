"""Simulated sensor outputs of the synthetic scenes (``wbp.synth``): RGB shading, structured-light depth and
stand-in segmentation heatmaps.

Each function turns noise-free renderer output (``wbp.render.RenderResult``) or visible masks into what a
camera and a segmentation network would give, with every random draw from the generator it is handed.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .assets import TOOL_COLORS
from .io import quantize_depth
from .model import ObjectModel

if TYPE_CHECKING:
    from .render import RenderResult
    from .synth import SynthConfig


METAL_PARTS = frozenset({"clamp_bar", "hammer_head", "boxcutter_blade", "screwdriver_tip"})
"""Parts drawn as bare steel (grey, shiny). Pliers halves are steel up to their dipped grips."""

PLIERS_GRIP_X = -0.03
"""Pliers halves: points of the part frame (origin at the pivot, jaw along +x) below this x [m] are grip."""


# ---------------------------------------------------------------------------------------------------------
# RGB and depth
# ---------------------------------------------------------------------------------------------------------


def _value_noise(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Smooth noise, about [0, 1], at lattice coordinates (x, y) (1-D arrays) of a periodic random grid.

    Bicubic interpolation of the grid by ``cv2.remap`` (wrapping around its border), which wants 2-D maps
    under 32767 px a side, so the points are laid out in rows of 1024.
    """
    n, cols = x.size, 1024
    rows = -(-n // cols)
    maps = np.zeros((2, rows * cols), np.float32)
    maps[0, :n], maps[1, :n] = x, y
    if np.abs(maps).max(initial=0.0) > 30000.0:  # remap's fixed-point coordinates are 16-bit
        maps %= np.array([[grid.shape[1]], [grid.shape[0]]], np.float32)
    out = cv2.remap(
        grid,
        maps[0].reshape(rows, cols),
        maps[1].reshape(rows, cols),
        cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(-1)[:n]


def _fbm(x: np.ndarray, y: np.ndarray, rng: np.random.Generator, octaves: int = 3) -> np.ndarray:
    """Fractal value noise, about [0, 1]: octaves of doubling frequency and halving amplitude (float32)."""
    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    total, norm = np.zeros(x.shape, np.float32), 0.0
    for o in range(octaves):
        grid = rng.random((64, 64), dtype=np.float32)
        total += _value_noise(x * 2**o, y * 2**o, grid) / 2**o
        norm += 1.0 / 2**o
    return total / norm


def metal_mask(tool: str, part: str, points: np.ndarray) -> np.ndarray:
    """Which surface points of a tool part are bare metal (the rest shows the tool's colour).

    Args:
        tool: Tool name.
        part: Part (link) name.
        points: Surface points in the part's frame, shape (n, 3) [m].

    Returns:
        Boolean mask, shape (n,).
    """
    if part in METAL_PARTS:
        return np.ones(len(points), bool)
    if "pliers" in tool:
        return points[:, 0] > PLIERS_GRIP_X
    return np.zeros(len(points), bool)


def _tool_color(tool: str) -> np.ndarray:
    c = np.asarray(TOOL_COLORS[tool], dtype=np.float64)[:3]
    return c / 255.0 if c.max() > 1.0 else c


def shade_rgb(
    render: RenderResult,
    legend: list,
    mesh_poses: np.ndarray,
    world_from_camera: np.ndarray,
    cfg: SynthConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """The colour image of a rendered scene.

    Lambertian shading of the rendered normals under a random directional light (35 - 85 degrees above the
    table, random azimuth and intensity) plus ambient light, Blinn-Phong highlights (strong on metal parts),
    albedo per surface modulated by value noise in the mesh's own frame (so texture moves with the part):
    the table wood-grained (or, one time in four, a checker cloth), tool parts in ``TOOL_COLORS`` with a
    random tint (metal parts grey and brushed), distractors in a random colour; a dim wall where nothing is
    hit; then a random white balance, a 0.5 px blur and Gaussian noise of ``rgb_noise`` levels. No shadows.

    Args:
        render: The rendered depth, label and normal images.
        legend: Meaning of each label: ``(tool, part)``, ``"table"`` or ``"distractor"``.
        mesh_poses: Camera-from-mesh pose of each label's mesh, (n, 4, 4).
        world_from_camera: Camera pose (4, 4) in the world (z up), for the light direction.
        cfg: Image size, intrinsics and noise level.
        rng: Random generator.

    Returns:
        RGB image (H, W, 3), uint8.
    """
    K, H, W = cfg.K, cfg.height, cfg.width
    flat = render.label.reshape(-1)
    hit = np.flatnonzero(flat >= 0)
    ray = np.column_stack(
        [((hit % W) - K[0, 2]) / K[0, 0], ((hit // W) - K[1, 2]) / K[1, 1], np.ones(len(hit))]
    )
    points = ray * render.depth.reshape(-1)[hit, None].astype(np.float64)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)

    elevation, azimuth = math.radians(rng.uniform(35.0, 85.0)), rng.uniform(0.0, 2.0 * math.pi)
    light_w = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    light = world_from_camera[:3, :3].T @ light_w
    intensity, ambient = rng.uniform(0.6, 1.1), rng.uniform(0.15, 0.35)
    n = render.normal.reshape(-1, 3)[hit].astype(np.float64)
    diffuse = np.clip(n @ light, 0.0, None)
    half = light - ray
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    n_dot_h = np.clip(np.sum(n * half, axis=1), 0.0, None)

    # Background beyond the table: a dim, slightly graded wall.
    rows = (np.arange(H * W) // W + 0.5) / H
    image = (rng.uniform(0.15, 0.35) * (1.0 + 0.2 * (rows - 0.5)))[:, None].repeat(3, axis=1)
    labels = flat[hit]
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(legend) + 1))
    for k, what in enumerate(legend):
        mask = order[bounds[k] : bounds[k + 1]]  # indices into the hit arrays
        if len(mask) == 0:
            continue
        inv = np.linalg.inv(mesh_poses[k])
        p = points[mask] @ inv[:3, :3].T + inv[:3, 3]  # hit points in the mesh frame
        ks, shininess = 0.05, 10.0
        if what == "table":
            if rng.random() < 0.75:  # wood: streaks along x, wobbling slowly, with fine grain
                g = p[:, 1] + 0.02 * _fbm(p[:, 0] * 3.0, p[:, 1] * 3.0, rng, 2)
                streaks = _fbm(p[:, 0] * rng.uniform(3, 6), g * rng.uniform(100, 180), rng)
                fine = _fbm(p[:, 0] * 30.0, g * 1500.0, rng, 2)
                dark = rng.uniform([0.40, 0.25, 0.12], [0.60, 0.40, 0.25])
                light_c = dark * rng.uniform(1.2, 1.5)
                t = np.clip(1.6 * streaks - 0.3 + 0.3 * (fine - 0.5), 0.0, 1.0)[:, None]
                albedo = dark + (light_c - dark) * t
            else:  # checker cloth
                s = rng.uniform(0.03, 0.08)
                check = (np.floor(p[:, 0] / s) + np.floor(p[:, 1] / s)) % 2
                a = rng.uniform(0.3, 0.8) * rng.uniform(0.8, 1.0, size=3)  # muted colours
                b = a * rng.uniform(0.6, 0.8)
                albedo = (
                    np.where(check[:, None] > 0, a, b)
                    * (0.9 + 0.2 * _fbm(p[:, 0] * 200, p[:, 1] * 200, rng))[:, None]
                )
        elif what == "distractor":
            base = (
                np.asarray(
                    cv2.cvtColor(
                        np.uint8([[[rng.integers(0, 180), rng.integers(60, 220), rng.integers(90, 230)]]]),
                        cv2.COLOR_HSV2RGB,
                    )[0, 0]
                )
                / 255.0
            )
            albedo = base * (0.9 + 0.2 * _fbm(p[:, 0] * 100, p[:, 1] * 100 + p[:, 2] * 37, rng))[:, None]
            ks, shininess = 0.1, 20.0
        else:
            tool, part = what
            metal = metal_mask(tool, part, p)[:, None]
            steel = rng.uniform(0.45, 0.65) * (
                0.92 + 0.16 * _fbm(p[:, 0] * 60, p[:, 1] * 2000 + p[:, 2] * 2000, rng)
            )
            paint = np.clip(_tool_color(tool) * rng.uniform(0.9, 1.1, size=3), 0.0, 1.0)
            paint = paint * (0.9 + 0.2 * _fbm(p[:, 0] * 200, p[:, 1] * 200 + p[:, 2] * 200, rng))[:, None]
            albedo = np.where(metal, steel[:, None], paint)  # steel brushed along x
            ks, shininess = np.where(metal[:, 0], 0.5, 0.15), np.where(metal[:, 0], 40.0, 20.0)
        lit = albedo * (ambient + intensity * diffuse[mask])[:, None]
        image[hit[mask]] = lit + (ks * intensity * n_dot_h[mask] ** shininess)[:, None]
    image = image.reshape(H, W, 3) * rng.uniform(0.94, 1.06, size=3)  # white balance
    image = cv2.GaussianBlur(image, (0, 0), 0.5)  # optics; also softens the one-ray-per-pixel aliasing
    image = image * 255.0 + rng.normal(0.0, cfg.rgb_noise, size=image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def simulate_depth(
    depth: np.ndarray, normal: np.ndarray, K: np.ndarray, rng: np.random.Generator, cfg: SynthConfig
) -> np.ndarray:
    """The depth a structured-light sensor (Primesense-like) reports for a noise-free rendered depth.

    In order: axial noise with standard deviation ``depth_noise * z^2``; disparity quantisation, z =
    f b / (round(f b / z * subpixel) / subpixel) with f = ``sensor_focal`` and b = ``baseline``; missing
    pixels within one pixel of a pixel on a depth discontinuity (a jump above ``edge_jump`` to a neighbour, or
    the edge of the no-hit background; both sides of it are on it, so the band is 4 pixels wide) with
    probability ``edge_drop``, at grazing angles (|n . ray| below
    ``grazing_cos``; with a linear ramp of dropout probability up to twice that), isolated dropouts with
    probability ``dropout`` plus a few small missing blobs, and outside ``depth_range``; finally rounding to
    ``depth_scale``.

    Args:
        depth: Noise-free depth (H, W) [m], 0 = no surface.
        normal: Camera-frame unit normals (H, W, 3) facing the camera.
        K: Intrinsics (3, 3) of the image.
        rng: Random generator.
        cfg: Sensor parameters.

    Returns:
        Depth (H, W), float32 [m], 0 = missing, a multiple of ``depth_scale``.
    """
    z = np.asarray(depth, dtype=np.float64)
    H, W = z.shape
    valid = z > 0.0
    zn = z + rng.normal(size=z.shape) * cfg.depth_noise * z**2
    fb = cfg.sensor_focal * cfg.baseline
    disparity = np.rint(fb / np.where(valid, np.maximum(zn, 1e-3), 1.0) * cfg.subpixel) / cfg.subpixel
    out = np.where(valid & (disparity > 0), fb / np.maximum(disparity, 1e-9), 0.0)

    jump = np.zeros((H, W), bool)
    for axis in (0, 1):
        d = np.abs(np.diff(z, axis=axis)) > cfg.edge_jump
        d |= np.diff(valid.astype(np.int8), axis=axis) != 0
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        jump |= np.pad(d, pad)
        pad[axis] = (0, 1)
        jump |= np.pad(d, pad)
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    drop = jump & (rng.random((H, W)) < cfg.edge_drop)

    u, v = np.meshgrid(np.arange(W), np.arange(H))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    cos = np.abs(np.sum(normal * ray, axis=-1)) / np.linalg.norm(ray, axis=-1)
    p_graze = np.clip(
        2.0 - cos / max(cfg.grazing_cos, 1e-9), 0.0, 1.0
    )  # 1 below grazing_cos, 0 above twice it
    drop |= rng.random((H, W)) < p_graze
    drop |= rng.random((H, W)) < cfg.dropout
    blobs = np.zeros((H, W), np.uint8)
    scale = W / 640.0
    for _ in range(rng.poisson(8)):
        centre = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        cv2.circle(blobs, centre, max(1, int(rng.uniform(1, 4) * scale)), 1, -1)
    drop |= blobs > 0
    out[drop | (out < cfg.depth_range[0]) | (out > cfg.depth_range[1])] = 0.0
    return quantize_depth(out, cfg.depth_scale)


# ---------------------------------------------------------------------------------------------------------
# Heatmaps
# ---------------------------------------------------------------------------------------------------------


def _family(name: str) -> str:
    """Tools that look alike share a family: the two lineman's pliers, and pliers in general."""
    return "pliers" if "pliers" in name else name


def similar_parts(
    models: dict[str, ObjectModel], ratio: float = 1.35
) -> dict[tuple[str, str], list[tuple[str, str]]]:
    """Parts that a segmentation network may confuse with each other.

    Two parts are similar when their bounding-sphere radii differ by at most ``ratio`` and they belong to the
    same object (e.g. the two halves of a pair of pliers) or to tools of one family (every kind of pliers).

    Args:
        models: Object model by object (tool) name.
        ratio: Largest ratio of the two radii.

    Returns:
        For each (object, part), the similar (object, part) pairs (possibly none).
    """
    items = [(obj, p.name, p.radius) for obj, m in models.items() for p in m.parts]
    out: dict[tuple[str, str], list[tuple[str, str]]] = {}
    for obj, part, r in items:
        out[(obj, part)] = [
            (o2, p2)
            for o2, p2, r2 in items
            if (o2, p2) != (obj, part)
            and (o2 == obj or _family(o2) == _family(obj))
            and max(r, r2) <= ratio * min(r, r2)
        ]
    return out


def _smooth_field(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, roughly unit-variance noise (H, W) smooth over about ``cell`` pixels."""
    h, w = shape
    small = rng.normal(size=(int(math.ceil(h / cell)) + 2, int(math.ceil(w / cell)) + 2)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _random_ellipse(
    mask: np.ndarray, centre: tuple[int, int], radius: float, rng: np.random.Generator, value
) -> None:
    axes = (max(1, int(radius * rng.uniform(0.6, 1.4))), max(1, int(radius * rng.uniform(0.6, 1.4))))
    cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0.0, 360.0, value, -1)


def _random_pixel(mask: np.ndarray, rng: np.random.Generator) -> tuple[int, int]:
    ys, xs = np.nonzero(mask)
    k = rng.integers(0, len(xs))
    return int(xs[k]), int(ys[k])


def simulate_heatmaps(
    masks: dict[str, dict[str, np.ndarray]],
    quality: float,
    rng: np.random.Generator,
    similar: dict[tuple[str, str], list[tuple[str, str]]] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Heatmaps that stand in for the segmentation network's output, made from the parts' visible masks.

    With noise = 1 - quality, for each part, starting from its visible mask (so occluded pixels get no heat):

    1. grow or shrink it by round(N(0, 2 noise)) px (dilation / erosion; an erosion that would remove half
       the mask is skipped), and make its boundary ragged (the mask blurred with sigma 1.5 px, plus smooth
       noise of amplitude 0.4 noise, thresholded at 0.5, kept near the mask);
    2. remove Poisson(2 noise) random ellipses (missed regions), 0.2 - 0.6 times the mask's equivalent radius;
    3. set the heat to a peak value drawn from [1 - 0.4 noise, 1]; a small part (under 60 px at 640 x 480)
       is, with probability noise, detected weakly (peak times 0.2 - 0.5);
    4. add false positives: with probability 0.5 noise per similar part (``similar``: e.g. the other half of
       the pliers, the same part of the other lineman's pliers), a blob of heat 0.3 - 0.8 times the peak on
       that part's visible pixels; and Poisson(noise) blobs of heat 0.2 - 0.6 anywhere;
    5. blur with a Gaussian of sigma 1 + 2 noise u px (u uniform in [0, 1]), modulate by smooth noise of
       relative amplitude 0.25 noise, rescale so that the maximum is the peak, and clip to [0, 1].

    Pixel sizes are for a 640 px wide image and scale with the width. Quality 1 gives the visible mask
    blurred with sigma 1 px; 0.5 moderate noise; lower is worse. A part with no visible pixel gets an
    all-zero heatmap (no false positives either).

    Args:
        masks: Visible mask (H, W) bool by object and part name.
        quality: Quality in [0, 1].
        rng: Random generator (the heatmaps depend only on it, the masks and the quality).
        similar: Confusable parts by (object, part), as ``similar_parts`` gives; None for no confusion.

    Returns:
        Heatmap (H, W) float32 in [0, 1] by object and part name.
    """
    if not 0.0 <= quality <= 1.0:
        raise ValueError(f"quality must lie in [0, 1], got {quality}")
    noise = 1.0 - quality
    similar = similar or {}
    out: dict[str, dict[str, np.ndarray]] = {}
    for obj, parts in masks.items():
        out[obj] = {}
        for part, mask in parts.items():
            mask = np.asarray(mask, dtype=bool)
            h, w = mask.shape
            scale = w / 640.0
            if not mask.any():
                out[obj][part] = np.zeros((h, w), np.float32)
                continue
            m = mask.astype(np.uint8)
            if noise > 0.0:
                r = int(round(rng.normal(0.0, 2.0 * noise) * scale))
                if r != 0:
                    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(r) + 1, 2 * abs(r) + 1))
                    grown = cv2.dilate(m, kernel) if r > 0 else cv2.erode(m, kernel)
                    m = grown if grown.sum() >= 0.5 * m.sum() else m  # thin parts are not eroded away
                soft = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 1.5 * scale)
                near = soft > 0.02  # the noise moves the boundary; it must not seed specks far from the part
                ragged = near & (soft + 0.4 * noise * _smooth_field((h, w), 5.0 * scale, rng) > 0.5)
                m = ragged.astype(np.uint8) if ragged.any() else m
                eq_radius = math.sqrt(m.sum() / math.pi)
                for _ in range(rng.poisson(2.0 * noise)):
                    if not m.any():
                        break
                    _random_ellipse(m, _random_pixel(m, rng), eq_radius * rng.uniform(0.2, 0.6), rng, 0)
            peak = rng.uniform(1.0 - 0.4 * noise, 1.0)
            if mask.sum() < 60 * scale**2 and rng.random() < noise:
                peak *= rng.uniform(0.2, 0.5)
            heat = m.astype(np.float32) * peak
            for o2, p2 in similar.get((obj, part), []):
                other = masks.get(o2, {}).get(p2)
                if other is None or not other.any() or rng.random() >= 0.5 * noise:
                    continue
                blob = np.zeros((h, w), np.uint8)
                radius = math.sqrt(other.sum() / math.pi) * rng.uniform(0.3, 1.0)
                _random_ellipse(blob, _random_pixel(other, rng), radius, rng, 1)
                heat = np.maximum(heat, (blob.astype(bool) & other) * (peak * rng.uniform(0.3, 0.8)))
            for _ in range(rng.poisson(noise)):
                blob = np.zeros((h, w), np.uint8)
                centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                _random_ellipse(blob, centre, rng.uniform(3.0, 12.0) * scale, rng, 1)
                heat = np.maximum(heat, blob * rng.uniform(0.2, 0.6))
            sigma = (1.0 + 2.0 * noise * rng.random()) * scale
            heat = cv2.GaussianBlur(heat.astype(np.float32), (0, 0), sigma)
            if noise > 0.0:
                heat *= np.clip(1.0 + 0.25 * noise * _smooth_field((h, w), 8.0 * scale, rng), 0.0, 2.0)
            top = float(heat.max())
            out[obj][part] = np.clip(heat * (peak / top if top > 0 else 0.0), 0.0, 1.0).astype(np.float32)
    return out
