"""Image metrics (PSNR, SSIM, LPIPS-alex v0.1) and model-size accounting (||w||_0).

FLOPs are counted as the model runs, in :mod:`moenerf.cost`.
"""

from moenerf.metrics.image import IMAGE_METRIC_PROTOCOL, SSIM_KWARGS, image_metrics, psnr, ssim
from moenerf.metrics.lpips import LPIPS, LPIPSUnavailable, load_lpips, lpips_or_none
from moenerf.metrics.params import PARAMETER_CONVENTION, count_nonzero

__all__ = [
    "IMAGE_METRIC_PROTOCOL",
    "SSIM_KWARGS",
    "image_metrics",
    "psnr",
    "ssim",
    "LPIPS",
    "LPIPSUnavailable",
    "load_lpips",
    "lpips_or_none",
    "PARAMETER_CONVENTION",
    "count_nonzero",
]
