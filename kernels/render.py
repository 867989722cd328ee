"""Ray-casting RGB-D rendering kernels: depth, mesh label and camera-facing normal per pixel.

Each mesh is a ``wp.Mesh`` (its own BVH) in its own frame, placed by a camera-from-mesh ``wp.transform``. A
pixel's ray is moved into each mesh's frame with the inverse pose and cast with ``wp.mesh_query_ray``; the
nearest hit over all meshes wins. Rigid transforms preserve length, so the hit distance ``t`` along a unit
camera ray is the same number in every frame, and the running nearest ``t`` bounds later queries (BVH nodes
and bounding spheres beyond it are skipped).
"""

import functools

import warp as wp

NO_HIT_T = wp.constant(1.0e10)
"""Ray distance [m] standing for "no hit"; larger than any scene."""

SPHERE_PAD = wp.constant(1.0e-6)
"""Absolute padding [m] on bounding-sphere radii so float32 rounding never culls a grazing hit."""


@wp.func
def pixel_ray(u: float, v: float, fx: float, fy: float, cx: float, cy: float) -> wp.vec3:
    """Unit camera-frame direction of the ray through image point (u, v) (OpenCV pinhole, no skew).

    Pixel (col, row) has its centre at (col + 0.5, row + 0.5).
    """
    return wp.normalize(wp.vec3((u - cx) / fx, (v - cy) / fy, 1.0))


@wp.func
def ray_misses_sphere(centre: wp.vec3, radius: float, d: wp.vec3, t_max: float) -> bool:
    """True when the ray from the camera origin along unit ``d`` cannot meet the ball (camera-frame
    ``centre``, ``radius``) at a distance in [0, t_max)."""
    tc = wp.dot(centre, d)
    r = radius + SPHERE_PAD
    if tc + r < 0.0 or tc - r >= t_max:
        return True
    # Perpendicular offset taken as a vector, not |c|^2 - tc^2, to avoid cancellation for distant spheres.
    off = centre - tc * d
    return wp.dot(off, off) > r * r


@wp.func
def sphere_axis_range(a: float, z: float, r: float, f: float, c: float, size: int) -> wp.vec2i:
    """Pixel indices [lo, hi] along one image axis whose rays may meet a ball (lo > hi: none).

    ``a`` is the ball centre's camera coordinate along the axis (x for columns, y for rows), ``z`` its depth,
    ``r`` its radius, ``f`` and ``c`` the focal length and principal point of the axis, ``size`` the image
    extent. A ray that meets the ball meets, projected onto the (a, z) plane, the disc of radius r about
    (a, z): its angle atan(a' / 1) lies within the disc's tangent angles seen from the origin, theta +-
    alpha, clipped to the forward half-plane. Pixel i has its centre at i + 0.5 (``pixel_ray``); the range
    is widened by a pixel against float32 rounding.
    """
    full = wp.vec2i(0, size - 1)
    dist = wp.sqrt(a * a + z * z)
    if dist <= r * 1.001:
        return full  # the origin lies in (or at the rim of) the disc: every forward ray may meet it
    theta = wp.atan2(a, z)
    alpha = wp.asin(wp.min(r / dist, 1.0)) * 1.001 + 1.0e-6
    lo_ang = theta - alpha
    hi_ang = theta + alpha
    half = 0.5 * wp.pi
    if hi_ang <= -half or lo_ang >= half:
        return wp.vec2i(0, -1)  # behind the camera along this axis
    lo = 0
    hi = size - 1
    if lo_ang > -half + 1.0e-4:
        lo = wp.max(lo, int(wp.floor(f * wp.tan(lo_ang) + c - 0.5)) - 1)
    if hi_ang < half - 1.0e-4:
        hi = wp.min(hi, int(wp.ceil(f * wp.tan(hi_ang) + c - 0.5)) + 1)
    return wp.vec2i(lo, hi)


@wp.kernel(enable_backward=False)
def sphere_rects(
    # Data in:
    poses: wp.array(dtype=wp.transform),
    sphere_centres: wp.array(dtype=wp.vec3),
    sphere_radii: wp.array(dtype=float),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    # Data out:
    rects_out: wp.array(dtype=wp.vec4i),
):
    """Per mesh, the pixel rectangle (col_lo, row_lo, col_hi, row_hi), inclusive, outside which no pixel's
    ray meets its bounding sphere (empty when lo > hi). Launch (n_meshes,)."""
    k = wp.tid()
    c = wp.transform_point(poses[k], sphere_centres[k])
    r = sphere_radii[k] + SPHERE_PAD
    cols = sphere_axis_range(c[0], c[2], r, fx, cx, width)
    rows = sphere_axis_range(c[1], c[2], r, fy, cy, height)
    rects_out[k] = wp.vec4i(cols[0], rows[0], cols[1], rows[1])


@wp.func
def cast_ray_mesh(mesh: wp.uint64, pose: wp.transform, d: wp.vec3, t_max: float):
    """Cast the camera ray along unit ``d`` at one mesh placed by camera-from-mesh ``pose``.

    Returns:
        (t, normal, face): the hit distance [m] (``t_max`` when nothing is hit before it), the camera-frame
        unit face normal as wound in the mesh (not yet flipped towards the camera; zero without a hit) and
        the hit face index (-1 without a hit).
    """
    inv = wp.transform_inverse(pose)
    origin = wp.transform_get_translation(inv)
    q = wp.mesh_query_ray(mesh, origin, wp.transform_vector(inv, d), t_max)
    t = t_max
    n = wp.vec3(0.0)
    face = wp.int32(-1)
    if q.result and q.t < t_max:
        t = q.t
        n = wp.transform_vector(pose, q.normal)
        face = q.face
    return t, n, face


@functools.cache
def make_render_kernel(cull: bool):
    """The RGB-D render kernel, specialised on whether bounding spheres cull meshes per pixel.

    With ``cull``, a mesh is skipped for pixels outside its bounding sphere's pixel rectangle (``rects``, from
    ``sphere_rects``; unread without ``cull``) and then for rays that miss the sphere.

    The kernel runs over (rows, width), launch row r being image row ``row_offset + r * row_stride`` (on the
    CPU each host thread takes every T-th row, ``wbp.parallel``, so that the threads share the rows that
    hold the objects alike), and writes, per pixel, the depth (camera-frame z of the nearest hit,
    0 = none), the index of the mesh hit (-1 = none) and its camera-frame unit normal flipped to face the
    camera (0 = none).
    """

    @wp.kernel(enable_backward=False, module="unique")
    def render_rgbd(
        # Data in:
        mesh_ids: wp.array(dtype=wp.uint64),
        poses: wp.array(dtype=wp.transform),
        sphere_centres: wp.array(dtype=wp.vec3),
        sphere_radii: wp.array(dtype=float),
        rects: wp.array(dtype=wp.vec4i),
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        row_offset: int,
        row_stride: int,
        # Data out:
        depth_out: wp.array2d(dtype=float),
        label_out: wp.array2d(dtype=wp.int32),
        normal_out: wp.array2d(dtype=wp.vec3),
    ):
        row, col = wp.tid()
        row = row_offset + row * row_stride
        d = pixel_ray(float(col) + 0.5, float(row) + 0.5, fx, fy, cx, cy)
        t_best = NO_HIT_T
        label = wp.int32(-1)
        n_best = wp.vec3(0.0)
        for k in range(mesh_ids.shape[0]):
            pose = poses[k]
            skip = False
            if wp.static(cull):
                rc = rects[k]  # the sphere's pixel rectangle (sphere_rects) first: four compares
                if col < rc[0] or col > rc[2] or row < rc[1] or row > rc[3]:
                    skip = True
                else:
                    centre = wp.transform_point(pose, sphere_centres[k])
                    skip = ray_misses_sphere(centre, sphere_radii[k], d, t_best)
            if not skip:
                t, n, face = cast_ray_mesh(mesh_ids[k], pose, d, t_best)
                if face >= 0:
                    t_best = t
                    label = k
                    n_best = n
        if label >= 0:
            if wp.dot(n_best, d) > 0.0:
                n_best = -n_best
            depth_out[row, col] = t_best * d[2]
        else:
            depth_out[row, col] = 0.0
        label_out[row, col] = label
        normal_out[row, col] = n_best

    return render_rgbd
