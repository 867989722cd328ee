"""Warp kernels of point-to-plane ICP: batched closest points on part meshes and per-problem normal equations.

A batch holds many ICP problems (proposals): problem k aligns the mesh ``mesh_ids[k]`` placed at
``poses[k]`` (camera-from-part) to the observed points ``points[start[k] : start[k] + count[k]]`` (camera
frame). ``closest_points`` runs one thread per (problem, point) pair; ``normal_equations`` one thread per
problem, looping over that problem's pairs in order (deterministic, no atomics).
"""

import warp as wp

vec6 = wp.types.vector(length=6, dtype=wp.float32)
mat66 = wp.types.matrix(shape=(6, 6), dtype=wp.float32)


@wp.kernel
def closest_points(
    # Data in:
    mesh_ids: wp.array(dtype=wp.uint64),
    poses: wp.array(dtype=wp.transform),
    points: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    max_dist: float,
    # Data out:
    closest_out: wp.array2d(dtype=wp.vec3),
    normal_out: wp.array2d(dtype=wp.vec3),
    dist_out: wp.array2d(dtype=wp.float32),
):
    """Closest point and face normal (camera frame) on problem k's posed mesh to each of its points.

    Launch dim (n_problems, max_count). ``dist_out`` is the distance [m], or -1 where the point has no
    surface within ``max_dist`` (or lies past ``count[k]``).
    """
    k, i = wp.tid()
    if i >= count[k]:
        dist_out[k, i] = -1.0
        return
    pose = poses[k]
    p_cam = points[start[k] + i]
    p = wp.transform_point(wp.transform_inverse(pose), p_cam)
    q = wp.mesh_query_point_no_sign(mesh_ids[k], p, max_dist)
    if not q.result:
        dist_out[k, i] = -1.0
        return
    c = wp.mesh_eval_position(mesh_ids[k], q.face, q.u, q.v)
    n = wp.mesh_eval_face_normal(mesh_ids[k], q.face)
    c_cam = wp.transform_point(pose, c)
    closest_out[k, i] = c_cam
    normal_out[k, i] = wp.transform_vector(pose, n)
    dist_out[k, i] = wp.length(c_cam - p_cam)


@wp.kernel
def normal_equations(
    # Data in:
    poses: wp.array(dtype=wp.transform),
    points: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    closest: wp.array2d(dtype=wp.vec3),
    normal: wp.array2d(dtype=wp.vec3),
    dist: wp.array2d(dtype=wp.float32),
    inlier_dist: float,
    # Data out:
    A_out: wp.array(dtype=mat66),
    b_out: wp.array(dtype=vec6),
    stats_out: wp.array2d(dtype=wp.float32),
):
    """Point-to-plane normal equations A x = b of each problem, for a small motion about the part origin.

    The mesh moves by x = (omega, t): q -> c + R(omega)(q - c) + t with c the pose's translation, so the
    residual of a pair is r = (q - p) . n and its Jacobian J = [(q - c) x n, n]; A = sum J^T J and
    b = -sum J^T r over the pairs found (``dist >= 0``). Centring on c keeps A well conditioned.
    ``stats_out[k]`` = (pairs used, inliers within ``inlier_dist``, sum of squared inlier distances).
    """
    k = wp.tid()
    c = wp.transform_get_translation(poses[k])
    A = mat66()
    b = vec6()
    used = float(0.0)
    inl = float(0.0)
    sq = float(0.0)
    for i in range(count[k]):
        d = dist[k, i]
        if d >= 0.0:
            q = closest[k, i]
            n = normal[k, i]
            p = points[start[k] + i]
            r = wp.dot(q - p, n)
            w = wp.cross(q - c, n)
            J = vec6(w[0], w[1], w[2], n[0], n[1], n[2])
            A += wp.outer(J, J)
            b -= J * r
            used += 1.0
            if d < inlier_dist:
                inl += 1.0
                sq += d * d
    A_out[k] = A
    b_out[k] = b
    stats_out[k, 0] = used
    stats_out[k, 1] = inl
    stats_out[k, 2] = sq
