"""wbp: GPU nonparametric belief propagation for articulated object localisation in RGB-D, in NVIDIA Warp."""

from .types import (
    Config,
    ConfigError,
    Frame,
    JointType,
    ModelError,
    Scene,
    SceneError,
    SceneObject,
    SceneWarning,
    WbpError,
)

__version__ = "0.1.0"


def quiet_warp() -> None:
    """Silence Warp's start-up banner and module-load messages (warnings and errors still print)."""
    import warp as wp

    if hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_WARNING
    else:  # warp < 1.20
        wp.config.quiet = True


__all__ = [
    "quiet_warp",
    "Config",
    "ConfigError",
    "Frame",
    "JointType",
    "ModelError",
    "Scene",
    "SceneError",
    "SceneWarning",
    "SceneObject",
    "WbpError",
]
