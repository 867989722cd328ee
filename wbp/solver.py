"""The NBP driver: allocates every buffer once and runs the iterations as Warp launches.

One ``Solver`` localises every object of a frame at once: the parts of all objects are concatenated into one
global part list and every stage is one launch over all parts (objects stay independent, as in the paper,
since no joint connects two objects). One iteration (``step``) is

    augment (optional) -> unary -> messages -> reweight -> estimate -> resample -> diffuse

with no allocation and no host synchronisation, so on CUDA it is captured once as a CUDA graph and replayed.
Values that change per iteration (RNG seed, iteration index, noise scale, augmentation mix) live in device
arrays that one-thread kernels advance, so every replay sees fresh values.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import trimesh
import warp as wp

from .geometry import matrix_to_pq, pq_to_matrix
from .model import ObjectModel
from .types import Config, Frame

STAGES = ("augment", "unary", "messages", "resample")


@dataclasses.dataclass
class Estimate:
    """The estimate of one object."""

    parts: dict[str, np.ndarray]
    """Camera-from-part pose (4x4) by part name: each part's maximum-weight particle."""
    joints: dict[str, float]
    """Joint value [rad or m] by joint name, implied by the part estimates (projected into the limits)."""
    score: float
    """Sum over the object's parts of the best particle's log weight."""


@dataclasses.dataclass
class Snapshot:
    """Host copies of the solver state, for observers (traces); never taken inside ``step()``."""

    iteration: int
    """Iterations completed."""
    poses: np.ndarray
    """Current particles, shape (n_parts, N, 4, 4), camera-from-part."""
    log_w: np.ndarray
    """Log weight of each current particle's ancestor at the last reweight, shape (n_parts, N)."""
    best: np.ndarray
    """Current estimate (maximum-weight particle of the last reweight), shape (n_parts, 4, 4)."""
    best_log_w: np.ndarray
    """Log weight of the estimate, shape (n_parts,)."""
    ess: np.ndarray
    """Effective sample size of the last reweight, shape (n_parts,)."""


def _mesh_arrays(mesh: trimesh.Trimesh, device: str) -> wp.Mesh:
    points = wp.array(np.asarray(mesh.vertices, dtype=np.float32), dtype=wp.vec3, device=device)
    indices = wp.array(np.asarray(mesh.faces, dtype=np.int32).reshape(-1), dtype=wp.int32, device=device)
    return wp.Mesh(points=points, indices=indices)
