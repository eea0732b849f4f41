"""Scenes: the in-memory Scene, OpenImageIO image I/O, the Blender-format
loader and writer, and the scene simulator."""

from moenerf.data.scene import Scene, Split
from moenerf.data.blender import DatasetError, load_blender, write_blender

__all__ = ["Scene", "Split", "DatasetError", "load_blender", "write_blender"]
