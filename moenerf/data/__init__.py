"""Scenes: the in-memory Scene, OpenImageIO image I/O, the dataset formats (Blender, NSVF,
LLFF: a reader and a writer each, sharing ``poses`` and ``compositing``), and the simulator.

``load_scene(path)`` reads any of the formats, found by what the folder holds
(:mod:`moenerf.data.formats`).  Names load on first use (PEP 562) so that the torch-free
parts (format detection, used by the pipeline's planner) import without torch.
"""

from __future__ import annotations

from moenerf.lazy import lazy_getattr

_EXPORTS = {
    "Scene": "moenerf.data.scene",
    "Split": "moenerf.data.scene",
    "DatasetError": "moenerf.data.errors",
    "load_blender": "moenerf.data.blender",
    "write_blender": "moenerf.data.blender_writer",
    "load_nsvf": "moenerf.data.nsvf",
    "write_nsvf": "moenerf.data.nsvf_writer",
    "load_llff": "moenerf.data.llff",
    "write_llff": "moenerf.data.llff_writer",
    "load_scene": "moenerf.data.formats",
    "detect_format": "moenerf.data.formats",
}

__all__ = list(_EXPORTS)


__getattr__ = lazy_getattr(__name__, _EXPORTS, globals())
