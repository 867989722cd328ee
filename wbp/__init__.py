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


# The solver's entry points, imported on first use (``wbp.Solver``): ``import wbp`` (and the CLI's start-up,
# through wbp.types) stays free of Warp and trimesh. The function ``localize`` is not among them: its name is
# its module's, which importing binds on the package (``from wbp.localize import localize``).
_LAZY = {
    "Solver": "solver",
    "Estimate": "solver",
    "Snapshot": "solver",
    "LocalizeResult": "localize",
    "ObjectModel": "model",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    *_LAZY,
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
