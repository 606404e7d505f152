"""The Blender side of `flowjax render`: `flowjax_blender.py`, a script for Blender's own
Python (it needs `bpy` and the standard library only: Blender's Python has no JAX),
shipped as package data and copied into every render folder as `blender_import.py`.
flowjax never imports it; tests/test_blender.py runs it in Blender."""

from pathlib import Path

HELPER = Path(__file__).with_name("flowjax_blender.py")
HELPER_NAME = "blender_import.py"


def write_blender_helper(out: Path) -> Path:
    """Copy the Blender import helper into the render folder `out`, atomically."""
    from ..._files._atomic import atomic_write_bytes

    path = Path(out) / HELPER_NAME
    atomic_write_bytes(path, HELPER.read_bytes())
    return path
