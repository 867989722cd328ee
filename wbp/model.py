"""Articulated object models: parts (rigid links with a mesh), joints (MRF edges) and forward kinematics.

An ``ObjectModel`` is built from a URDF by ``wbp.io.load_object``. Its parts are the URDF links that
carry geometry; links without geometry are folded into the joints around them, so every joint of the
model connects two parts. Poses are 4x4 float64 matrices, camera-from-part (or base-from-part).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from .types import JointType


@dataclasses.dataclass
class Part:
    """A rigid part (a URDF link with geometry)."""

    name: str
    """URDF link name, e.g. ``clamp_bar``."""
    mesh: trimesh.Trimesh
    """The link's geometry merged into one mesh, in the link frame, metres."""
    points: np.ndarray
    """Surface sample points for ADD, shape (n_points, 3), link frame, metres (seeded)."""
    center: np.ndarray
    """Centre of the bounding sphere, shape (3,), link frame."""
    radius: float
    """Radius [m] of the bounding sphere around ``center`` that contains every vertex."""
    bbox: np.ndarray
    """Axis-aligned bounding box in the link frame, shape (2, 3): min and max corners."""


@dataclasses.dataclass
class Joint:
    """A joint between two parts: child_pose = parent_pose @ origin @ motion(q)."""

    name: str
    """URDF joint name (for folded chains, the name of the moving joint, or of the last fixed one: the child
    part's own, so two fixed branches through one link without geometry keep two names)."""
    type: JointType
    """Joint type."""
    parent: int
    """Index of the parent part in ``ObjectModel.parts``."""
    child: int
    """Index of the child part in ``ObjectModel.parts``."""
    origin: np.ndarray
    """Parent-part-from-joint transform (4x4), folded geometry-less links included."""
    axis: np.ndarray
    """Unit joint axis in the joint frame, shape (3,)."""
    lower: float
    """Lower limit [rad or m]; -pi for continuous joints, 0 for fixed."""
    upper: float
    """Upper limit [rad or m]; pi for continuous joints, 0 for fixed."""
    child_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    """Joint-after-motion-from-child transform (4x4): identity unless fixed links follow the joint."""

    def motion(self, q: float) -> np.ndarray:
        """The joint's motion transform at joint value ``q`` (4x4)."""
        return joint_motion(self.type, self.axis, q)

    def child_from_parent(self, parent_pose: np.ndarray, q: float) -> np.ndarray:
        """Pose of the child part given the parent part's pose and the joint value."""
        return parent_pose @ self.origin @ self.motion(q) @ self.child_offset


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3x3) of ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def joint_motion(joint_type: JointType, axis: np.ndarray, q: float) -> np.ndarray:
    """Motion transform (4x4) of a joint of the given type and axis at joint value ``q``."""
    m = np.eye(4)
    if joint_type in (JointType.REVOLUTE, JointType.CONTINUOUS):
        m[:3, :3] = axis_angle_matrix(axis, q)
    elif joint_type == JointType.PRISMATIC:
        m[:3, 3] = np.asarray(axis, dtype=np.float64) * q
    return m


@dataclasses.dataclass
class ObjectModel:
    """An articulated object: parts (MRF nodes) and joints (MRF edges), a tree rooted at ``root``."""

    name: str
    """Object (robot) name from the URDF."""
    parts: list[Part]
    """The parts, in URDF order with the root first."""
    joints: list[Joint]
    """The joints, each between two parts; ordered so that a joint's parent is placed before its child."""
    root: int = 0
    """Index of the root part."""
    root_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    """Base-from-root-part transform (4x4): non-identity when geometry-less links precede the root part."""
    urdf_path: str = ""
    """The URDF file the model was loaded from."""

    @property
    def part_names(self) -> list[str]:
        """Names of the parts, in order."""
        return [p.name for p in self.parts]

    @property
    def joint_names(self) -> list[str]:
        """Names of the joints, in order."""
        return [j.name for j in self.joints]

    def part_index(self, name: str) -> int:
        """Index of the part called ``name``; raises KeyError naming the known parts."""
        for i, p in enumerate(self.parts):
            if p.name == name:
                return i
        raise KeyError(f"object {self.name!r} has no part {name!r} (parts: {', '.join(self.part_names)})")

    def edges(self) -> list[tuple[int, int]]:
        """The MRF edges as (parent, child) part index pairs, one per joint."""
        return [(j.parent, j.child) for j in self.joints]

    def neighbours(self, part: int) -> list[int]:
        """Indices of the parts sharing a joint with ``part``."""
        out = []
        for j in self.joints:
            if j.parent == part:
                out.append(j.child)
            elif j.child == part:
                out.append(j.parent)
        return out

    def part_poses(
        self, base_pose: np.ndarray, joint_values: dict[str, float] | None = None
    ) -> dict[str, np.ndarray]:
        """Forward kinematics: the pose of every part.

        Args:
            base_pose: Pose (4x4) of the URDF's base link (camera-from-base or world-from-base).
            joint_values: Joint value by joint name; joints left out take 0 (clamped into their limits).

        Returns:
            Pose (4x4) of every part by part name.
        """
        joint_values = joint_values or {}
        unknown = set(joint_values) - set(self.joint_names)
        if unknown:
            raise KeyError(
                f"object {self.name!r} has no joint(s) {sorted(unknown)} (joints: {self.joint_names})"
            )
        poses: list[np.ndarray | None] = [None] * len(self.parts)
        poses[self.root] = np.asarray(base_pose, dtype=np.float64) @ self.root_offset
        for j in self.joints:
            q = float(joint_values.get(j.name, np.clip(0.0, j.lower, j.upper)))
            parent_pose = poses[j.parent]
            assert parent_pose is not None, "joints must be ordered parent before child"
            poses[j.child] = j.child_from_parent(parent_pose, q)
        return {p.name: pose for p, pose in zip(self.parts, poses, strict=True)}

    def joint_residuals(
        self, parts: dict[str, np.ndarray], joints: dict[str, float]
    ) -> dict[str, tuple[float, float]]:
        """How far part poses are from obeying the joints: per joint, the translation [m] and the rotation
        angle [rad] from the child's pose placed through the joint at its value from the parent's pose, to
        the child's pose given (0, 0 for poses that obey it).

        Args:
            parts: Pose (4x4) of every part by part name.
            joints: Joint value by joint name (every joint).
        """
        out = {}
        for j in self.joints:
            placed = j.child_from_parent(
                np.asarray(parts[self.parts[j.parent].name], np.float64), joints[j.name]
            )
            delta = np.linalg.solve(placed, np.asarray(parts[self.parts[j.child].name], np.float64))
            cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
            out[j.name] = (float(np.linalg.norm(delta[:3, 3])), float(np.arccos(cos)))
        return out

    def random_joint_values(self, rng: np.random.Generator) -> dict[str, float]:
        """Joint values drawn uniformly within the limits (fixed joints take 0)."""
        return {
            j.name: float(rng.uniform(j.lower, j.upper)) for j in self.joints if j.type != JointType.FIXED
        }
