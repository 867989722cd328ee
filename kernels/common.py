"""Warp functions shared by several kernel modules: joint motions, random rotations, pinhole projection,
integer hashing."""

import warp as wp

# Joint type codes; must match wbp.types.JointType.
JOINT_FIXED = wp.constant(0)
JOINT_REVOLUTE = wp.constant(1)
JOINT_CONTINUOUS = wp.constant(2)
JOINT_PRISMATIC = wp.constant(3)


@wp.func
def joint_motion(joint_type: int, axis: wp.vec3, q: float) -> wp.transform:
    """Motion transform of a joint at value q: rotation about axis (revolute, continuous), translation
    along it (prismatic), identity (fixed)."""
    if joint_type == JOINT_REVOLUTE or joint_type == JOINT_CONTINUOUS:
        return wp.transform(wp.vec3(0.0), wp.quat_from_axis_angle(axis, q))
    if joint_type == JOINT_PRISMATIC:
        return wp.transform(axis * q, wp.quat_identity())
    return wp.transform_identity()


# Warp passes function arguments by value: a function that draws random numbers takes the RNG state and
# returns the advanced state with its result, so the caller's next draw is fresh.


@wp.func
def random_unit_quat(state: wp.uint32):
    """A rotation drawn uniformly from SO(3) (Shoemake's method). Returns (quat, advanced state)."""
    u1 = wp.randf(state)
    u2 = wp.randf(state) * 2.0 * wp.pi
    u3 = wp.randf(state) * 2.0 * wp.pi
    a = wp.sqrt(1.0 - u1)
    b = wp.sqrt(u1)
    return wp.quat(a * wp.sin(u2), a * wp.cos(u2), b * wp.sin(u3), b * wp.cos(u3)), state


@wp.func
def perturb_quat(q: wp.quat, sigma: float, state: wp.uint32):
    """q composed with a rotation whose axis-angle vector is Gaussian with std sigma [rad] per component.

    Returns (unit quat, advanced state)."""
    w = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * sigma
    angle = wp.length(w)
    dq = wp.quat_identity()
    if angle > 1.0e-12:
        dq = wp.quat_from_axis_angle(w / angle, angle)
    return wp.normalize(q * dq), state


@wp.func
def project_point(p: wp.vec3, fx: float, fy: float, cx: float, cy: float) -> wp.vec2:
    """Pixel coordinates (u, v) of a camera-frame point (OpenCV pinhole: x right, y down, z forward)."""
    return wp.vec2(fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy)


@wp.func
def stage_rng(seed: int, stage: int, tid: int) -> wp.uint32:
    """RNG state for thread ``tid`` of a random stage: distinct streams per (device seed, stage, thread).

    ``seed`` is read from a device array that ``advance_seed`` bumps once per iteration, so a captured CUDA
    graph draws fresh numbers on every replay. The mix is computed in uint32, where wrapping is defined (in
    int32 it overflowed past seed ~271,000, undefined in the generated C++); the bits are the same.
    """
    mix = wp.uint32(seed) * wp.uint32(7919) + wp.uint32(stage) * wp.uint32(104729)
    return wp.rand_init(wp.int32(mix), tid)


_MURMUR_C1 = wp.constant(wp.uint32(0x85EBCA6B))
_MURMUR_C2 = wp.constant(wp.uint32(0xC2B2AE35))
# Typed constants: a literal above 2^31 inside a kernel is first emitted as an int32 (a compiler warning).


@wp.func
def hash_u32(x: wp.uint32) -> wp.uint32:
    """Avalanche mix of a 32-bit integer (xor-shift / multiply, the constants of MurmurHash3's finaliser).

    Stateless, so any thread can draw the value of any index without an RNG stream;
    ``benchmarks/bench_iteration.py`` has its NumPy twin (the tests check them equal).
    """
    x = x ^ (x >> wp.uint32(16))
    x = x * _MURMUR_C1
    x = x ^ (x >> wp.uint32(13))
    x = x * _MURMUR_C2
    return x ^ (x >> wp.uint32(16))


@wp.kernel
def advance_seed(seed: wp.array(dtype=int)):
    """One-thread kernel: move the device-side seed to the next iteration's value."""
    seed[0] = seed[0] + 1
