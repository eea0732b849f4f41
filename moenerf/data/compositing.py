"""Straight-alpha images onto a background, with area downscaling: what every reader does to pixels.

Alpha is straight: ``rgb * a + background * (1 - a)``.  Downscaling averages ``k x k``
blocks of premultiplied colour and of alpha, then composites, which equals compositing
at full resolution and then averaging.
"""

from __future__ import annotations

import numpy as np

BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}


def to_rgba(pixels: np.ndarray) -> np.ndarray:
    """[H, W, C] with C in {1, 2, 3, 4} -> straight-alpha RGBA [H, W, 4]."""
    channels = pixels.shape[2]
    if channels == 1:
        return np.concatenate([np.repeat(pixels, 3, axis=2), np.ones_like(pixels)], axis=2)
    if channels == 2:
        return np.concatenate([np.repeat(pixels[..., :1], 3, axis=2), pixels[..., 1:]], axis=2)
    if channels == 3:
        return np.concatenate([pixels, np.ones_like(pixels[..., :1])], axis=2)
    return pixels[..., :4]


def composite_rgba(rgba: np.ndarray, background, downscale: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Alpha "over" (not volume compositing: that is :func:`moenerf.render.composite`).

    Straight-alpha RGBA [H, W, 4] -> (rgb on background [H/k, W/k, 3], alpha [H/k, W/k]).

    Downscaling averages premultiplied colour and alpha over k x k blocks (area
    filter), so the result equals compositing first and averaging after.
    """
    rgba = np.clip(np.asarray(rgba, dtype=np.float32), 0.0, 1.0)
    alpha = rgba[..., 3:4]
    premult = rgba[..., :3] * alpha
    if downscale > 1:
        h, w = rgba.shape[0] // downscale, rgba.shape[1] // downscale
        premult = premult.reshape(h, downscale, w, downscale, 3).mean(axis=(1, 3))
        alpha = alpha.reshape(h, downscale, w, downscale, 1).mean(axis=(1, 3))
    bg = np.asarray(background, dtype=np.float32)
    rgb = premult + bg * (1.0 - alpha)
    return np.clip(rgb, 0.0, 1.0).astype(np.float32), alpha[..., 0].astype(np.float32)


def check_background(background: str) -> tuple[float, float, float]:
    if background not in BACKGROUNDS:
        raise ValueError(f"background must be one of {sorted(BACKGROUNDS)}, got {background!r}")
    return BACKGROUNDS[background]


def check_downscale(downscale) -> int:
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise ValueError(f"downscale must be a positive integer, got {downscale!r}")
    return downscale


def read_view(path, where: str, background, downscale: int, size: tuple[int, int] | None):
    """One view of a dataset folder: ``(rgb, alpha, size)``, the image at ``path`` composited on
    ``background`` and box-downscaled by ``downscale``.  ``size`` is the first view's (H, W), None
    for the first view itself.  An unreadable image, a size that ``downscale`` does not divide, or a
    size other than the first view's is a :class:`~moenerf.data.errors.DatasetError` naming ``where``."""
    from moenerf.data.errors import fail
    from moenerf.data.images import ImageReadError, read_image

    try:
        pixels = read_image(path)
    except ImageReadError as e:
        raise fail(f"{where}: unreadable image: {e}") from None
    if size is None:
        size = pixels.shape[:2]
        if size[0] % downscale or size[1] % downscale:
            raise fail(f"{where}: image size {size[1]}x{size[0]} is not divisible by downscale {downscale}")
    elif pixels.shape[:2] != size:
        raise fail(f"{where}: image size {pixels.shape[1]}x{pixels.shape[0]} differs from the first view's {size[1]}x{size[0]}")
    rgb, alpha = composite_rgba(to_rgba(pixels), background, downscale)
    return rgb, alpha, size
