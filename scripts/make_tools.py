"""Build the eight procedural hand tools of wbp: one URDF and one binary STL per part.

Run from the repository root::

    python scripts/make_tools.py              # writes wbp/assets/tools/<tool>/...
    python scripts/make_tools.py --out DIR    # writes DIR/<tool>/...

Every part is one closed, watertight solid built with manifold3d (extrusions of 2D outlines,
lofts of rings, solids of revolution and boolean unions/differences), designed in millimetres and
written in metres. The output is deterministic: vertices are rounded to float32 and the triangles
put in a canonical order before writing, so re-running gives byte-identical files.

Frame convention (the synthetic-scene generator relies on it): in the root link frame, at any joint
value, a tool lies flat on the plane z = 0 (its lowest vertex at z = 0, z up), its long dimension
along x and its thinnest along z. Revolute pivots sit at the pivot point with the axis along z.
Child link frames sit at the centre of their part (pliers halves: at the pivot), axes parallel to
the root frame's at joint value 0, so every joint origin is a pure translation.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import struct
import sys
from pathlib import Path

import manifold3d as mf
import numpy as np
import trimesh

_MF3 = hasattr(mf, "FillRule")
"""manifold3d 3.x: CrossSection takes a fill rule and circular arguments are `circular_segments`; 4.x fills
by the Positive rule only and calls them `quality`."""

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from wbp.assets import TOOL_COLORS, TOOLS  # noqa: E402

MM = 1e-3
"""Metres per millimetre: the geometry is designed in mm and written in m."""

STEEL = 7850.0
"""Density [kg/m^3] of tool steel."""
PLASTIC = 1150.0
"""Density [kg/m^3] of nylon/ABS mouldings and dipped grips."""
WOOD = 750.0
"""Density [kg/m^3] of a hickory hammer handle."""
FLASHLIGHT = 1900.0
"""Effective density [kg/m^3] of a solid-modelled aluminium flashlight holding batteries."""

MAX_TRIANGLES = 2500
"""Upper bound on the triangles of one part (parts are ray cast thousands of times per frame)."""


# ----------------------------------------------------------------------------------------------
# Geometry helpers (millimetres)
# ----------------------------------------------------------------------------------------------


def _manifold_from_arrays(vertices: np.ndarray, faces: np.ndarray) -> mf.Manifold:
    """Wrap an indexed triangle mesh as a Manifold, flipping it if it is inside out."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0.0:
        f = f[:, ::-1]
    m = mf.Manifold(mf.Mesh64(vert_properties=v, tri_verts=np.ascontiguousarray(f, dtype=np.uint64)))
    if m.status() != mf.Error.NoError or m.is_empty():
        raise RuntimeError(f"not a closed 2-manifold: {m.status()}")
    return m


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> mf.Manifold:
    """An axis-aligned box with the given extents."""
    return mf.Manifold.cube((x1 - x0, y1 - y0, z1 - z0)).translate((x0, y0, z0))


def outline(points: list[tuple[float, float]] | np.ndarray) -> mf.CrossSection:
    """A 2D region in the xy plane bounded by a simple polygon (either orientation)."""
    p = np.asarray(points, dtype=np.float64)
    if _MF3:
        return mf.CrossSection([p], mf.FillRule.NonZero)
    # The Positive rule fills a counter-clockwise polygon only: that is NonZero for a simple one.
    area2 = np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    return mf.CrossSection([p if area2 > 0.0 else np.ascontiguousarray(p[::-1])])


def _segments(n: int) -> dict[str, int]:
    """Keyword for the segment count of a full circle, by manifold3d's major version."""
    return {"circular_segments": n} if _MF3 else {"quality": n}


def rounded(cs: mf.CrossSection, radius: float, segments: int = 24) -> mf.CrossSection:
    """Round the convex corners of a 2D region (a morphological opening), straight edges kept."""
    rt = mf.JoinType.Round
    return cs.offset(-radius, rt, **_segments(segments)).offset(radius, rt, **_segments(segments))


def extrude(cs: mf.CrossSection, z0: float, z1: float) -> mf.Manifold:
    """Extrude a 2D region of the xy plane between the heights z0 < z1."""
    return cs.extrude(z1 - z0).translate((0.0, 0.0, z0))


def ribbon(centre: list[tuple[float, float]], widths: list[float]) -> np.ndarray:
    """Polygon (k, 2) of a strip of the given widths around a 2D centre polyline."""
    c = np.asarray(centre, dtype=np.float64)
    w = np.asarray(widths, dtype=np.float64)
    seg = np.diff(c, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    tangent = np.vstack([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    left = c + normal * (w[:, None] / 2.0)
    right = c - normal * (w[:, None] / 2.0)
    return np.vstack([left, right[::-1]])


def ellipse_ring(n: int) -> np.ndarray:
    """Unit circle ring (n, 2) of (u, v) = (y, z) offsets with a flat edge at the bottom (-z).

    With n = 2 mod 4 the ring has a vertex at +-y and flats at +-z, so a solid of revolution lying
    on its bottom flat is a little thinner along z than along y.
    """
    theta = np.pi / n + 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.sin(theta), -np.cos(theta)], axis=1)


def rounded_hexagon_ring(corner: float, per_corner: int) -> np.ndarray:
    """Ring (6 * per_corner, 2) of a hexagon of unit apothem with rounded corners, flat at the bottom.

    Args:
        corner: Corner radius as a fraction of the apothem.
        per_corner: Points on each corner arc.
    """
    pts = []
    inset = (1.0 - corner) / np.cos(np.pi / 6.0)  # distance from the centre to an arc centre
    for k in range(6):
        # Corners at 30 + 60k degrees from -z, so the bottom (-z) is a flat and +-y are corners.
        phi = np.pi / 6.0 + k * np.pi / 3.0
        cu, cv = inset * np.sin(phi), -inset * np.cos(phi)
        for a in np.linspace(phi - np.pi / 6.0, phi + np.pi / 6.0, per_corner):
            pts.append((cu + corner * np.sin(a), cv - corner * np.cos(a)))
    return np.asarray(pts)


def loft(stations: list[tuple[float, float, float, float, float]], ring: np.ndarray) -> mf.Manifold:
    """A closed solid swept through rings lying in planes x = const.

    Args:
        stations: ``(x, y_centre, z_centre, scale_y, scale_z)`` per ring, in order along the solid.
            A first or last station with zero scale becomes a single pole vertex; otherwise that
            end is closed by a flat cap.
        ring: Unit ring shape (n, 2) of (y, z) offsets, star-shaped about (0, 0).

    Returns:
        The solid.
    """
    n = len(ring)
    verts: list[np.ndarray] = []
    faces: list[tuple[int, int, int]] = []
    rings: list[int | list[int]] = []
    for x, yc, zc, sy, sz in stations:
        if sy == 0.0 and sz == 0.0:
            rings.append(len(verts))
            verts.append(np.array([x, yc, zc]))
        else:
            start = len(verts)
            for u, v in ring:
                verts.append(np.array([x, yc + sy * u, zc + sz * v]))
            rings.append(list(range(start, start + n)))
    for a, b in zip(rings[:-1], rings[1:], strict=True):
        if isinstance(a, int) and isinstance(b, list):
            faces += [(a, b[(k + 1) % n], b[k]) for k in range(n)]
        elif isinstance(a, list) and isinstance(b, int):
            faces += [(a[k], a[(k + 1) % n], b) for k in range(n)]
        elif isinstance(a, list) and isinstance(b, list):
            for k in range(n):
                k1 = (k + 1) % n
                faces += [(a[k], a[k1], b[k1]), (a[k], b[k1], b[k])]
        else:
            raise ValueError("two consecutive pole stations")
    for end, station, flip in ((rings[0], stations[0], True), (rings[-1], stations[-1], False)):
        if isinstance(end, list):
            centre = len(verts)
            verts.append(np.array(station[:3]))
            cap = [(centre, end[(k + 1) % n], end[k]) for k in range(n)]
            faces += [(c, b, a) for c, a, b in cap] if not flip else cap
    return _manifold_from_arrays(np.asarray(verts), np.asarray(faces))


def lathe(profile: list[tuple[float, float]], n: int = 30, y0: float = 0.0, z0: float = 0.0) -> mf.Manifold:
    """A solid of revolution about the line (y, z) = (y0, z0) parallel to x.

    Args:
        profile: ``(x, radius)`` points from one end of the axis to the other; the first and last
            radius may be 0 (a pole) or not (a flat cap).
        n: Segments around the axis (keep n = 2 mod 4, see ``ellipse_ring``).
        y0: y of the axis.
        z0: z of the axis.
    """
    return loft([(x, y0, z0, r, r) for x, r in profile], ellipse_ring(n))


def rotate_to_y(m: mf.Manifold) -> mf.Manifold:
    """Rotate a solid built along +x so that it lies along +y (a quarter turn about z)."""
    return m.rotate((0.0, 0.0, 90.0))


# ----------------------------------------------------------------------------------------------
# Tool descriptions
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class PartSpec:
    """A part of a tool at joint value 0, in the tool's design frame (mm)."""

    name: str
    """Link name, ``<tool>_<part>``."""
    solid: mf.Manifold
    """The part's solid."""
    density: float
    """Density [kg/m^3] used for the inertial."""
    frame: tuple[float, float, float] | None = None
    """Origin of the link frame in the design frame (mm); None: the centre of the part's box."""


@dataclasses.dataclass
class JointSpec:
    """A joint between two parts."""

    name: str
    """Joint name, ``<child link>_joint``."""
    type: str
    """URDF joint type: fixed, revolute or prismatic."""
    parent: str
    """Parent link name."""
    child: str
    """Child link name."""
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Joint axis in the child/joint frame."""
    lower: float = 0.0
    """Lower limit [rad or m]."""
    upper: float = 0.0
    """Upper limit [rad or m]."""
    effort: float = 0.0
    """Effort limit [N or N m]."""
    velocity: float = 0.0
    """Velocity limit [m/s or rad/s]."""


@dataclasses.dataclass
class ToolSpec:
    """A tool: parts (the root first) and joints."""

    name: str
    """Tool (robot) name."""
    parts: list[PartSpec]
    """Parts; the first is the root link."""
    joints: list[JointSpec]
    """Joints, parents before children."""


def _fixed(tool: str, parent: str, child: str) -> JointSpec:
    return JointSpec(f"{tool}_{child}_joint", "fixed", f"{tool}_{parent}", f"{tool}_{child}")


# -------------------------------------- clamp ------------------------------------------------


def make_clamp() -> ToolSpec:
    """A one-handed bar clamp: 30 cm steel bar, fixed jaw at its end, sliding jaw with a pistol grip."""
    bar_t = 6.0  # bar thickness (z)
    bar = box(0.0, 300.0, -9.5, 9.5, -bar_t / 2, bar_t / 2)
    bar_cut = box(-100.0, 500.0, -9.5, 9.5, -bar_t / 2, bar_t / 2)  # the bar, long enough for any slide

    top2d = rounded(
        outline(
            [
                (280, 16),
                (304, 16),
                (304, -80),
                (298, -88),
                (274, -88),
                (274, -50),
                (282, -44),
                (282, -20),
                (280, -20),
            ]
        ),
        2.0,
    )
    top = extrude(top2d, -11.0, 11.0) - bar

    jaw2d = rounded(
        outline(
            [(38, 16), (62, 16), (62, -44), (66, -50), (66, -88), (44, -88), (40, -80), (40, -20), (38, -20)]
        ),
        2.0,
    )
    bottom = extrude(jaw2d, -13.0, 13.0) - bar_cut

    housing = outline([(6, 14), (38, 14), (38, -22), (6, -22)])
    grip = outline([(12, -18), (35, -18), (24, -100), (22, -106), (2, -106), (0, -100)])
    trigger = outline([(36.5, -24), (38, -24), (38, -64), (33, -70), (29, -66), (32, -40)])
    handle2d = rounded(housing + grip + trigger, 2.5) - jaw2d
    handle = extrude(handle2d, -14.0, 14.0) - bar_cut

    return ToolSpec(
        "clamp",
        [
            PartSpec("clamp_bar", bar, STEEL),
            PartSpec("clamp_top", top, PLASTIC),
            PartSpec("clamp_bottom", bottom, PLASTIC),
            PartSpec("clamp_handle", handle, PLASTIC),
        ],
        [
            _fixed("clamp", "bar", "top"),
            JointSpec(
                "clamp_bottom_joint",
                "prismatic",
                "clamp_bar",
                "clamp_bottom",
                axis=(1.0, 0.0, 0.0),
                lower=0.0,
                upper=0.2,
                effort=200.0,
                velocity=0.5,
            ),
            _fixed("clamp", "bottom", "handle"),
        ],
    )


# -------------------------------------- pliers -----------------------------------------------


@dataclasses.dataclass
class PliersShape:
    """Dimensions (mm) of one half of a pair of pliers, drawn with its jaw on +y and its handle on -y.

    The pivot is at the origin; the jaw points along +x and the handle along -x.
    """

    thickness: float
    """Steel thickness (z); each half is half as thick inside the pivot boss (a lap joint)."""
    boss_radius: float
    """Radius of the pivot boss."""
    jaw: list[tuple[float, float]]
    """Jaw back edge as (x, height above the gripping face), from the tip to the pivot."""
    nose_radius: float
    """Corner rounding of the steel outline."""
    neck: list[tuple[float, float, float]]
    """Steel handle as (x, y of the centre line, width), from the pivot outwards."""
    grip: list[tuple[float, float, float]]
    """Dipped grip as (x, full width along y, full height along z), from the pivot end outwards."""
    gap: float = 0.25
    """Half the gap between the closed jaws' gripping faces."""
    opening: float = 0.5
    """Upper joint limit [rad]."""


def _pliers_half(s: PliersShape) -> mf.Manifold:
    """The half with its jaw on +y; its boss keeps the upper half of the thickness (z > 0)."""
    jaw = [(0.0, s.gap), (s.jaw[0][0], s.gap)] + [(x, s.gap + h) for x, h in s.jaw]
    neck = ribbon([(x, y) for x, y, _ in s.neck], [w for _, _, w in s.neck])
    boss = mf.CrossSection.circle(s.boss_radius, 40)
    steel2d = rounded(outline(jaw) + outline(neck) + boss, s.nose_radius)
    t = s.thickness
    steel = extrude(steel2d, -t / 2, t / 2)
    # Lap joint: inside the boss (plus clearance) this half keeps only z > 0; the other half, its
    # copy turned over, keeps z < 0, so the halves never interpenetrate at any opening.
    steel -= mf.Manifold.cylinder(t, s.boss_radius + 0.3, **_segments(40)).translate((0.0, 0.0, -t))
    xs = [x for x, _, _ in s.neck]
    ys = [y for _, y, _ in s.neck]
    # np.interp needs increasing x; the handle runs towards -x.
    grip_y = [float(np.interp(-x, [-v for v in xs], ys)) for x, _, _ in s.grip]
    stations = [(x, y, 0.0, w / 2, h / 2) for (x, w, h), y in zip(s.grip, grip_y, strict=True)]
    return steel + loft(stations, ellipse_ring(22))


def _pliers(name: str, s: PliersShape) -> ToolSpec:
    """A pair of pliers: two copies of one half, the second turned over about x."""
    right = _pliers_half(s)
    left = right.rotate((180.0, 0.0, 0.0))
    return ToolSpec(
        name,
        [
            PartSpec(f"{name}_left", left, STEEL, frame=(0.0, 0.0, 0.0)),
            PartSpec(f"{name}_right", right, STEEL, frame=(0.0, 0.0, 0.0)),
        ],
        [
            JointSpec(
                f"{name}_right_joint",
                "revolute",
                f"{name}_left",
                f"{name}_right",
                axis=(0.0, 0.0, 1.0),
                lower=0.0,
                upper=s.opening,
                effort=10.0,
                velocity=2.0,
            )
        ],
    )


LONGNOSE = PliersShape(
    thickness=9.0,
    boss_radius=9.0,
    jaw=[(76, 1.5), (62, 2.4), (44, 3.8), (28, 5.4), (16, 6.6), (6, 7.0), (0, 7.0)],
    nose_radius=0.6,
    neck=[(0, -5.6, 10.0), (-12, -5.8, 10.0), (-40, -10.0, 8.0), (-118, -22.0, 6.0)],
    grip=[
        (-30, 9, 9),
        (-34, 13, 12),
        (-50, 13.5, 12.5),
        (-80, 14, 13),
        (-104, 15, 13.5),
        (-112, 14.5, 13),
        (-116, 12, 11),
        (-118, 8, 7),
    ],
)
"""Long-nose pliers, about 19.5 cm."""

LINEMAN_A = PliersShape(
    thickness=12.0,
    boss_radius=12.0,
    jaw=[(50, 9.0), (46, 11.5), (36, 12.5), (22, 12.5), (10, 11.0), (0, 10.0)],
    nose_radius=1.8,
    neck=[(0, -7.6, 14.0), (-16, -8.0, 14.0), (-50, -14.0, 11.0), (-180, -27.0, 8.0)],
    grip=[
        (-40, 12, 12),
        (-45, 17, 16),
        (-80, 17, 16),
        (-140, 18, 16.5),
        (-170, 18.5, 16.5),
        (-176, 16, 14.5),
        (-180, 11, 10),
    ],
)
"""Lineman's pliers (large), about 23 cm: short blunt jaws, long straight handles."""

LINEMAN_B = PliersShape(
    thickness=10.5,
    boss_radius=10.5,
    jaw=[(46, 7.0), (42, 9.5), (32, 10.5), (18, 10.5), (8, 9.5), (0, 8.8)],
    nose_radius=1.5,
    neck=[(0, -6.6, 12.0), (-14, -7.0, 12.0), (-32, -13.0, 10.0), (-90, -23.0, 8.0), (-134, -25.0, 7.0)],
    grip=[
        (-26, 11, 11),
        (-31, 16, 15),
        (-60, 15.5, 14.5),
        (-100, 16, 15),
        (-122, 18, 16),
        (-130, 17, 15),
        (-134, 12, 11),
    ],
)
"""Lineman's pliers (small), about 18 cm: longer jaws, short handles flaring at the ends."""


# -------------------------------------- hammer -----------------------------------------------


def make_hammer() -> ToolSpec:
    """A claw hammer: 30 cm wooden handle, steel head along y with a curved claw."""
    handle_stations = [
        (0.0, 0.0, 0.0, 11.0, 7.5),
        (2.0, 0.0, 0.0, 14.5, 10.0),
        (6.0, 0.0, 0.0, 16.0, 11.0),
        (40.0, 0.0, 0.0, 16.5, 11.5),
        (110.0, 0.0, 0.0, 14.0, 9.8),
        (200.0, 0.0, 0.0, 11.8, 8.4),
        (255.0, 0.0, 0.0, 11.0, 8.0),
        (296.5, 0.0, 0.0, 11.0, 8.0),
    ]
    ring = ellipse_ring(22)
    handle = loft(handle_stations, ring)
    handle_cut = loft([(250.0, 0.0, 0.0, 11.0, 8.0), (320.0, 0.0, 0.0, 11.0, 8.0)], ring)

    cx = 283.0  # head centre line, x
    eye = box(cx - 13.5, cx + 13.5, -17.0, 17.0, -13.0, 13.0)
    # Striking end along -y: a solid of revolution about the head's axis.
    face = lathe([(14.0, 12.5), (24.0, 11.0), (42.0, 13.5), (48.0, 14.5), (50.0, 13.5), (50.5, 0.0)], n=30)
    face = face.mirror((1.0, 0.0, 0.0)).rotate((0.0, 0.0, 90.0)).translate((cx, 0.0, 0.0))
    # Claw along +y, curving back towards the handle.
    s = np.linspace(0.0, 1.0, 12)
    centre = np.stack([cx - 20.0 * s**2, 14.0 + 72.0 * s], axis=1)
    widths = 27.0 * (1.0 - s) + 4.0 * s
    claw2d = rounded(outline(ribbon([tuple(c) for c in centre], list(widths))), 1.5)
    claw = extrude(claw2d, -10.0, 10.0)
    head = (eye + face + claw) - handle_cut
    return ToolSpec(
        "hammer",
        [PartSpec("hammer_handle", handle, WOOD), PartSpec("hammer_head", head, STEEL)],
        [_fixed("hammer", "handle", "head")],
    )


# -------------------------------------- boxcutter --------------------------------------------


def make_boxcutter() -> ToolSpec:
    """A utility knife: moulded handle and a trapezoidal blade sticking out of its nose."""
    blade2d = outline([(105.0, 2.5), (166.0, 2.5), (153.0, 20.0), (118.0, 20.0)])
    blade = extrude(blade2d, -0.3, 0.3)
    body = outline([(0, 3), (3, 0), (140, 0), (147, 4), (147, 13), (128, 24), (60, 27), (6, 26), (0, 21)])
    slider = outline([(66, 24), (90, 24), (88, 29.5), (68, 29.5)])
    handle = extrude(rounded(body + slider, 2.5), -8.5, 8.5) - blade
    return ToolSpec(
        "boxcutter",
        [PartSpec("boxcutter_handle", handle, PLASTIC), PartSpec("boxcutter_blade", blade, STEEL)],
        [_fixed("boxcutter", "handle", "blade")],
    )


# -------------------------------------- flashlight -------------------------------------------


def make_flashlight() -> ToolSpec:
    """A flashlight: an 18 cm aluminium tube with a wider conical head and a recessed lens."""
    body = lathe(
        [(0.0, 0.0), (0.0, 11.0), (1.5, 12.8), (14.0, 12.8), (15.5, 12.2), (122.0, 12.2), (122.0, 0.0)]
    )
    head = lathe(
        [
            (122.0, 0.0),
            (122.0, 13.5),
            (128.0, 13.5),
            (158.0, 19.5),
            (176.0, 19.5),
            (178.0, 18.5),
            (178.0, 16.5),
            (176.5, 16.5),
            (176.5, 0.0),
        ]
    )
    return ToolSpec(
        "flashlight",
        [PartSpec("flashlight_body", body, FLASHLIGHT), PartSpec("flashlight_head", head, FLASHLIGHT)],
        [_fixed("flashlight", "body", "head")],
    )


# -------------------------------------- screwdriver ------------------------------------------


def make_screwdriver() -> ToolSpec:
    """A Phillips screwdriver: hexagonal handle that rests on a flat, steel shaft and conical tip."""
    a = 15.0  # handle apothem: it lies on a flat, so its height is 2a
    hexagon = rounded_hexagon_ring(0.35, 6)
    grip = loft(
        [
            (0.0, 0.0, 0.0, 0.55 * a, 0.55 * a),
            (1.5, 0.0, 0.0, 0.8 * a, 0.8 * a),
            (5.0, 0.0, 0.0, 0.95 * a, 0.95 * a),
            (12.0, 0.0, 0.0, a, a),
            (55.0, 0.0, 0.0, 0.9 * a, 0.9 * a),
            (78.0, 0.0, 0.0, 0.85 * a, 0.85 * a),
            (84.0, 0.0, 0.0, 0.6 * a, 0.6 * a),
        ],
        hexagon,
    )
    ferrule = lathe([(82.0, 8.5), (92.0, 7.5), (96.0, 5.0)])
    tip = lathe([(88.0, 0.0), (88.0, 3.0), (189.0, 3.0), (196.5, 1.2), (199.5, 0.4), (200.0, 0.0)])
    handle = (grip + ferrule) - tip
    return ToolSpec(
        "screwdriver",
        [PartSpec("screwdriver_handle", handle, PLASTIC), PartSpec("screwdriver_tip", tip, STEEL)],
        [_fixed("screwdriver", "handle", "tip")],
    )


def make_tools() -> list[ToolSpec]:
    """All eight tools, in ``wbp.assets.TOOLS`` order."""
    tools = [
        make_clamp(),
        _pliers("longnose_pliers", LONGNOSE),
        _pliers("lineman_pliers_a", LINEMAN_A),
        _pliers("lineman_pliers_b", LINEMAN_B),
        make_hammer(),
        make_boxcutter(),
        make_flashlight(),
        make_screwdriver(),
    ]
    assert tuple(t.name for t in tools) == TOOLS
    return tools


# ----------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------


def _arrays(m: mf.Manifold) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (float64, mm) and faces of a Manifold."""
    mesh = m.to_mesh64()
    return np.asarray(mesh.vert_properties)[:, :3].astype(np.float64), np.asarray(mesh.tri_verts).astype(
        np.int64
    )


def canonical_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Round vertices to float32, merge equal ones and sort vertices and triangles canonically.

    Args:
        vertices: (V, 3) vertex positions [m].
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.

    Returns:
        float32 vertices (V', 3) in lexicographic order and int64 faces (F', 3), each triangle
        rotated to start at its smallest index (winding kept), rows in lexicographic order.
    """
    v32 = np.ascontiguousarray(vertices, dtype=np.float32)
    unique, inverse = np.unique(v32, axis=0, return_inverse=True)
    f = inverse.reshape(-1)[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    shift = np.argmin(f, axis=1)
    f = np.stack([f[np.arange(len(f)), (shift + k) % 3] for k in range(3)], axis=1)
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return unique, f


def stl_bytes(vertices: np.ndarray, faces: np.ndarray, name: str) -> bytes:
    """A binary STL of an indexed triangle mesh (float32 normals and vertices)."""
    tri = vertices[faces].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    record = np.zeros(len(faces), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    record["n"] = n
    record["v"] = tri
    header = f"wbp procedural tool mesh {name} (metres)".encode("ascii").ljust(80, b" ")
    return header + struct.pack("<I", len(faces)) + record.tobytes()


def _fmt(x: float) -> str:
    """A short, deterministic decimal for URDF attributes (no negative zero)."""
    s = f"{float(x):.6g}"
    return "0" if s in ("-0", "0") else s


def _vec(v: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(_fmt(x) for x in v)


@dataclasses.dataclass
class BuiltPart:
    """A part ready to write: mesh in its link frame (metres) and its inertial."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    frame: np.ndarray
    """Origin of the link frame in the tool's root-aligned frame at joint value 0 [m]."""
    mass: float
    com: np.ndarray
    inertia: np.ndarray


def build_parts(tool: ToolSpec) -> list[BuiltPart]:
    """Place a tool's parts in their link frames, in metres, with the tool resting on z = 0."""
    raw = []
    for p in tool.parts:
        v, f = _arrays(p.solid)
        raw.append((v * MM, f))
    z_min = min(float(v[:, 2].min()) for v, _ in raw)
    out = []
    for i, (p, (v, f)) in enumerate(zip(tool.parts, raw, strict=True)):
        v = v - np.array([0.0, 0.0, z_min])
        if p.frame is not None:
            frame = np.asarray(p.frame, dtype=np.float64) * MM - np.array([0.0, 0.0, z_min])
        else:
            frame = 0.5 * (v.min(axis=0) + v.max(axis=0))
        if i == 0:
            frame[2] = 0.0  # the root frame's z = 0 is the table plane
        frame = np.round(frame, 6)
        verts, faces = canonical_mesh(v - frame, f)
        mesh = trimesh.Trimesh(verts.astype(np.float64), faces, process=False)
        mesh.density = p.density
        out.append(
            BuiltPart(
                p.name,
                verts,
                faces,
                frame,
                float(mesh.mass),
                np.asarray(mesh.center_mass),
                np.asarray(mesh.moment_inertia),
            )
        )
    return out


def urdf_text(tool: ToolSpec, parts: list[BuiltPart]) -> str:
    """The URDF of a tool whose parts were placed by ``build_parts``."""
    rgba = " ".join(_fmt(c / 255.0) for c in TOOL_COLORS[tool.name]) + " 1"
    frames = {p.name: p.frame for p in parts}
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by scripts/make_tools.py: do not edit by hand. Units: metres, kilograms. -->",
        f'<robot name="{tool.name}">',
        f'  <material name="{tool.name}_color">',
        f'    <color rgba="{rgba}"/>',
        "  </material>",
    ]
    for p in parts:
        i = p.inertia
        mesh = f'<mesh filename="meshes/{p.name}.stl"/>'
        lines += [
            f'  <link name="{p.name}">',
            "    <inertial>",
            f'      <origin xyz="{_vec(p.com)}" rpy="0 0 0"/>',
            f'      <mass value="{_fmt(p.mass)}"/>',
            f'      <inertia ixx="{_fmt(i[0, 0])}" ixy="{_fmt(i[0, 1])}" ixz="{_fmt(i[0, 2])}" '
            f'iyy="{_fmt(i[1, 1])}" iyz="{_fmt(i[1, 2])}" izz="{_fmt(i[2, 2])}"/>',
            "    </inertial>",
            "    <visual>",
            '      <origin xyz="0 0 0" rpy="0 0 0"/>',
            f"      <geometry>{mesh}</geometry>",
            f'      <material name="{tool.name}_color"/>',
            "    </visual>",
            "    <collision>",
            '      <origin xyz="0 0 0" rpy="0 0 0"/>',
            f"      <geometry>{mesh}</geometry>",
            "    </collision>",
            "  </link>",
        ]
    for j in tool.joints:
        lines += [
            f'  <joint name="{j.name}" type="{j.type}">',
            f'    <parent link="{j.parent}"/>',
            f'    <child link="{j.child}"/>',
            f'    <origin xyz="{_vec(frames[j.child] - frames[j.parent])}" rpy="0 0 0"/>',
        ]
        if j.type != "fixed":
            lines += [
                f'    <axis xyz="{_vec(j.axis)}"/>',
                f'    <limit lower="{_fmt(j.lower)}" upper="{_fmt(j.upper)}" effort="{_fmt(j.effort)}" '
                f'velocity="{_fmt(j.velocity)}"/>',
            ]
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _check_part(name: str, data: bytes) -> trimesh.Trimesh:
    """Reload a written STL the way a loader would and check that it is a closed solid."""
    mesh = trimesh.load(io.BytesIO(data), file_type="stl", force="mesh")
    if not (mesh.is_watertight and mesh.is_volume and mesh.volume > 0.0):
        raise RuntimeError(f"{name}: mesh is not a closed solid after writing")
    if len(mesh.faces) > MAX_TRIANGLES:
        raise RuntimeError(f"{name}: {len(mesh.faces)} triangles > {MAX_TRIANGLES}")
    return mesh


def _check_no_interpenetration(tool: ToolSpec, tol_mm3: float = 1.0) -> None:
    """Parts must not overlap at any joint value (sampled), pliers halves included."""
    moving = [j for j in tool.joints if j.type != "fixed"]
    solids = {p.name: p.solid for p in tool.parts}
    frames = {p.name: p.frame for p in tool.parts}
    for q in np.linspace(0.0, 1.0, 5):
        placed = dict(solids)
        for j in moving:
            v = j.lower + q * (j.upper - j.lower)
            if j.type == "prismatic":
                shift = tuple(float(a) * v / MM for a in j.axis)
                for name in _descendants(tool, j.child):
                    placed[name] = placed[name].translate(shift)
            else:
                if frames[j.child] is None:
                    raise ValueError(f"{j.name}: a revolute child needs an explicit frame at its pivot")
                pivot = np.asarray(frames[j.child])
                for name in _descendants(tool, j.child):
                    placed[name] = (
                        placed[name]
                        .translate(tuple(-pivot))
                        .rotate((0.0, 0.0, float(np.degrees(v))))
                        .translate(tuple(pivot))
                    )
        names = list(placed)
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                overlap = (placed[names[a]] ^ placed[names[b]]).volume()
                if overlap > tol_mm3:
                    raise RuntimeError(
                        f"{names[a]} and {names[b]} overlap by {overlap:.2f} mm^3 at q={q:.2f}"
                    )


def _descendants(tool: ToolSpec, link: str) -> list[str]:
    """A link and every link below it."""
    out = [link]
    for j in tool.joints:
        if j.parent in out and j.child not in out:
            out.append(j.child)
    return out


def write_tool(tool: ToolSpec, out_dir: Path) -> dict[str, int]:
    """Write ``out_dir/<tool>/<tool>.urdf`` and its meshes; returns triangles per part."""
    _check_no_interpenetration(tool)
    parts = build_parts(tool)
    tool_dir = out_dir / tool.name
    (tool_dir / "meshes").mkdir(parents=True, exist_ok=True)
    counts = {}
    for p in parts:
        data = stl_bytes(p.vertices, p.faces, p.name)
        _check_part(p.name, data)
        (tool_dir / "meshes" / f"{p.name}.stl").write_bytes(data)
        counts[p.name] = len(p.faces)
    (tool_dir / f"{tool.name}.urdf").write_text(urdf_text(tool, parts))
    return counts


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: build every tool into ``--out`` (default: wbp/assets/tools)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=REPO_ROOT / "wbp" / "assets" / "tools",
        help="output folder (one sub-folder per tool)",
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing")
    args = parser.parse_args(argv)
    for tool in make_tools():
        counts = write_tool(tool, args.out)
        if not args.quiet:
            print(f"{tool.name}: " + ", ".join(f"{k} {v} tris" for k, v in counts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
