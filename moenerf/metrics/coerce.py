"""Image coercion shared by every metric: the leaf that ``image`` and ``lpips`` both import.

Kept apart so the metric modules never import each other for a helper (they used to:
``image`` -> ``lpips`` for the score, ``lpips`` -> ``image`` for this function).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def as_image(x: Any, name: str = "image") -> np.ndarray:
    """A numpy/torch ``[H, W, 3]`` image as a float64 numpy array (not yet clipped)."""
    if hasattr(x, "detach"):  # a torch tensor, without importing torch here
        x = x.detach().to("cpu").double().numpy()
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must be an [H, W, 3] RGB image, got shape {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds non-finite values (NaN or inf)")
    return arr
