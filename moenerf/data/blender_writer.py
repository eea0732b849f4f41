"""The NeRF Blender format's writer (the reader is :mod:`moenerf.data.blender`, the layout is
described there).  The simulator writes through it, so its output exercises the real reader."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from moenerf.data.images import write_image
from moenerf.data.poses import check_pose


def _as_numpy(x, dtype) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def write_blender(
    root: str | Path,
    splits: Mapping[str, Mapping],
    camera_angle_x: float,
    aabb=None,
    near: float | None = None,
    far: float | None = None,
    extra_meta: Mapping | None = None,
    bits: int = 8,
) -> Path:
    """Write a Blender-format folder.

    splits: ``{name: {"images_rgba": [N, H, W, 4] float straight alpha in [0, 1],
    "c2w": [N, 4, 4] OpenGL camera-to-world, "names": optional list of N file stems}}``.
    A split with zero frames is not written (the loader treats a missing val as empty).
    Images go to ``root/<split>/<name>.png`` (``r_<i>`` by default) as ``bits``-bit PNG;
    ``file_path`` is ``./<split>/<name>``.  ``aabb``, ``near``, ``far`` and ``extra_meta``
    are written into every JSON.  Returns ``root``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    header: dict = {"camera_angle_x": float(camera_angle_x)}
    if near is not None:
        header["near"] = float(near)
    if far is not None:
        header["far"] = float(far)
    if aabb is not None:
        box = _as_numpy(aabb, np.float64)
        if box.shape != (2, 3):
            raise ValueError(f"aabb must have shape [2, 3], got {box.shape}")
        header["aabb"] = box.tolist()
    for key, value in (extra_meta or {}).items():
        if key in ("frames", "camera_angle_x"):
            raise ValueError(f"extra_meta may not override {key!r}")
        header[key] = value
    for split, data in splits.items():
        images = _as_numpy(data["images_rgba"], np.float32)
        poses = _as_numpy(data["c2w"], np.float64)
        if images.ndim != 4 or images.shape[-1] != 4:
            raise ValueError(f"split {split!r}: images_rgba must be [N, H, W, 4], got {images.shape}")
        if poses.shape != (images.shape[0], 4, 4):
            raise ValueError(f"split {split!r}: c2w must be [{images.shape[0]}, 4, 4], got {poses.shape}")
        names = list(data.get("names") or [f"r_{i}" for i in range(images.shape[0])])
        if len(names) != images.shape[0]:
            raise ValueError(f"split {split!r}: {len(names)} names for {images.shape[0]} images")
        if images.shape[0] == 0:
            # No file at all rather than an empty one: the loader reads a missing
            # val as empty and a stale file from an earlier run must not survive.
            (root / f"transforms_{split}.json").unlink(missing_ok=True)
            continue
        frames = []
        for name, image, pose in zip(names, images, poses):
            check_pose(pose, f"split {split!r} frame {name!r}")
            write_image(root / split / f"{name}.png", image, bits=bits)
            frames.append({"file_path": f"./{split}/{name}", "rotation": 0.0, "transform_matrix": pose.tolist()})
        with open(root / f"transforms_{split}.json", "w", encoding="utf-8") as f:
            json.dump({**header, "frames": frames}, f, indent=2)
            f.write("\n")
    return root
