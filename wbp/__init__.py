"""wbp: GPU nonparametric belief propagation for articulated object localisation in RGB-D, in NVIDIA Warp."""

from .types import Config, Frame, JointType, ModelError, Scene, SceneError, SceneObject, WbpError

__version__ = "0.1.0"

__all__ = ["Config", "Frame", "JointType", "ModelError", "Scene", "SceneError", "SceneObject", "WbpError"]
