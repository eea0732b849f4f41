"""The NSVF format's writer (the layout is described in :mod:`moenerf.data.nsvf`).

Numbers are written with 17 significant digits, so a float64 pose, focal or box reads
back bit-identical; poses are stored in OpenCV axes, converted exactly (sign flips)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from moenerf.data.images import write_image
from moenerf.data.nsvf import SPLIT_PREFIX
from moenerf.data.poses import check_pose, opengl_to_opencv


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def write_nsvf(
    root: str | Path,
    splits: Mapping[str, Mapping],
    focal: float,
    width: int,
    height: int,
    aabb=None,
    principal: tuple[float, float] | None = None,
    bits: int = 8,
) -> Path:
    """Write an NSVF-format folder.

    splits: ``{"train"|"val"|"test": {"images_rgba": [N, H, W, 4] straight alpha in [0, 1],
    "c2w": [N, 4, 4] OpenGL camera-to-world}}``; view i of split s goes to
    ``rgb/<k>_<i:04d>.png`` and ``pose/<k>_<i:04d>.txt`` (k = 0, 1, 2).  ``intrinsics.txt``
    is the 4x4 camera matrix (principal point: the image centre unless given); ``bbox.txt``
    the box with a voxel size of 1/32 of its largest side.  Returns ``root``.
    """
    root = Path(root)
    (root / "pose").mkdir(parents=True, exist_ok=True)
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    cx, cy = (0.5 * width, 0.5 * height) if principal is None else principal
    K = np.array([[focal, 0.0, cx, 0.0], [0.0, focal, cy, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    (root / "intrinsics.txt").write_text("\n".join(_fmt(row) for row in K) + "\n")
    if aabb is not None:
        box = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
        voxel = float((box[1] - box[0]).max()) / 32.0
        (root / "bbox.txt").write_text(_fmt([*box[0], *box[1], voxel]) + "\n")
    for split, data in splits.items():
        if split not in SPLIT_PREFIX:
            raise ValueError(f"NSVF has splits {sorted(SPLIT_PREFIX)}, got {split!r}")
        images = np.asarray(data["images_rgba"], dtype=np.float32)
        poses = np.asarray(data["c2w"], dtype=np.float64)
        if images.ndim != 4 or images.shape[1:] != (height, width, 4):
            raise ValueError(f"split {split!r}: images_rgba must be [N, {height}, {width}, 4], got {images.shape}")
        if poses.shape != (images.shape[0], 4, 4):
            raise ValueError(f"split {split!r}: c2w must be [{images.shape[0]}, 4, 4], got {poses.shape}")
        for i, (image, pose) in enumerate(zip(images, poses)):
            stem = f"{SPLIT_PREFIX[split]}{i:04d}"
            check_pose(pose, f"split {split!r} view {i}")
            write_image(root / "rgb" / f"{stem}.png", image, bits=bits)
            (root / "pose" / f"{stem}.txt").write_text("\n".join(_fmt(row) for row in opengl_to_opencv(pose)) + "\n")
    return root
