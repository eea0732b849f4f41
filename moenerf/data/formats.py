"""Which dataset format a folder holds, and one entry point that loads any of them.

A folder is recognised by its marker files (:data:`MARKERS`): Blender's
``transforms_train.json``, NSVF's ``intrinsics.txt`` with ``pose/``, LLFF's
``poses_bounds.npy``.  Detection is torch-free (the pipeline's planner validates
``scene.path`` with it); the readers are imported only by :func:`load_scene`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from moenerf.data.errors import DatasetError, fail

FORMATS = ("blender", "nsvf", "llff")
MARKERS = {"blender": ("transforms_train.json",), "nsvf": ("intrinsics.txt", "pose"), "llff": ("poses_bounds.npy",)}


def detect_format(root: str | Path) -> str:
    """The format of a dataset folder, from what it holds; a one-line error when none or several match."""
    root = Path(root)
    if not root.is_dir():
        raise fail(f"{root}: dataset folder does not exist")
    found = [name for name, files in MARKERS.items() if all((root / f).exists() for f in files)]
    if len(found) == 1:
        return found[0]
    wanted = "; ".join(f"{name}: {' + '.join(files)}" for name, files in MARKERS.items())
    if not found:
        raise fail(f"{root}: not a dataset folder of a known format (looked for {wanted})")
    raise fail(f"{root}: holds the files of several formats ({', '.join(found)}); choose one with --format")


def check_format(name: str | None) -> str | None:
    if name is not None and name not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {name!r}")
    return name


def load_scene(root: str | Path, format: str | None = None, background: str = "white", downscale: int = 1,
               ndc: bool | None = None, **kwargs: Any):
    """Load a dataset folder of any format (``format`` None: detected).  ``ndc`` applies to
    LLFF only (None: its default, NDC rays); other keyword arguments go to the reader."""
    fmt = check_format(format) or detect_format(root)
    if fmt == "llff":
        from moenerf.data.llff import load_llff

        return load_llff(root, background=background, downscale=downscale, ndc=True if ndc is None else bool(ndc), **kwargs)
    if ndc:
        raise ValueError(f"NDC rays are for forward-facing LLFF scenes; {root} is a {fmt} folder")
    if fmt == "nsvf":
        from moenerf.data.nsvf import load_nsvf

        return load_nsvf(root, background=background, downscale=downscale, **kwargs)
    from moenerf.data.blender import load_blender

    return load_blender(root, background=background, downscale=downscale, **kwargs)
