"""Shared types of wbp: joint types, the solver configuration and the errors raised on bad input."""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

TRACE_POINTS = 300
"""Particles per part and recorded iteration in a Rerun trace, by default (an even subsample)."""


class JointType(enum.IntEnum):
    """Joint types of the MRF edges (URDF joint types wbp supports).

    The integer values are the ones the Warp kernels read from ``joint_type`` arrays.
    """

    FIXED = 0
    REVOLUTE = 1
    CONTINUOUS = 2
    PRISMATIC = 3


class WbpError(Exception):
    """Base class of the errors wbp raises on bad input; the CLI prints them on one line."""


class ModelError(WbpError):
    """An object model (URDF or mesh) could not be loaded; the message names the file."""


class SceneError(WbpError):
    """A scene folder is malformed; the message names the file and what is wrong."""


class ConfigError(WbpError, ValueError):
    """A Config field is out of its range; the message names the field and the value."""


class SceneWarning(UserWarning):
    """Input that reads but is unlikely to be right, or an estimate whose parts break their joints
    (``wbp.checks``; issued by ``wbp.localize.localize``)."""


@dataclasses.dataclass
class Config:
    """Every number of the method; defaults are the paper's (MP+RGB-D, 300 particles, 100 iterations).

    Six defaults go beyond the paper, chosen on measured accuracy (benchmarks/ACCURACY.md):
    ``init_oversample`` = 10, ``init_axis_frac`` = 0.8, ``flip_prob`` = 0.02, ``depth_sigma`` = 2 cm,
    ``occlusion_margin`` = 3 cm and ``object_flip_every`` = 3. ``init_oversample=1, init_axis_frac=0,
    flip_prob=0, occlusion_margin=0, object_flip_every=0`` with ``depth_sigma=0.01`` gives the paper's method
    with wbp's ray cap (``max_rays`` = 32 subsamples each particle's rendered box; add ``max_rays=0`` to cast
    a ray through every pixel of it).
    """

    # Particles and iterations.
    n_particles: int = 300
    """Particles per part N (before augmentation)."""
    n_iterations: int = 100
    """NBP iterations run by ``Solver.run()`` when no count is given."""
    seed: int = 0
    """Seed of every random number the solver draws, in [0, 2**30]."""

    # Ablation switches.
    use_messages: bool = True
    """Multiply in the pairwise messages; False gives the Parts-PF baseline (independent particle filters)."""
    use_depth: bool = True
    """Include the depth term of the unary; False gives the MP+RGB variant."""
    use_augmentation: bool = False
    """Grow each particle set to alpha * N with proposals before reweighting (MP+RGB-D+Aug)."""

    # Unary.
    rgb_weight: float = 1.0
    """Weight of log phi_rgb (log soft IoU) in the log unary."""
    depth_weight: float = 1.0
    """Weight of log phi_depth in the log unary (ignored when use_depth is False)."""
    depth_sigma: float = 0.02
    """Depth error scale [m]: log phi_depth = -mean|rendered - observed| / depth_sigma."""
    depth_max_error: float = 0.05
    """Mean depth error [m] assigned when the rendered mask and the masked depth do not overlap."""
    heat_threshold: float = 0.5
    """Heatmap value above which a pixel's depth belongs to the part's masked depth observation."""
    iou_floor: float = 1e-4
    """IoU below this is clamped to it before the log, so empty overlaps stay finite."""
    iou_eps: float = 0.0
    """Undetected parts [px]: a part whose heatmap sums to less than this scores IoU = eps / (|M| + eps)
    with eps = iou_eps, 1 where nothing of it is visible, lower the more of it shows (0: the plain IoU, which
    is 0 for every pose of such a part). Parts with more heat keep the plain IoU."""
    occlusion_margin: float = 0.03
    """With depth: a rendered pixel whose observed depth lies more than this [m] in front of the rendered
    surface is taken as occluded and left out of |M|, |M∩Z| and the depth error (0: the paper's unary,
    which compares the whole rendered mask; benchmarks/ACCURACY.md has the measurement)."""
    max_rays: int = 32
    """S: about S x S rays fall on the part's projected box per particle (per-particle pixel strides), with at
    most (4 S)^2 cells scanned; a box within S x S pixels, or S = 0, casts every pixel (exact)."""
    ray_jitter: bool = False
    """Cast each ray cell through a pixel drawn at random within it, afresh every iteration, instead of its
    centre pixel: the capped sums become unbiased, their error noise instead of a fixed function of the pose
    (False: the centre pixel; one-pixel cells, and so the exact case, are the same either way). Measured
    worse on the CPU benchmark sample (+0.16 ± 0.08 cm mean ADD, benchmarks/ACCURACY.md), hence off."""

    # Pairwise.
    sigma_t: float = 0.01
    """Translation scale [m] of the pairwise error: log psi = -(d_t / sigma_t + d_r / sigma_r)."""
    sigma_r: float = 0.1
    """Rotation scale [rad] of the pairwise error."""
    message_particles: int = 0
    """M: sender particles per message, drawn by weight; 0 uses every sender particle (M = N)."""

    # Diffusion.
    diffuse_pos: float = 0.01
    """Standard deviation [m] of the position noise added after resampling."""
    diffuse_rot: float = 0.1
    """Standard deviation [rad] of the axis-angle rotation noise added after resampling."""
    anneal: float = 0.97
    """Per-iteration factor on the diffusion noise (1.0 keeps it constant)."""
    diffuse_min_scale: float = 0.1
    """Lower bound of the annealed noise scale, as a fraction of the initial noise."""
    flip_prob: float = 0.02
    """Probability per particle and iteration of a mirror move: a turn by pi about a random part axis
    (0 = the paper's diffusion only)."""

    object_flip_every: int = 3
    """Every this many iterations, turn each object as a whole (by pi, or by object_flip_roll) where that
    explains the image better: the candidate turns of its estimate and jittered copies of the estimate itself
    (wbp.kernels.object_flip) are scored by the summed unary of its parts, the best of each is refined by
    object_flip_refine rounds of local search and, if the turn then beats the estimate's best by more than
    object_flip_margin, it is applied to all of the object's particles (else, with object_flip_settle, the
    estimate's best is) (0 = off, the paper's; off without messages, i.e. for Parts-PF)."""
    object_flip_margin: float = 0.0
    """Summed log phi by which the best turn must beat the best stay (the estimate, searched alike) to be
    taken (negative: turns that score up to that much worse are taken too)."""
    object_flip_refine: int = 3
    """Rounds of local search on each object's best turn and on its best stay before they are compared (each
    round samples object_flip_refine_samples rigid motions around each at half the last round's scale)."""
    object_flip_refine_samples: int = 16
    """Samples per refinement round and track."""
    object_flip_settle: bool = True
    """Where no turn is taken, move the object's particles by its refined stay if that scores higher than
    the estimate (a whole-object local move; False: only turns move them)."""
    object_flip_jitter: int = 8
    """Copies of the estimate and of each of its turns (object_flip_top) scored: the exact one and
    jitter - 1 randomly perturbed ones."""
    object_flip_top: int = 0
    """The exact turns of each object's estimate are scored first; where this is > 0 only that many of the
    best get jittered copies, else every turn does. 4 makes a flip call cheaper (on the Intel Xeon CPU
    the clamp's 61 -> 45 ms, the eight tools' 254 -> 231 ms against the default's coarse look;
    benchmarks/results/object_flip.json) but lost 5 of 196 instances of the full CPU benchmark and gained
    none (pass rate 0.969 -> 0.944): the turns that rescue a tool often score poorly until jittered
    (benchmarks/NOTES.md)."""
    object_flip_coarse_rays: int = 16
    """Ray cap S of a coarse first look at the object flips' candidates (0: none, they are scored at
    max_rays): with S > 0 every candidate is scored at S, then the estimate and its copies and each object's
    object_flip_rescore best turn candidates are scored again at max_rays, and the choice and refinement
    use those scores (a cap at or above max_rays is no coarser: one look). At 16 the candidates cost 2.4x
    less on the CPU, and on the full CPU benchmark 194 of 196 MP+RGB-D results were bitwise those of one
    look at max_rays (the winner is nearly always among the coarse look's best 8; benchmarks/NOTES.md)."""
    object_flip_rescore: int = 8
    """Turn candidates per object rescored at max_rays after the coarse look (object_flip_coarse_rays)."""
    object_flip_jitter_pos: float = 0.01
    """Position std [m] of the perturbation of the jittered copies."""
    object_flip_jitter_rot: float = 0.15
    """Rotation std [rad] of the perturbation of the jittered copies (about the turned object's centre)."""
    object_flip_roll: float = 0.5
    """Angle [rad] of six more whole-object candidate turns, +- this about each axis of the object's root
    part through the object's centre (a tool lying rolled about its long axis, which turns by pi do not
    reach; axes it is nearly symmetric about are left out, object_flip_roll_symmetry); 0 = none. MP+RGB-D on
    the full benchmark at the paper's settings (CPU): pass rate 0.949 -> 0.969, every tool class at 0.90 or
    more (benchmarks/ACCURACY.md)."""
    object_flip_roll_symmetry: float = 0.5
    """Roll turns about an axis are left out for an object that nearly maps onto itself under them (a
    flashlight or a screwdriver about its long axis: the image cannot tell them apart): where 90 % of its
    surface points, turned, lie within this fraction of the mean distance they moved from its surface
    (``wbp.object_flip.roll_symmetry``: the eight tools give 0.01 and 0.30 about those axes, 0.94 or more
    about every other; 0 keeps every axis)."""

    # Augmentation (paper: alpha = 1.5, 5% unary, pairwise share +10% every 5 iterations up to 90%).
    alpha: float = 1.5
    """Augmented particle set size as a multiple of N."""
    aug_unary: float = 0.05
    """Fraction of augmented particles drawn from the unary proposal."""
    aug_pair_step: float = 0.10
    """Increase of the pairwise fraction every aug_pair_every iterations."""
    aug_pair_every: int = 5
    """Iterations between increases of the pairwise fraction."""
    aug_pair_max: float = 0.90
    """Upper bound of the pairwise fraction."""
    aug_rand_pos: float = 0.02
    """Standard deviation [m] of the random proposal's position noise."""
    aug_rand_rot: float = 0.3
    """Standard deviation [rad] of the random proposal's rotation noise."""
    aug_axis_frac: float = 0.0
    """Share of the augmentation's unary proposals that are axis proposals (as ``init_axis_frac`` describes
    for the initialisation, with the same ``init_axis_ratio``); 0 = the paper's uniform orientations. 0.8
    measured worse on MP+RGB-D+Aug (+0.13 ± 0.06 cm mean ADD over 374 CPU benchmark instances,
    benchmarks/ACCURACY.md), hence 0."""

    # Initialisation.
    init_heat_threshold: float = 0.5
    """Pixels above this heat (with valid depth) seed the initial particle positions."""
    init_oversample: int = 10
    """Draw this many times n_capacity initial particles, score them by the unary, keep n_capacity by
    resampling (1 = the paper's initialisation)."""
    init_max: int = 30_000
    """Cap on the initial draw per part with init_oversample (large N needs no oversampling)."""
    init_coarse_rays: int = 16
    """Ray cap S of the unary that scores the oversampled initial draw (0, or S >= max_rays: max_rays). The
    draw is scored once per frame and only weights its resampling: at 16 against 32 the set-up is 2.5x
    shorter on the CPU (eight-tool scene 4.4 -> 1.7 s), and MP+RGB-D on the full CPU benchmark moved within
    noise (1.04 -> 0.96 cm, -0.08 +- 0.07 paired; benchmarks/ACCURACY.md), Parts-PF too (-0.03 +- 0.19);
    on the reduced CPU run at 320x240 Parts-PF's mean moved 4.86 -> 6.18 cm with it, over 33 instances
    (benchmarks/results/eval_cpu_smoke/)."""
    init_axis_frac: float = 0.8
    """Share of the initial proposals of a part that lay its long axis along the observed one: where the
    part's surface points and its heat pixels back-projected with their depth both have a long principal
    axis (spread along it >= init_axis_ratio times the next), the proposal turns the model axis onto the
    observed axis (either way round, any roll) and puts the part's point centroid on the observed axis line
    at a drawn heat pixel (0 = the paper's uniform orientations)."""
    init_axis_ratio: float = 1.5
    """Elongation (ratio of the two largest principal spreads) a point set needs to have a long axis."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value, kind = getattr(self, f.name), type(f.default)
            if kind is bool:
                ok = isinstance(value, bool | np.bool_)
            elif kind is int:
                ok = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
            else:
                ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(
                    value, bool | np.bool_
                )
                ok = ok and math.isfinite(value)
            if not ok:
                want = {bool: "a bool", int: "an int"}.get(kind, "a finite number")
                raise ConfigError(f"{f.name} must be {want}, got {value!r}")
        for names, lo, hi, lo_open, hi_open in _RANGES:
            for name in names:
                v = getattr(self, name)
                if v < lo or (lo_open and v == lo) or v > hi or (hi_open and v == hi):
                    left, right = "(" if lo_open else "[", ")" if hi_open else "]"
                    raise ConfigError(f"{name} must be in {left}{lo}, {hi}{right}, got {v}")
        if self.n_particles < 1:
            raise ConfigError(f"n_particles must be >= 1, got {self.n_particles}")
        if self.n_iterations < 0:
            raise ConfigError(f"n_iterations must be >= 0, got {self.n_iterations}")
        if self.alpha < 1.0:
            raise ConfigError(f"alpha must be >= 1, got {self.alpha}")
        if self.object_flip_every < 0 or self.object_flip_refine < 0:
            raise ConfigError("object_flip_every and object_flip_refine must be >= 0")
        for name in ("object_flip_jitter", "object_flip_refine_samples"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.object_flip_rescore < 1:
            raise ConfigError(f"object_flip_rescore must be >= 1, got {self.object_flip_rescore}")
        if self.object_flip_top < 0:
            raise ConfigError(f"object_flip_top must be >= 0 (0: every turn), got {self.object_flip_top}")
        if not 0.0 <= self.object_flip_roll < math.pi:
            raise ConfigError(f"object_flip_roll must be in [0, pi), got {self.object_flip_roll}")
        if not 0.0 <= self.object_flip_roll_symmetry <= 1.0:
            raise ConfigError(
                f"object_flip_roll_symmetry must be in [0, 1], got {self.object_flip_roll_symmetry}"
            )
        if not (0.0 <= self.init_axis_frac <= 1.0 and 0.0 <= self.aug_axis_frac <= 1.0):
            raise ConfigError(
                f"init_axis_frac and aug_axis_frac must be in [0, 1], got {self.init_axis_frac} and "
                f"{self.aug_axis_frac}"
            )
        if self.init_axis_ratio < 1.0:
            raise ConfigError(f"init_axis_ratio must be >= 1, got {self.init_axis_ratio}")
        if self.sigma_t <= 0 or self.sigma_r <= 0 or self.depth_sigma <= 0:
            raise ConfigError("sigma_t, sigma_r and depth_sigma must be positive")

    def __setattr__(self, name: str, value) -> None:
        if self.__dict__.get("_locked"):
            raise ConfigError(
                f"this Config is a solver's, fixed at its set-up (its buffers, kernels and CUDA graph follow "
                f"it): {name} cannot change; set up a new Solver with dataclasses.replace(solver.config, "
                f"{name}=...)"
            )
        super().__setattr__(name, value)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_locked", None)  # a copy or an unpickled one is the caller's own to change
        return state

    def locked(self) -> Config:
        """A checked copy whose fields cannot be set (``Solver.config``: a change after the set-up would reach
        some stages and not others)."""
        out = dataclasses.replace(self)
        object.__setattr__(out, "_locked", True)
        return out

    @property
    def n_capacity(self) -> int:
        """Particles per part held in the buffers: alpha * N with augmentation, else N."""
        if not self.use_augmentation:
            return self.n_particles
        return max(self.n_particles, int(round(self.alpha * self.n_particles)))

    def with_overrides(self, items: list[str] | tuple[str, ...]) -> Config:
        """A copy with fields set from ``"name=value"`` strings (the CLI's ``--config``).

        Values parse as the field's type: ``true``/``false`` (or 1/0) for booleans, ints, floats.

        Raises:
            WbpError: An item is not ``name=value``, names no Config field, or its value does not parse or
                is out of range.
        """
        fields = {f.name: f for f in dataclasses.fields(self)}
        changes: dict[str, object] = {}
        for item in items:
            name, sep, text = str(item).partition("=")
            name, text = name.strip(), text.strip()
            if not sep or not name:
                raise WbpError(f"--config {item!r}: expected NAME=VALUE")
            if name not in fields:
                raise WbpError(
                    f"--config {item!r}: Config has no field {name!r}; fields: {', '.join(fields)}"
                )
            kind = type(fields[name].default)  # the field's type, not the current value's (np.bool_, an int)
            try:
                if kind is bool:
                    if text.lower() not in ("true", "false", "1", "0"):
                        raise ValueError("expected true or false")
                    value: object = text.lower() in ("true", "1")
                else:
                    value = kind(text)
            except ValueError as e:
                raise WbpError(f"--config {item!r}: {kind.__name__} value expected ({e})") from None
            changes[name] = value
        try:
            return dataclasses.replace(self, **changes)
        except ValueError as e:
            raise WbpError(f"--config: {e}") from None

    def aug_fractions(self, iteration: int) -> tuple[float, float, float]:
        """Fractions (unary, pairwise, random) of the augmented particles at an iteration (paper schedule)."""
        pair = min(self.aug_pair_max, self.aug_pair_step * (iteration // max(1, self.aug_pair_every)))
        pair = min(pair, 1.0 - self.aug_unary)
        return self.aug_unary, pair, max(0.0, 1.0 - self.aug_unary - pair)


_RANGES: tuple[tuple[tuple[str, ...], float, float, bool, bool], ...] = (
    (
        ("rgb_weight", "depth_weight", "iou_eps", "occlusion_margin", "diffuse_pos", "diffuse_rot"),
        0.0,
        math.inf,
        False,
        False,
    ),
    (
        ("object_flip_jitter_pos", "object_flip_jitter_rot", "aug_rand_pos", "aug_rand_rot"),
        0.0,
        math.inf,
        False,
        False,
    ),
    (("depth_max_error",), 0.0, math.inf, True, False),
    # Heat passes a threshold by exceeding it and heatmaps are at most 1: at 1 no pixel would (no heat at the
    # init, or no depth term), silently.
    (("heat_threshold", "init_heat_threshold"), 0.0, 1.0, False, True),
    (("diffuse_min_scale", "flip_prob"), 0.0, 1.0, False, False),
    (("aug_unary", "aug_pair_step", "aug_pair_max"), 0.0, 1.0, False, False),
    (("iou_floor", "anneal"), 0.0, 1.0, True, False),
    (("message_particles",), 0, math.inf, False, False),
    (("aug_pair_every", "init_oversample", "init_max"), 1, math.inf, False, False),
    # Rays per axis reach the kernels as int32; 2**15 is far past any image.
    (("max_rays", "init_coarse_rays", "object_flip_coarse_rays"), 0, 2**15, False, False),
    (("seed",), 0, 2**30, False, False),  # the device seed is int32 and moves on by one per iteration
)
"""(fields, low, high, low excluded, high excluded): the ranges of the Config fields that
``Config.__post_init__`` does not check one by one."""


@dataclasses.dataclass
class Frame:
    """One RGB-D observation with the per-part heatmaps of every object to localise."""

    rgb: np.ndarray
    """Colour image, shape (H, W, 3), uint8, channels in RGB order (``cv2.imread`` gives BGR: convert it; the
    segmentation network's heatmaps are worthless on BGR, and nothing can tell)."""
    depth: np.ndarray
    """Depth image, shape (H, W), float32, metres; 0 marks a missing measurement."""
    K: np.ndarray
    """Pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], shape (3, 3), float64, OpenCV's convention
    (ROS ``camera_info``, BOP): pixel (u, v) has its centre at (u, v), so the image centre is ((W - 1) / 2,
    (H - 1) / 2)."""
    heatmaps: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    """Heatmap by object name and part name, each shape (H, W), float32 in [0, 1]."""

    def __post_init__(self) -> None:
        # Nested lists (or tuples) become arrays, which ``check`` then judges like any other; an ndarray is
        # kept as it is (the caller's, not copied). A list passed the check and broke the solver's set-up.
        for name in ("rgb", "depth", "K"):
            value = getattr(self, name)
            if isinstance(value, list | tuple):
                setattr(self, name, np.asarray(value))

    @property
    def height(self) -> int:
        """Image height H in pixels."""
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        """Image width W in pixels."""
        return int(self.depth.shape[1])

    def check(self) -> None:
        """Raise ``SceneError`` naming the first field that breaks the documented shapes, types and ranges.

        Catches what would otherwise be used silently: depth as integer units (millimetres) rather than
        metres, NaN or negative depth, heatmaps of another size or in 0..255, a skewed or non-finite K. Input
        of the right types but unlikely values (float millimetres, a K of another resolution) passes here:
        ``wbp.checks.scene_notes`` names it.
        """
        found = self.problem()
        if found:
            field, what = found
            raise SceneError(f"Frame.{field[0]}{''.join(f'[{k!r}]' for k in field[1:])} {what}")

    def problem(self) -> tuple[tuple[str, ...], str] | None:
        """The first field that breaks the documented shapes, types and ranges, and what is wrong with it, or
        None. The field is ``("depth",)``, ``("rgb",)``, ``("K",)`` or ``("heatmaps", object, part)``; what
        is wrong reads after the field's name ("must be float metres, got uint16 ...")."""
        depth = np.asarray(self.depth)
        if depth.ndim != 2 or depth.size == 0:
            return ("depth",), f"must be (H, W), got shape {depth.shape}"
        if not np.issubdtype(depth.dtype, np.floating):
            return ("depth",), (
                f"must be float metres, got {depth.dtype} (a depth image in sensor units needs "
                "depth * depth_scale)"
            )
        bad = int(np.count_nonzero(~np.isfinite(depth)))
        if bad:
            return ("depth",), f"has {bad} NaN/inf values (use 0 for a missing measurement)"
        if float(depth.min()) < 0.0:
            return ("depth",), f"has {int(np.count_nonzero(depth < 0))} negative values"
        H, W = depth.shape
        rgb = np.asarray(self.rgb)
        if rgb.shape != (H, W, 3) or rgb.dtype != np.uint8:
            return ("rgb",), f"must be ({H}, {W}, 3) uint8 like the depth, got {rgb.shape} {rgb.dtype}"
        problem = pinhole_problem(self.K)
        if problem:
            return ("K",), f"is no pinhole matrix: {problem}"
        if not isinstance(self.heatmaps, dict) or not all(
            isinstance(p, dict) for p in self.heatmaps.values()
        ):
            return ("heatmaps",), (
                "must be a dict {object: {part: (H, W) array}}, got "
                + type(self.heatmaps).__name__
                + (
                    ""
                    if not isinstance(self.heatmaps, dict)
                    else " of " + ", ".join(sorted({type(p).__name__ for p in self.heatmaps.values()}))
                )
            )
        for obj, parts in self.heatmaps.items():
            for part, h in parts.items():
                if not isinstance(obj, str) or not isinstance(part, str):
                    return ("heatmaps", obj, part), "is keyed by a non-string: object and part names are str"
                h = np.asarray(h)
                if h.shape != (H, W):
                    return ("heatmaps", obj, part), f"has shape {h.shape}, the depth is ({H}, {W})"
                nan = int(np.count_nonzero(np.isnan(h))) if np.issubdtype(h.dtype, np.floating) else 0
                if nan:
                    return ("heatmaps", obj, part), f"has {nan} NaN values"
                if h.size and not (
                    np.all(np.isfinite(h)) and float(h.min()) >= 0.0 and float(h.max()) <= 1.0
                ):
                    lo, hi = float(np.nanmin(h)), float(np.nanmax(h))
                    return (
                        "heatmaps",
                        obj,
                        part,
                    ), f"must lie in [0, 1] (255 = 1.0 in a PNG), got [{lo}, {hi}]"
        return None


def pinhole_problem(K) -> str | None:
    """What makes ``K`` no pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with finite entries and fx, fy
    > 0 (skew is not modelled), or None."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as e:
        return f"K must be a 3x3 matrix of numbers: {e}"
    if K.shape != (3, 3):
        return f"K must be a 3x3 matrix, got shape {K.shape}"
    if not np.all(np.isfinite(K)):
        return f"K must be finite, got {K.tolist()}"
    pinhole = K[0, 1] == 0 and K[1, 0] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])
    if not (K[0, 0] > 0 and K[1, 1] > 0 and pinhole):
        want = "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (no skew)"
        return f"K is not a pinhole matrix {want}: {K.tolist()}"
    return None


@dataclasses.dataclass
class SceneObject:
    """An object to localise in a scene: its name and the URDF it is an instance of."""

    name: str
    """Object instance name (key of heatmaps, gt and estimates)."""
    urdf: str
    """Path of the object's URDF. ``read_scene`` gives it absolute; a relative one means two things, so
    give it absolute: ``load_scene_models`` reads it against the working directory, ``write_scene`` against
    the folder it writes."""


@dataclasses.dataclass
class Scene:
    """A scene folder in memory (README, "Scene folders"; ``wbp.io.read_scene``)."""

    frame: Frame
    """The observation."""
    objects: list[SceneObject]
    """Objects to localise."""
    gt: dict[str, dict[str, np.ndarray]] | None = None
    """Ground truth: camera-from-part 4x4 by object and part name, when known."""
    depth_scale: float = 0.001
    """Metres per unit of the uint16 depth.png."""
