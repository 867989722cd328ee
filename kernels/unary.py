"""NBP unary kernel: render-and-compare of every particle of every part in one tiled launch.

For particle pose X (camera-from-part) of part s the unary compares the part's mask M, rendered at X, with the
part heatmap Z_s, and the rendered depth with the observed depth (DESIGN.md, "Unary"):

    IoU            = |M∩Z| / (|M| + |Z| - |M∩Z|)          (0 when the denominator is 0)
    log phi_rgb    = log(max(IoU, iou_floor))
    mean_err       = err / overlap if overlap > 0 else depth_max_error
    log phi_depth  = -mean_err / depth_sigma
    log_unary      = rgb_weight * log phi_rgb + depth_weight * log phi_depth

with |M| the mask area, |M∩Z| the heat under the mask, and err / overlap the summed |rendered - observed|
depth and the pixel count over the pixels of M whose heat exceeds ``heat_threshold`` and whose depth is
observed (> 0). |Z| (``heat_total``) is precomputed once per frame.

Design:

- Launch ``wp.launch_tiled(kernel, dim=(n_parts, n_cap), block_dim=B)``: one block per particle. Every lane
  computes the particle's pixel box (cheap, redundant), then the B lanes stride over the particle's rays and
  each keeps four running sums in registers. ``wp.tile_sum`` reduces them across the block in a fixed order
  (deterministic for a given B and device, no atomics) and lane 0 writes the log unary and the sums. No image
  is ever written.
- Pixel box: the part's bounding sphere (centre X·c, radius r) projects to an ellipse whose exact bounding
  box follows from the planes through the camera tangent to the sphere: along x they are x = t z with
  t = (x z ± r sqrt(x² + z² - r²)) / (z² - r²), likewise along y. The box [u0, u1) x [v0, v1) holds every
  pixel that touches it, clipped to the image. A sphere that reaches z <= ``NEAR`` uses the whole image; one
  entirely at z <= ``NEAR`` (behind the camera) or with an empty box casts no rays.
- Ray cap: with S = ``max_rays`` > 0 the box is split into k x k cells,
  k = max(1, ceil(max(box_w, box_h) / S)), so at most S x S rays are cast; S = 0 means k = 1. One ray per
  cell goes through the centre pixel of the part of the cell inside the box (pixel ``start + extent // 2``
  along each axis; border cells are cut by the box), and weighs as many pixels as that part of the cell
  holds (k * k inside, fewer at the border). The heatmap and depth are read at that pixel. With k = 1 every
  pixel of the box is cast once with weight 1, so the unary is exact.
- Rays: the ray through pixel (u, v) has camera direction d = ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1).
  Because d has unit z and rigid transforms keep the ray parameter, the hit parameter t of
  ``wp.mesh_query_ray`` in the part frame is the camera-frame depth z of the hit. Only the part's own mesh is
  cast (no occlusion between parts). A ray that misses the bounding sphere skips the BVH, and the BVH search
  stops at the sphere's far depth.
- ``use_depth`` is a static specialisation (``make_unary_kernel``): without it the kernel reads no depth,
  uses the cheaper any-hit query, reports zero depth sums and leaves out the depth term.
"""

import functools

import warp as wp

NEAR = wp.constant(1.0e-3)
"""Near plane [m]: a bounding sphere reaching z <= NEAR is not projected; the whole image is searched."""

RADIUS_PAD_REL = wp.constant(1.0e-4)
"""Relative padding of bounding-sphere radii, so float32 rounding never culls a grazing hit."""

RADIUS_PAD_ABS = wp.constant(1.0e-6)
"""Absolute padding [m] of bounding-sphere radii."""


@wp.func
def sphere_pixel_box(
    centre: wp.vec3, radius: float, fx: float, fy: float, cx: float, cy: float, width: int, height: int
) -> wp.vec4i:
    """Conservative pixel box (u0, v0, u1, v1), half-open, of a camera-frame sphere, clipped to the image.

    The box is empty (u1 <= u0 or v1 <= v0) when the sphere lies behind the near plane or outside the image,
    and the whole image when the sphere reaches the near plane.
    """
    x = centre[0]
    y = centre[1]
    z = centre[2]
    if z + radius <= NEAR:
        return wp.vec4i(0, 0, 0, 0)
    if z - radius <= NEAR:
        return wp.vec4i(0, 0, width, height)
    d2 = z * z - radius * radius
    sx = wp.sqrt(x * x + d2)
    sy = wp.sqrt(y * y + d2)
    # Clamp before the float -> int conversion: a sphere just in front of the near plane projects far out.
    wf = float(width)
    hf = float(height)
    umin = wp.clamp(fx * (x * z - radius * sx) / d2 + cx, -1.0, wf + 1.0)
    umax = wp.clamp(fx * (x * z + radius * sx) / d2 + cx, -1.0, wf + 1.0)
    vmin = wp.clamp(fy * (y * z - radius * sy) / d2 + cy, -1.0, hf + 1.0)
    vmax = wp.clamp(fy * (y * z + radius * sy) / d2 + cy, -1.0, hf + 1.0)
    u0 = wp.max(int(wp.floor(umin)), 0)
    u1 = wp.min(int(wp.ceil(umax)), width)
    v0 = wp.max(int(wp.floor(vmin)), 0)
    v1 = wp.min(int(wp.ceil(vmax)), height)
    return wp.vec4i(u0, v0, u1, v1)


@wp.func
def ray_stride(box_w: int, box_h: int, max_rays: int) -> int:
    """Pixel stride k = max(1, ceil(max(box_w, box_h) / max_rays)); 1 when max_rays is 0 (no cap)."""
    if max_rays <= 0:
        return 1
    m = wp.max(box_w, box_h)
    return wp.max(1, (m + max_rays - 1) // max_rays)


@wp.func
def ray_misses_sphere(centre: wp.vec3, radius: float, d: wp.vec3) -> bool:
    """True when the line through the camera origin along ``d`` (any length) passes outside the sphere."""
    tc = wp.dot(centre, d) / wp.dot(d, d)
    # Perpendicular offset as a vector rather than |c|^2 - tc^2 |d|^2, which cancels for distant spheres.
    off = centre - tc * d
    return wp.dot(off, off) > radius * radius


@functools.cache
def make_unary_kernel(use_depth: bool):
    """The unary kernel, specialised on whether the depth term is computed.

    Launch with ``wp.launch_tiled(kernel, dim=(n_parts, n_cap), block_dim=B)``; any B works (on CPU Warp runs
    B = 1 unless ``wp.config.enable_cpu_blocks`` is set).

    Args:
        use_depth: Compute the depth sums and add the depth term; False reads no depth image.

    Returns:
        The Warp kernel.
    """

    @wp.kernel(enable_backward=False, module="unique")
    def unary(
        # Data in:
        mesh_ids: wp.array(dtype=wp.uint64),
        part_center: wp.array(dtype=wp.vec3),
        part_radius: wp.array(dtype=float),
        poses: wp.array2d(dtype=wp.transform),
        heatmaps: wp.array3d(dtype=float),
        heat_total: wp.array(dtype=float),
        depth: wp.array2d(dtype=float),
        # Camera:
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        # Config:
        max_rays: int,
        heat_threshold: float,
        depth_max_error: float,
        depth_sigma: float,
        rgb_weight: float,
        depth_weight: float,
        iou_floor: float,
        # Data out:
        log_unary_out: wp.array2d(dtype=float),
        stats_out: wp.array2d(dtype=wp.vec4),
    ):
        s, i, lane = wp.tid()
        height = heatmaps.shape[1]
        width = heatmaps.shape[2]

        pose = poses[s, i]
        centre = wp.transform_point(pose, part_center[s])
        radius = part_radius[s] * (1.0 + RADIUS_PAD_REL) + RADIUS_PAD_ABS
        box = sphere_pixel_box(centre, radius, fx, fy, cx, cy, width, height)
        u0 = box[0]
        v0 = box[1]
        box_w = wp.max(box[2] - u0, 0)
        box_h = wp.max(box[3] - v0, 0)
        k = ray_stride(box_w, box_h, max_rays)
        n_cols = (box_w + k - 1) // k
        n_rays = n_cols * ((box_h + k - 1) // k)

        inv = wp.transform_inverse(pose)
        origin = wp.transform_get_translation(inv)
        mesh = mesh_ids[s]
        # Rays have unit z, so the ray parameter is the camera z; nothing in the sphere lies beyond this.
        t_max = centre[2] + radius

        area = float(0.0)
        heat = float(0.0)
        err = float(0.0)
        overlap = float(0.0)
        for r in range(lane, n_rays, wp.block_dim()):
            row = r // n_cols
            col = r - row * n_cols
            us = u0 + col * k
            vs = v0 + row * k
            cell_w = wp.min(k, u0 + box_w - us)
            cell_h = wp.min(k, v0 + box_h - vs)
            u = us + cell_w // 2
            v = vs + cell_h // 2
            d = wp.vec3((float(u) + 0.5 - cx) / fx, (float(v) + 0.5 - cy) / fy, 1.0)
            if ray_misses_sphere(centre, radius, d):
                continue
            d_part = wp.transform_vector(inv, d)
            w = float(cell_w * cell_h)
            if wp.static(use_depth):
                q = wp.mesh_query_ray(mesh, origin, d_part, t_max)
                if q.result:
                    z_heat = heatmaps[s, v, u]
                    area += w
                    heat += w * z_heat
                    z_obs = depth[v, u]
                    if z_heat > heat_threshold and z_obs > 0.0:
                        overlap += w
                        err += w * wp.abs(q.t - z_obs)
            else:
                if wp.mesh_query_ray_anyhit(mesh, origin, d_part, t_max):
                    area += w
                    heat += w * heatmaps[s, v, u]

        # Cooperative: every lane reaches the reduction (no early return above).
        sums = wp.tile_sum(wp.tile(wp.vec4(area, heat, err, overlap), preserve_type=True))[0]
        if lane == 0:
            union = sums[0] + heat_total[s] - sums[1]
            iou = float(0.0)
            if union > 0.0:
                iou = sums[1] / union
            log_u = rgb_weight * wp.log(wp.max(iou, iou_floor))
            if wp.static(use_depth):
                mean_err = depth_max_error
                if sums[3] > 0.0:
                    mean_err = sums[2] / sums[3]
                log_u -= depth_weight * mean_err / depth_sigma
            log_unary_out[s, i] = log_u
            stats_out[s, i] = sums

    return unary
