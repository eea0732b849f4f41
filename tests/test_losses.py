"""The photometric loss's convention (Eq. 2 over channels too) and PSNR from an MSE."""

import math

import pytest
import torch

from moenerf.losses import photometric_loss
from moenerf.metrics.image import MSE_FLOOR, psnr, psnr_from_mse


def test_photometric_loss_is_the_mean_over_rays_and_channels():
    target = torch.zeros(4, 3)
    rgb = target.clone()
    rgb[0, 0] = 1.0  # one ray, one channel wrong by 1
    # Eq. 2's sum over channels would give 1/4; the mean over channels gives 1/12
    assert photometric_loss(rgb, target).item() == pytest.approx(1 / 12, rel=1e-6)
    rgb = torch.rand(5, 3, dtype=torch.float64)
    target = torch.rand(5, 3, dtype=torch.float64)
    eq2 = ((rgb - target) ** 2).sum(-1).mean()
    torch.testing.assert_close(photometric_loss(rgb, target), eq2 / 3, rtol=1e-12, atol=0.0)


def test_psnr_from_mse_matches_the_image_metric_and_has_its_floor():
    pred, gt = torch.full((4, 4, 3), 0.25), torch.full((4, 4, 3), 0.5)
    assert psnr_from_mse(0.0625) == pytest.approx(psnr(pred, gt), rel=1e-6)
    assert psnr_from_mse(0.01) == pytest.approx(20.0)
    assert psnr_from_mse(0.0) == psnr_from_mse(MSE_FLOOR) == pytest.approx(-10 * math.log10(MSE_FLOOR))
