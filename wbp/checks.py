"""Plausibility checks: one-line notes on input that reads but is unlikely to be what it should be (a depth in
the wrong unit, a K of another resolution, a saturated heatmap, heat far from its models' size), and on an
estimate whose parts break their joints. Nothing here raises: ``wbp localize`` prints the notes on stderr,
``wbp.localize.localize`` issues them as ``SceneWarning`` and keeps them in its result, and a ``Solver`` user
can call ``scene_notes`` and ``joint_notes`` alike. Each line starts with the file of a scene folder it is
about (``depth.png: ...``)."""

from __future__ import annotations

import math

import numpy as np

from .io.results import estimate_field
from .types import Config, JointType


def scene_notes(scene, models, config: Config) -> list[str]:
    """Every note on a scene as the solver will see it: its depth and camera, parts without a heatmap,
    objects without any, weak or saturated heatmaps, and heat of the wrong size."""
    return (
        depth_notes(scene)
        + gt_notes(scene, models)
        + model_notes(scene, models)
        + missing_part_heatmaps(scene, models)
        + heatmap_notes(scene, models, config)
    )


def heatmap_notes(scene, models, config: Config) -> list[str]:
    """The notes on the heatmaps as the solver will use them: ``weak_heatmaps`` and ``scale_notes`` (``wbp
    localize`` runs them once the network has filled in the heatmaps a scene lacks)."""
    return weak_heatmaps(scene, config) + scale_notes(scene, models, config)


def missing_part_heatmaps(scene, models) -> list[str]:
    """One line per object with heatmaps for some of its parts but not all: the parts without, which count
    as having no heat (``Solver``). An object with none at all is ``weak_heatmaps``' (``wbp localize`` gives
    it the segmentation network's first)."""
    lines = []
    for o in scene.objects:
        given = scene.frame.heatmaps.get(o.name)
        if not given:
            continue
        missing = [p for p in models[o.name].part_names if p not in given]
        if missing:
            parts = ", ".join(missing)
            lines.append(f"heatmaps/{o.name}: no heatmap for part(s) {parts}; they count as having no heat")
    return lines


SATURATED_SHARE = 0.5
"""A part heatmap above ``init_heat_threshold`` on more than this share of the image gets a note (inverted, or
saturated: no tool fills half the frame)."""


def weak_heatmaps(scene, config: Config) -> list[str]:
    """Notes on heatmaps that are unlikely to be what they should: an object none of whose heatmaps has a
    pixel above ``config.init_heat_threshold`` (its particles start around the image centre; a peak of 1/255
    is named as a 0/1 mask saved as a PNG, heatmaps being 255 = 1.0), and a heatmap above the threshold on
    most of the image (``SATURATED_SHARE``); an object with no heatmap at all. One part without heat is no
    note: a hidden part has none, and it starts through its joints from a neighbour with heat."""
    threshold = config.init_heat_threshold
    lines = []
    for o in scene.objects:
        maps = scene.frame.heatmaps.get(o.name)
        if not maps:
            lines.append(
                f"heatmaps/{o.name}: none: its particles start around the image centre (wbp.seg."
                "learned_heatmaps gives the segmentation network's, as wbp localize does)"
            )
            continue
        peak = max(float(np.max(h, initial=0.0)) for h in maps.values())
        if peak <= threshold:
            hint = ", a 0/1 mask? heatmaps are 255 = 1.0" if 0 < peak <= 1.5 / 255 else ""
            lines.append(
                f"heatmaps/{o.name}: no pixel above init_heat_threshold {threshold} (peak "
                f"{peak:.3g}{hint}); its particles start around the image centre"
            )
            continue
        for part, h in maps.items():
            share = float(np.mean(h > threshold))
            if share > SATURATED_SHARE:
                lines.append(
                    f"heatmaps/{o.name}/{part}.png: above init_heat_threshold {threshold} on "
                    f"{100 * share:.0f} % of the image: an inverted or saturated heatmap? (255: part here)"
                )
    return lines


SCALE_RANGE = (0.4, 3.0)
"""The median over a scene's objects of ``heat_scale`` outside this range gets a note (measured on 48
synthetic scenes of the eight tools at 160x120, uncluttered and cluttered: medians 0.68-1.69)."""
OBJECT_SCALE_RANGE = (0.1, 20.0)
"""An object whose ``heat_scale`` over the scene's median is outside this range gets a note (on those scenes:
0.42-5.84; heat that leaks onto look-alike tools widens it)."""


def heat_scale(scene, model, name: str, threshold: float) -> float | None:
    """How large an object's heat looks against its model: the extent of its heat pixels (above ``threshold``,
    2nd to 98th percentile along x and y, the diagonal) back-projected at their median depth, over the
    diagonal of the model's points at joint values 0. About 1 when depth_scale, K and the mesh units agree;
    a depth in the wrong unit or a mesh in millimetres moves it by the factor. None with under 10 heat
    pixels with depth."""
    maps = scene.frame.heatmaps.get(name)
    if not maps:
        return None
    mask = np.max(np.stack(list(maps.values())), axis=0) > threshold
    depth = scene.frame.depth[mask]
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if depth.size < 10:
        return None
    v, u = np.nonzero(mask)
    extent_px = float(np.hypot(*(np.percentile(a, 98) - np.percentile(a, 2) + 1.0 for a in (u, v))))
    K = scene.frame.K
    extent_m = extent_px * float(np.median(depth)) / float(np.sqrt(K[0, 0] * K[1, 1]))
    size = model_size(model)
    return extent_m / size if size > 0 else None


def model_size(model) -> float:
    """The diagonal of a model's points at joint values 0 (2nd to 98th percentile per axis) [model units]."""
    poses = model.part_poses(np.eye(4))
    points = np.concatenate([p.points @ poses[p.name][:3, :3].T + poses[p.name][:3, 3] for p in model.parts])
    return float(np.linalg.norm(np.percentile(points, 98, axis=0) - np.percentile(points, 2, axis=0)))


PRISMATIC_RANGE_NOTE = 5.0
"""A prismatic joint whose range exceeds this many times its model's size (``model_size``) gets a note: a
slide longer than the tool is likely in millimetres (the bundled clamp's slide is 0.6 of its size)."""


def model_notes(scene, models) -> list[str]:
    """Notes on joint limits that read but are likely in the wrong unit (URDF limits are radians and metres):
    a revolute joint whose range exceeds a turn (degrees: [-90, 90] would sample every angle, as a continuous
    joint, and report joint values of tens of radians), a prismatic joint whose range exceeds
    ``PRISMATIC_RANGE_NOTE`` times its tool (millimetres: particles spread along metres of slide), and a
    moving joint of range 0 (locked: a URDF <limit> without lower and upper)."""
    lines = []
    for o in scene.objects:
        model = models[o.name]
        for j in model.joints:
            span, limits = j.upper - j.lower, f"[{j.lower:g}, {j.upper:g}]"
            at = f"objects.json: {o.name}'s URDF: joint {j.name}"
            if j.type == JointType.REVOLUTE and span > 2.0 * math.pi + 1e-6:
                as_rad = ", ".join(f"{math.radians(v):.3f}" for v in (j.lower, j.upper))
                lines.append(
                    f"{at} has limits {limits}, more than a turn; URDF limits are radians (read as degrees "
                    f"they would be [{as_rad}])"
                )
            elif j.type in (JointType.REVOLUTE, JointType.PRISMATIC) and span == 0.0:
                lines.append(
                    f"{at} has limits {limits}: it cannot move (a <limit> without lower and upper reads "
                    "as 0, 0); make it fixed or give its range"
                )
            elif j.type == JointType.PRISMATIC and span > PRISMATIC_RANGE_NOTE * (size := model_size(model)):
                lines.append(
                    f"{at} slides {span:g} (limits {limits}), {span / size:.0f} times the size of its model; "
                    f"URDF limits are metres (read as millimetres: [{j.lower / 1000:g}, {j.upper / 1000:g}])"
                )
    return lines


def scale_notes(scene, models, config: Config) -> list[str]:
    """Notes when the objects' heat, back-projected at the observed depth, is far larger or smaller than their
    models (``heat_scale``): one for the scene when the median over its objects is out of ``SCALE_RANGE``
    (a depth_scale or K off by a factor moves every object), and one per object that differs from that
    median by a factor out of ``OBJECT_SCALE_RANGE`` (a mesh in millimetres moves only its own)."""
    threshold = config.init_heat_threshold
    scales = {o.name: heat_scale(scene, models[o.name], o.name, threshold) for o in scene.objects}
    scales = {name: r for name, r in scales.items() if r is not None}
    if not scales:
        return []
    median = float(np.median(list(scales.values())))
    notes = []
    lo, hi = SCALE_RANGE
    if not lo <= median <= hi:
        notes.append(
            f"camera.json: the objects' heat, back-projected at the observed depth, is {median:.2g} times "
            f"the size of their models (median of {len(scales)}; about 1 expected): check depth_scale, K and "
            "the meshes' units"
        )
    lo, hi = OBJECT_SCALE_RANGE
    notes += [
        f"objects.json: {name}'s heat, back-projected at the observed depth, is {r:.2g} times the size of "
        f"its model, {r / median:.2g} times the median of the scene's objects: check its URDF's mesh units "
        "(<mesh scale>) and its heatmaps"
        for name, r in scales.items()
        if not lo <= r / median <= hi
    ]
    return notes


JOINT_RESIDUAL_NOTE = 0.03
"""An estimate whose parts break a joint by more than this translation [m] gets a note (``Estimate.
joint_residuals``; on cluttered synthetic scenes the estimates stay within about 1 cm of their joints unless
a part is off. Rotation is left out: a part round about its axis, a screwdriver's tip, breaks its joint's
rotation by any roll and looks the same)."""


def joint_notes(estimates) -> list[str]:
    """One line per object whose part estimates break a joint by more than ``JOINT_RESIDUAL_NOTE``: at least
    one of its parts is then likely wrong (the estimate of each part is its own particles' best).
    ``estimates``: ``wbp.solver.Estimate`` by object name, or ``wbp.io.read_estimate``'s dicts."""
    lines = []
    for name, e in estimates.items():
        residuals = estimate_field(e, "joint_residuals")
        if not residuals:
            continue
        j = max(residuals, key=lambda k: residuals[k][0])
        dt = residuals[j][0]
        if dt > JOINT_RESIDUAL_NOTE:
            lines.append(
                f"estimate of {name}: its parts lie {100 * dt:.1f} cm from where joint {j} puts them: at "
                "least one part is likely wrong (joint_residuals in estimate.json)"
            )
    return lines


DEPTH_RANGE_M = (0.05, 20.0)
"""Median depths outside this range [m] get a note: likely a wrong ``depth_scale`` (mm read as m or back)."""


PRINCIPAL_OFFSET = 0.2
"""A principal point farther than this fraction of the image's width (height) from its centre gets a note;
a camera's lies within a few per cent of it."""


def depth_notes(scene) -> list[str]:
    """Notes on the frame's depth and camera: no depth reading at all; a median reading outside
    ``DEPTH_RANGE_M`` (a tabletop RGB-D camera sees 0.2 to 5 m; depth in millimetres read with
    ``depth_scale`` 1 puts the table hundreds of metres away, and every estimate with it); readings at the
    uint16 maximum (65535, which some drivers write for no depth, and which reads as 65535 x depth_scale
    metres); and a principal point outside the image, or off its centre by more than
    ``PRINCIPAL_OFFSET`` of its size (a K for another resolution: the full-size sensor's K on images of half
    its size puts it at the image's corner, and every estimate tens of centimetres off)."""
    notes = []
    f = scene.frame
    h, w = f.depth.shape
    cx, cy = float(f.K[0, 2]), float(f.K[1, 2])
    off = max(abs(cx - (w - 1) / 2) / w, abs(cy - (h - 1) / 2) / h)
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        notes.append(
            f"camera.json: principal point ({cx:.1f}, {cy:.1f}) outside the {w}x{h} image: is K for another "
            "resolution? (scale fx, fy, cx + 0.5 and cy + 0.5 with the image)"
        )
    elif off > PRINCIPAL_OFFSET:
        notes.append(
            f"camera.json: principal point ({cx:.1f}, {cy:.1f}) is {100 * off:.0f} % of the {w}x{h} image "
            "off its centre: is K for another resolution? (scale fx, fy, cx + 0.5 and cy + 0.5 with the "
            "image; an off-centre crop's K may be right)"
        )
    depth = f.depth
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return [
            *notes,
            "depth.png: no depth reading (all 0): the depth terms and the pixel proposals have nothing",
        ]
    saturated = int(np.count_nonzero(np.isclose(valid, np.float32(65535 * scene.depth_scale), rtol=1e-6)))
    if saturated:
        notes.append(
            f"depth.png: {saturated} pixel(s) ({100 * saturated / depth.size:.2g} %) at 65535, the uint16 "
            f"maximum, read as {65535 * scene.depth_scale:.6g} m: if they mean no depth, write 0 there"
        )
    median = float(np.median(valid))
    lo, hi = DEPTH_RANGE_M
    if not lo <= median <= hi:
        notes.append(
            f"depth.png: median depth {median:.3g} m, outside {lo}-{hi} m: check depth_scale in camera.json "
            "(metres per depth.png unit; 0.001 for millimetres)"
        )
    return notes


GT_DEPTH_RANGE = (0.2, 5.0)
"""A gt.json whose parts' median z over the observed depth's median lies outside this range gets a note (the
tools lie on the table, about as near as most of the image: 0.88-1.23 on the 37 scenes of ``wbp eval``'s
benchmark)."""


def gt_notes(scene, models=None) -> list[str]:
    """A note when a scene's ground truth cannot be where the depth says its objects are: its parts' median
    z [m] behind the camera or far from the observed depth's median (``GT_DEPTH_RANGE``): gt.json in
    millimetres, or in another frame than the camera's (camera-from-part, x right, y down, z forward). Its
    ADD would read hundreds of metres and mean nothing. With ``models``, the depth of each part's geometry
    (its posed centre; a link frame may lie far from its mesh), else of its frame's origin."""
    if not scene.gt:
        return []
    z = []
    for name, parts in scene.gt.items():
        model = None if models is None else models.get(name)
        for part, T in parts.items():
            centre = np.zeros(3)
            if model is not None and part in model.part_names:
                centre = np.asarray(model.parts[model.part_index(part)].center, dtype=np.float64)
            z.append(float(np.asarray(T, dtype=np.float64)[2, :3] @ centre + T[2, 3]))
    depth = scene.frame.depth
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if not z or valid.size == 0:
        return []
    gt_z, seen = float(np.median(z)), float(np.median(valid))
    lo, hi = GT_DEPTH_RANGE
    if lo <= gt_z / seen <= hi:
        return []
    return [
        f"gt.json: its parts lie at median z {gt_z:.3g} m, the observed depth's median is {seen:.3g} m: "
        "gt.json holds camera-from-part poses in metres (x right, y down, z forward); ADD against it means "
        "nothing"
    ]
