"""The eight procedural hand tools shipped with wbp (URDF + STL meshes, built by scripts/make_tools.py).

Each tool lives in ``tools/<tool>/<tool>.urdf`` with its part meshes in ``tools/<tool>/meshes/``.
In a tool's root link frame the tool lies flat on the plane z = 0 (z up), long side along x,
thinnest side along z, at every joint value.
"""

from __future__ import annotations

from pathlib import Path

TOOLS: tuple[str, ...] = (
    "clamp",
    "longnose_pliers",
    "lineman_pliers_a",
    "lineman_pliers_b",
    "hammer",
    "boxcutter",
    "flashlight",
    "screwdriver",
)
"""Names of the shipped tools (URDF robot names; every part is named ``<tool>_<part>``)."""

TOOL_COLORS: dict[str, tuple[int, int, int]] = {
    "clamp": (235, 120, 20),
    "longnose_pliers": (205, 30, 45),
    "lineman_pliers_a": (35, 90, 205),
    "lineman_pliers_b": (240, 205, 25),
    "hammer": (135, 80, 40),
    "boxcutter": (110, 200, 50),
    "flashlight": (160, 60, 210),
    "screwdriver": (20, 185, 185),
}
"""A distinct RGB colour (0-255) per tool, for rendering synthetic scenes."""

TOOLS_DIR = Path(__file__).resolve().parent / "tools"
"""Folder holding one sub-folder per tool."""


def tool_dir(name: str) -> Path:
    """Folder of a shipped tool.

    Args:
        name: Tool name, one of ``TOOLS``.

    Returns:
        ``.../wbp/assets/tools/<name>``.

    Raises:
        KeyError: ``name`` is not a shipped tool (the message lists the known ones).
    """
    if name not in TOOLS:
        raise KeyError(f"unknown tool {name!r} (known tools: {', '.join(TOOLS)})")
    return TOOLS_DIR / name


def tool_urdf(name: str) -> Path:
    """Path of a shipped tool's URDF, ``.../wbp/assets/tools/<name>/<name>.urdf``.

    Raises:
        KeyError: ``name`` is not a shipped tool (the message lists the known ones).
    """
    return tool_dir(name) / f"{name}.urdf"


__all__ = ["TOOLS", "TOOLS_DIR", "TOOL_COLORS", "tool_dir", "tool_urdf"]
