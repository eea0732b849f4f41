"""Image metrics (PSNR, SSIM, LPIPS-alex v0.1) and model-size accounting (||w||_0).

FLOPs are counted as the model runs, in :mod:`moenerf.cost`.

The names below load on first use (PEP 562): :mod:`moenerf.metrics.lpips_weights` is
torch-free and imported by the pipeline planner, which must not pull torch in through
this package's ``__init__``.
"""

from __future__ import annotations

from moenerf.lazy import lazy_getattr

_EXPORTS = {
    "IMAGE_METRIC_PROTOCOL": "moenerf.metrics.image",
    "SSIM_KWARGS": "moenerf.metrics.image",
    "image_metrics": "moenerf.metrics.image",
    "psnr": "moenerf.metrics.image",
    "ssim": "moenerf.metrics.image",
    "LPIPS": "moenerf.metrics.lpips",
    "LPIPSUnavailable": "moenerf.metrics.lpips_weights",
    "load_lpips": "moenerf.metrics.lpips",
    "lpips_or_none": "moenerf.metrics.lpips",
    "PARAMETER_CONVENTION": "moenerf.metrics.params",
    "count_nonzero": "moenerf.metrics.params",
}

__all__ = list(_EXPORTS)


__getattr__ = lazy_getattr(__name__, _EXPORTS, globals())
