"""Scenes: the in-memory Scene, OpenImageIO image I/O, the Blender-format
loader and writer, and the scene simulator."""

from moenerf.data.scene import Scene, Split

__all__ = ["Scene", "Split"]
