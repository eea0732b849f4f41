"""The LLFF format's writer (the layout is described in :mod:`moenerf.data.llff`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from moenerf.data.images import write_image
from moenerf.data.poses import check_pose, opengl_to_llff

DOWNSCALED = (4, 8)  # images_4/ and images_8/, written when the size divides


def write_llff(root: str | Path, images_rgb, c2w, focal: float, bounds, bits: int = 8) -> Path:
    """Write an LLFF-format folder.

    images_rgb: [N, H, W, 3] in [0, 1] (LLFF images have no alpha: composite first);
    c2w: [N, 4, 4] OpenGL camera-to-world; bounds: [N, 2] near/far scene depth per view.
    Views go to ``images/<i:03d>.png`` in row order; ``images_4``/``images_8`` hold k x k
    block means of the float images when H and W divide by k.  Returns ``root``.
    """
    root = Path(root)
    images = np.asarray(images_rgb, dtype=np.float32)
    poses = np.asarray(c2w, dtype=np.float64)
    bounds = np.asarray(bounds, dtype=np.float64)
    n, h, w = images.shape[:3]
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images_rgb must be [N, H, W, 3], got {images.shape}")
    if poses.shape != (n, 4, 4) or bounds.shape != (n, 2):
        raise ValueError(f"c2w must be [{n}, 4, 4] and bounds [{n}, 2], got {poses.shape} and {bounds.shape}")
    for i, pose in enumerate(poses):
        check_pose(pose, f"view {i}")
    mats = np.concatenate([opengl_to_llff(poses), np.broadcast_to(np.array([h, w, focal], float)[None, :, None], (n, 3, 1))], axis=2)
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", np.concatenate([mats.reshape(n, 15), bounds], axis=1))
    for i, image in enumerate(images):
        write_image(root / "images" / f"{i:03d}.png", image, bits=bits)
        for k in DOWNSCALED:
            if h % k == 0 and w % k == 0:
                small = image.reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3))
                write_image(root / f"images_{k}" / f"{i:03d}.png", small, bits=bits)
    return root
