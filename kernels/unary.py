"""NBP unary kernel: render-and-compare of every particle of every part in one launch (tiled on CUDA).

For particle pose X (camera-from-part) of part s the unary compares the part's mask M, rendered at X, with the
part heatmap Z_s, and the rendered depth with the observed depth:

    IoU            = (|M∩Z| + eps) / (|M| + |Z| - |M∩Z| + eps)          (0 when the denominator is 0)
    log phi_rgb    = log(max(IoU, iou_floor))
    mean_err       = err / overlap if overlap > 0 else depth_max_error
    log phi_depth  = -mean_err / depth_sigma
    log_unary      = rgb_weight * log phi_rgb + depth_weight * log phi_depth

with |M| the mask area, |M∩Z| the heat under the mask, and err / overlap the summed |rendered - observed|
depth and the pixel count over the pixels of M whose heat exceeds ``heat_threshold`` and whose depth is
observed (> 0). |Z| (``heat_total``) is precomputed once per frame. eps is ``iou_eps`` for a part whose
|Z| is below ``iou_eps`` (undetected: IoU = eps / (|M| + eps), 1 when nothing of it is visible) and 0 for
the others. With depth and ``occlusion_margin`` > 0, M is the visible mask: a rendered pixel whose observed
depth is more than the margin in front of the rendered surface is occluded there and counts in none of the
sums.

Design:

- Launch ``wp.launch_tiled(kernel, dim=(n_parts, n_cap), block_dim=B)``: one block per particle (on the CPU
  B = 1, and ``wbp.unary`` splits the particles into slices launched from host threads). Every lane
  computes the particle's pixel box (cheap, redundant), then the B lanes stride over the particle's rays and
  each keeps four running sums in registers. ``wp.tile_sum`` reduces them across the block in a fixed order
  (deterministic for a given B and device, no atomics) and lane 0 writes the log unary and the sums. No image
  is ever written.
- Pixel box: the smaller of two conservative boxes, both clipped to the image, as [u0, u1) x [v0, v1) holding
  every pixel that touches the projected region:
  - the box of the 8 projected corners of the part's axis-aligned bounding box (part frame, ``part_bbox``).
    The mesh lies inside that convex box, so its image lies inside the corners' convex hull. When a corner
    reaches z <= ``NEAR`` the projection is unbounded and this box is the whole image;
  - the box of the bounding sphere (centre X·c, radius r), which projects to an ellipse whose exact bounding
    box follows from the planes through the camera tangent to the sphere: along x they are x = t z with
    t = (x z ± r sqrt(x² + z² - r²)) / (z² - r²), likewise along y. A sphere that reaches z <= ``NEAR`` gives
    the whole image, one entirely at z <= ``NEAR`` (behind the camera) an empty box.
  For long thin parts the corner box is the tight one (a 30 cm x 6 mm bar lying along the image x axis gets
  a box ~10x smaller than its sphere's); for round parts the sphere's can be. An empty box casts no rays.
- Ray cap: with S = ``max_rays`` > 0 and a box wider or taller than S, the box is split into kx x ky cells and
  one ray is cast per cell, so that about S x S rays fall on the part's projected bounding box (not on its
  pixel box: a thin part lying diagonally fills a few percent of its pixel box, and a cap on the box's cells
  left it only a few dozen rays). With A the image area [px²] of the bounding box (its orthographic shadow
  along the ray to its centre, ``box_image_area``) and k = ceil(sqrt(A) / S):
  kx = min(k, ceil(box_w / S)) and ky = min(k, ceil(box_h / S)) (box_w / kx >= S / 2 cells along x where
  box_w > S, likewise y; an axis of at most S pixels is sampled at every pixel); when one of them is cut
  below k the other grows to ceil(A / (S² k_cut)) so that kx ky >= A / S² still holds, unless that one is
  cut by its own axis too (a box within about 3 S on both axes, whose A can exceed its pixel area): its cells
  then number at most S² all the same (at most S along each axis). Each stride is at least
  ceil(extent / (4 S)), which bounds the cells scanned per particle by (4 S)². A box within S x S pixels, or
  S = 0, has kx = ky = 1. One ray per cell goes through the centre pixel of the part of the cell inside the
  box (pixel ``start + extent // 2`` along each axis; border cells are cut by the box), and weighs as many
  pixels as that part of the cell holds (kx * ky inside, fewer at the border). The heatmap and depth are
  read at that pixel. With kx = ky = 1 every pixel of the box is cast once with weight 1, so the unary is
  exact.
- Jittered cells (``ray_jitter``): the centre pixel of a cell is a lattice locked to the particle's box, so
  its error is a fixed function of the pose (a thin diagonal part can be off by a few hundredths of IoU at
  S = 32, always the same way at that pose). With ``ray_jitter`` each cell instead casts through a pixel
  drawn uniformly from the part of the cell inside the box, by a stateless hash of (seed[0], part,
  particle, cell) (``hash_u32``; the particle index plus ``particle_offset``, so that a launch split into
  particle slices draws what one launch would): every sum is then an unbiased estimate of its exact value
  (stratified sampling), and the error is noise that changes with the device seed, i.e. every iteration.
  Cells of one pixel are cast as without it, so the exact case stays exact.
- Rays: the ray through pixel (u, v) has camera direction d = ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1),
  with (cx, cy) in pixel-area coordinates (an OpenCV K's plus half a pixel, ``wbp.geometry``).
  Because d has unit z and rigid transforms keep the ray parameter, the hit parameter t of
  ``wp.mesh_query_ray`` in the part frame is the camera-frame depth z of the hit. Only the part's own mesh is
  cast (no occlusion between parts). In the part frame each ray is first clipped against the (padded)
  bounding box by a slab test (``ray_box_far``): a ray that misses it skips the BVH (most of the cells of a
  diagonal part), and the BVH search stops where the ray leaves the box. The slab test is exact for the box,
  so it culls no hit; measured on CPU it was faster than the bounding-sphere test it replaced, and than both.
- ``use_depth`` is a static specialisation (``make_unary_kernel``): without it the kernel reads no depth,
  uses the cheaper any-hit query, reports zero depth sums and leaves out the depth term.
"""

import functools

import warp as wp

from .common import hash_u32

NEAR = wp.constant(1.0e-3)
"""Near plane [m]: a bounding sphere or box corner reaching z <= NEAR is not projected (whole image)."""

RADIUS_PAD_REL = wp.constant(1.0e-4)
"""Relative padding of bounding-sphere radii and box half-diagonals, so float32 rounding never culls a hit."""

RADIUS_PAD_ABS = wp.constant(1.0e-6)
"""Absolute padding [m] of bounding-sphere radii and bounding boxes."""

JITTER_SALT = wp.constant(wp.uint32(0x6A09E667))
"""Mixed into the seed of the cell jitter, so its stream differs from any other hash of the same seed."""

SCAN_FACTOR = wp.constant(4)
"""Strides are at least ceil(extent / (SCAN_FACTOR * S)): at most (SCAN_FACTOR * S)² cells per particle."""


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
def corner_pixel_box(
    pose: wp.transform,
    lo: wp.vec3,
    hi: wp.vec3,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
) -> wp.vec4i:
    """Pixel box (u0, v0, u1, v1), half-open, of the 8 projected corners of the part-frame box [lo, hi] placed
    by camera-from-part ``pose``, clipped to the image; the whole image when a corner reaches z <= NEAR."""
    c = wp.transform_point(pose, 0.5 * (lo + hi))
    h = 0.5 * (hi - lo)
    q = wp.transform_get_rotation(pose)
    ax = wp.quat_rotate(q, wp.vec3(h[0], 0.0, 0.0))
    ay = wp.quat_rotate(q, wp.vec3(0.0, h[1], 0.0))
    az = wp.quat_rotate(q, wp.vec3(0.0, 0.0, h[2]))
    if c[2] - wp.abs(ax[2]) - wp.abs(ay[2]) - wp.abs(az[2]) <= NEAR:
        return wp.vec4i(0, 0, width, height)
    umin = float(1.0e30)
    umax = float(-1.0e30)
    vmin = float(1.0e30)
    vmax = float(-1.0e30)
    for corner in range(8):
        p = c - ax - ay - az
        if corner & 1:
            p = p + 2.0 * ax
        if corner & 2:
            p = p + 2.0 * ay
        if corner & 4:
            p = p + 2.0 * az
        inv_z = 1.0 / p[2]
        umin = wp.min(umin, p[0] * inv_z)
        umax = wp.max(umax, p[0] * inv_z)
        vmin = wp.min(vmin, p[1] * inv_z)
        vmax = wp.max(vmax, p[1] * inv_z)
    # Clamp before the float -> int conversion: a corner just in front of the near plane projects far out.
    wf = float(width)
    hf = float(height)
    u0 = wp.max(int(wp.floor(wp.clamp(fx * umin + cx, -1.0, wf + 1.0))), 0)
    u1 = wp.min(int(wp.ceil(wp.clamp(fx * umax + cx, -1.0, wf + 1.0))), width)
    v0 = wp.max(int(wp.floor(wp.clamp(fy * vmin + cy, -1.0, hf + 1.0))), 0)
    v1 = wp.min(int(wp.ceil(wp.clamp(fy * vmax + cy, -1.0, hf + 1.0))), height)
    return wp.vec4i(u0, v0, u1, v1)


@wp.func
def box_image_area(pose: wp.transform, lo: wp.vec3, hi: wp.vec3, fx: float, fy: float) -> float:
    """Approximate image area [px²] of the part-frame box [lo, hi] placed by ``pose``: its orthographic shadow
    along the ray to its centre, scaled to the image plane at that ray; 1e30 for a centre at z <= NEAR."""
    c = wp.transform_point(pose, 0.5 * (lo + hi))
    if c[2] <= NEAR:
        return 1.0e30
    h = 0.5 * (hi - lo)
    q = wp.transform_get_rotation(pose)
    dist = wp.length(c)
    view = c / dist
    # A convex box's shadow is the sum of its three face areas times |cos| of their normals to the view.
    shadow = 4.0 * (
        h[1] * h[2] * wp.abs(wp.dot(wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0)), view))
        + h[0] * h[2] * wp.abs(wp.dot(wp.quat_rotate(q, wp.vec3(0.0, 1.0, 0.0)), view))
        + h[0] * h[1] * wp.abs(wp.dot(wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0)), view))
    )
    # Area perpendicular to the view at distance dist -> image plane z = 1: / dist², / cos³ of the view.
    return fx * fy * shadow * dist / (c[2] * c[2] * c[2])


@wp.func
def axis_stride(extent: int, n: int) -> int:
    """Smallest stride that covers ``extent`` pixels with at most ``n`` cells: max(1, ceil(extent / n))."""
    return wp.max(1, (extent + n - 1) // n)


@wp.func
def ray_strides(box_w: int, box_h: int, image_area: float, max_rays: int) -> wp.vec2i:
    """Pixel strides (kx, ky) of the ray cells (module docstring, "Ray cap"); (1, 1) when max_rays is 0 or the
    box is within max_rays x max_rays pixels."""
    if max_rays <= 0 or (box_w <= max_rays and box_h <= max_rays):
        return wp.vec2i(1, 1)
    s2 = float(max_rays * max_rays)
    # Clamp before the float -> int conversion; a stride beyond the box extent changes nothing.
    k = wp.max(int(wp.ceil(wp.min(wp.sqrt(image_area / s2), float(wp.max(box_w, box_h))))), 1)
    kx = wp.min(k, axis_stride(box_w, max_rays))
    ky = wp.min(k, axis_stride(box_h, max_rays))
    # An axis cut below k (a thin box) hands its share of the budget to the other axis.
    if kx < ky:
        ky = wp.max(ky, int(wp.ceil(wp.min(image_area / (s2 * float(kx)), float(box_h)))))
    elif ky < kx:
        kx = wp.max(kx, int(wp.ceil(wp.min(image_area / (s2 * float(ky)), float(box_w)))))
    kx = wp.max(kx, axis_stride(box_w, SCAN_FACTOR * max_rays))
    ky = wp.max(ky, axis_stride(box_h, SCAN_FACTOR * max_rays))
    return wp.vec2i(kx, ky)


@wp.func
def ray_box_far(origin: wp.vec3, d: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> float:
    """Ray parameter where the ray ``origin + t d`` leaves the box [lo, hi], or -1 when it meets no point of
    the box at t >= 0 (slab test)."""
    t_near = float(0.0)
    t_far = float(1.0e30)
    for j in range(3):
        if wp.abs(d[j]) < 1.0e-12:
            # Parallel to this slab: inside it for every t, or never (avoids 0 * inf).
            if origin[j] < lo[j] or origin[j] > hi[j]:
                t_far = -1.0
        else:
            inv = 1.0 / d[j]
            t0 = (lo[j] - origin[j]) * inv
            t1 = (hi[j] - origin[j]) * inv
            t_near = wp.max(t_near, wp.min(t0, t1))
            t_far = wp.min(t_far, wp.max(t0, t1))
    if t_far < t_near:
        return -1.0
    return t_far


@functools.cache
def make_unary_kernel(use_depth: bool, tiled: bool = True):
    """The unary kernel, specialised on whether the depth term is computed and on the block reduction.

    Launch with ``wp.launch_tiled(kernel, dim=(n_parts, n_cap), block_dim=B)``; any B works for the tiled
    kernel (on CPU Warp runs B = 1 unless ``wp.config.enable_cpu_blocks`` is set), B = 1 for the other.

    Args:
        use_depth: Compute the depth sums and add the depth term; False reads no depth image.
        tiled: Reduce the lanes' sums with ``wp.tile_sum``. False (block_dim 1 only) keeps the one lane's
            sums and uses no tile: Warp's CPU backend keeps tile storage in one arena per process, so only
            tile-free launches may run on several host threads at once (``wbp.parallel``).

    Returns:
        The Warp kernel.
    """

    @wp.kernel(enable_backward=False, module="unique")
    def unary(
        # Data in:
        mesh_ids: wp.array(dtype=wp.uint64),
        part_center: wp.array(dtype=wp.vec3),
        part_radius: wp.array(dtype=float),
        part_bbox: wp.array2d(dtype=wp.vec3),
        poses: wp.array2d(dtype=wp.transform),
        heatmaps: wp.array3d(dtype=float),
        heat_total: wp.array(dtype=float),
        depth: wp.array2d(dtype=float),
        seed: wp.array(dtype=int),
        particle_offset: int,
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
        iou_eps: float,
        occlusion_margin: float,
        ray_jitter: int,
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
        lo = part_bbox[s, 0]
        hi = part_bbox[s, 1]
        pad = wp.vec3(RADIUS_PAD_REL * 0.5 * wp.length(hi - lo) + RADIUS_PAD_ABS)
        lo = lo - pad
        hi = hi + pad
        ball = sphere_pixel_box(centre, radius, fx, fy, cx, cy, width, height)
        corners = corner_pixel_box(pose, lo, hi, fx, fy, cx, cy, width, height)
        u0 = wp.max(ball[0], corners[0])
        v0 = wp.max(ball[1], corners[1])
        box_w = wp.max(wp.min(ball[2], corners[2]) - u0, 0)
        box_h = wp.max(wp.min(ball[3], corners[3]) - v0, 0)
        image_area = float(0.0)
        if max_rays > 0 and (box_w > max_rays or box_h > max_rays):
            image_area = box_image_area(pose, lo, hi, fx, fy)
        k = ray_strides(box_w, box_h, image_area, max_rays)
        kx = k[0]
        ky = k[1]
        n_cols = (box_w + kx - 1) // kx
        n_rays = n_cols * ((box_h + ky - 1) // ky)

        # Per-particle hash of the cell jitter; each cell mixes in its index.
        particle_hash = wp.uint32(0)
        if ray_jitter != 0:
            particle_hash = hash_u32(hash_u32(wp.uint32(seed[0]) ^ JITTER_SALT) ^ wp.uint32(s))
            particle_hash = hash_u32(particle_hash ^ wp.uint32(i + particle_offset))

        inv = wp.transform_inverse(pose)
        origin = wp.transform_get_translation(inv)
        mesh = mesh_ids[s]

        area = float(0.0)
        heat = float(0.0)
        err = float(0.0)
        overlap = float(0.0)
        for r in range(lane, n_rays, wp.block_dim()):
            row = r // n_cols
            col = r - row * n_cols
            us = u0 + col * kx
            vs = v0 + row * ky
            cell_w = wp.min(kx, u0 + box_w - us)
            cell_h = wp.min(ky, v0 + box_h - vs)
            u = us + cell_w // 2
            v = vs + cell_h // 2
            if ray_jitter != 0 and cell_w * cell_h > 1:
                h = hash_u32(particle_hash ^ wp.uint32(r))
                u = us + int(h % wp.uint32(cell_w))
                v = vs + int(hash_u32(h) % wp.uint32(cell_h))
            d = wp.vec3((float(u) + 0.5 - cx) / fx, (float(v) + 0.5 - cy) / fy, 1.0)
            d_part = wp.transform_vector(inv, d)
            # Rays have unit camera z, so t is the camera depth; nothing of the part lies beyond t_max.
            t_max = ray_box_far(origin, d_part, lo, hi)
            if t_max < 0.0:
                continue
            w = float(cell_w * cell_h)
            if wp.static(use_depth):
                q = wp.mesh_query_ray(mesh, origin, d_part, t_max)
                if q.result:
                    z_obs = depth[v, u]
                    # A surface observed in front of the part by more than the margin hides it here.
                    if occlusion_margin <= 0.0 or z_obs <= 0.0 or z_obs >= q.t - occlusion_margin:
                        z_heat = heatmaps[s, v, u]
                        area += w
                        heat += w * z_heat
                        if z_heat > heat_threshold and z_obs > 0.0:
                            overlap += w
                            err += w * wp.abs(q.t - z_obs)
            else:
                if wp.mesh_query_ray_anyhit(mesh, origin, d_part, t_max):
                    area += w
                    heat += w * heatmaps[s, v, u]

        sums = wp.vec4(area, heat, err, overlap)
        if wp.static(tiled):
            # Cooperative: every lane reaches the reduction (no early return above).
            sums = wp.tile_sum(wp.tile(sums, preserve_type=True))[0]
        if lane == 0:
            eps = float(0.0)
            if heat_total[s] < iou_eps:  # undetected part: it scores best where nothing of it is visible
                eps = iou_eps
            union = sums[0] + heat_total[s] - sums[1] + eps
            iou = float(0.0)
            if union > 0.0:
                iou = (sums[1] + eps) / union
            log_u = rgb_weight * wp.log(wp.max(iou, iou_floor))
            if wp.static(use_depth):
                mean_err = depth_max_error
                if sums[3] > 0.0:
                    mean_err = sums[2] / sums[3]
                log_u -= depth_weight * mean_err / depth_sigma
            log_unary_out[s, i] = log_u
            stats_out[s, i] = sums

    return unary
