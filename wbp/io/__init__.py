"""The loader module: URDF and meshes in, scene folders and estimates in and out (the benchmark's own
files are read by ``wbp.eval``, the segmentation weights by ``wbp.seg``).

Object models: ``load_object`` parses a URDF with yourdfpy, loads the link geometry with trimesh and
folds links without geometry into the joints around them (see ``wbp.model``).

Scene folders (README, "Scene folders"): ``read_scene`` / ``write_scene`` convert between a folder
and a ``Scene``. A round trip is loss-free up to the storage quantisation, which ``quantize_depth`` and
``quantize_heatmap`` reproduce in memory.
"""

from .results import (
    check_trace_options,
    estimate_field,
    output_file,
    read_estimate,
    write_estimate,
    write_text_atomic,
)
from .scene import (
    load_scene_models,
    quantize_depth,
    quantize_heatmap,
    read_scene,
    scene_file_hashes,
    validate_scene,
    write_scene,
)
from .urdf import load_object

__all__ = [
    "check_trace_options",
    "estimate_field",
    "load_object",
    "load_scene_models",
    "output_file",
    "quantize_depth",
    "quantize_heatmap",
    "read_estimate",
    "read_scene",
    "scene_file_hashes",
    "validate_scene",
    "write_estimate",
    "write_scene",
    "write_text_atomic",
]
