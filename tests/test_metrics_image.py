"""PSNR and SSIM at the NeRF-paper settings, checked against independent computations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from moenerf.metrics.image import IMAGE_METRIC_PROTOCOL, MSE_FLOOR, SSIM_KWARGS, image_metrics, psnr, ssim


def _pair(h: int = 24, w: int = 20, noise: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth image and a noisy copy, both inside [0, 1] (so clipping leaves them alone)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    gt = np.stack([0.5 + 0.3 * np.sin(4 * xx + c) * np.cos(3 * yy - c) for c in range(3)], axis=-1)
    pred = np.clip(gt + noise * rng.standard_normal(gt.shape), 0.0, 1.0)
    return pred, gt


def mipnerf_ssim(img0: np.ndarray, img1: np.ndarray, max_val: float = 1.0, size: int = 11, sigma: float = 1.5,
                 k1: float = 0.01, k2: float = 0.03) -> float:
    """The mip-NeRF SSIM written out: separable gaussian, valid convolution, clipped variances."""
    hw = size // 2
    g = np.exp(-0.5 * ((np.arange(size) - hw) / sigma) ** 2)
    g /= g.sum()

    def filt(z: np.ndarray) -> np.ndarray:  # [H, W, C] -> [H-10, W-10, C], valid in both axes
        rows = np.stack([np.tensordot(z[i:i + size], g, axes=(0, 0)) for i in range(z.shape[0] - size + 1)])
        return np.stack([np.tensordot(rows[:, j:j + size], g, axes=(1, 0)) for j in range(z.shape[1] - size + 1)], axis=1)

    mu0, mu1 = filt(img0), filt(img1)
    s00 = np.maximum(0.0, filt(img0**2) - mu0**2)
    s11 = np.maximum(0.0, filt(img1**2) - mu1**2)
    s01 = filt(img0 * img1) - mu0 * mu1
    s01 = np.sign(s01) * np.minimum(np.sqrt(s00 * s11), np.abs(s01))
    c1, c2 = (k1 * max_val) ** 2, (k2 * max_val) ** 2
    num = (2 * mu0 * mu1 + c1) * (2 * s01 + c2)
    den = (mu0**2 + mu1**2 + c1) * (s00 + s11 + c2)
    return float(np.mean(num / den))


# ---- PSNR ---------------------------------------------------------------------------------------------
def test_psnr_of_a_known_offset():
    gt = np.full((8, 9, 3), 0.4)
    assert psnr(gt + 0.1, gt) == pytest.approx(20.0, abs=1e-9)  # MSE 0.01
    assert psnr(gt + 0.01, gt) == pytest.approx(40.0, abs=1e-9)


def test_psnr_matches_formula_on_random_images():
    pred, gt = _pair()
    expected = -10 * math.log10(np.mean((pred - gt) ** 2))
    assert psnr(pred, gt) == pytest.approx(expected, rel=1e-12)


def test_psnr_identical_images_is_finite_and_json_safe():
    _, gt = _pair()
    value = psnr(gt, gt)
    assert value == pytest.approx(-10 * math.log10(MSE_FLOOR))
    assert math.isfinite(value)
    json.dumps({"psnr": value}, allow_nan=False)


def test_torch_and_numpy_inputs_agree():
    pred, gt = _pair()
    tp, tg = torch.from_numpy(pred).float(), torch.from_numpy(gt).float()
    assert psnr(tp, tg) == pytest.approx(psnr(pred.astype(np.float32), gt.astype(np.float32)), rel=1e-12)
    assert ssim(tp, tg) == pytest.approx(ssim(pred.astype(np.float32), gt.astype(np.float32)), abs=1e-12)
    assert isinstance(psnr(tp, tg), float) and isinstance(ssim(tp, tg), float)


def test_predictions_are_clipped_to_unit_range():
    gt = np.ones((12, 12, 3))
    gt[:, :6] = 0.0
    over = gt.copy()
    over[:, 6:] = 1.7  # overshoot where the truth is already 1
    over[:, :6] = -0.2
    assert psnr(over, gt) == psnr(gt, gt)
    assert ssim(over, gt) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "pred, gt, message",
    [
        (np.zeros((4, 4)), np.zeros((4, 4)), r"\[H, W, 3\]"),
        (np.zeros((4, 4, 4)), np.zeros((4, 4, 4)), r"\[H, W, 3\]"),
        (np.zeros((4, 4, 3)), np.zeros((4, 5, 3)), "differ in shape"),
        (np.full((4, 4, 3), np.nan), np.zeros((4, 4, 3)), "non-finite"),
    ],
)
def test_bad_inputs_raise_one_clear_error(pred, gt, message):
    with pytest.raises(ValueError, match=message):
        psnr(pred, gt)


# ---- SSIM ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("noise", [0.01, 0.05, 0.2])
def test_ssim_equals_the_mipnerf_formula(noise):
    pred, gt = _pair(noise=noise, seed=int(noise * 100))
    assert ssim(pred, gt) == pytest.approx(mipnerf_ssim(pred, gt), abs=1e-6)


def test_dropping_a_setting_changes_ssim_measurably():
    """If someone drops a kwarg, ssim() leaves the mip-NeRF value: these gaps are what the test above sees."""
    pred, gt = _pair(noise=0.05)
    ref = mipnerf_ssim(pred, gt)
    defaults = float(structural_similarity(gt, pred, channel_axis=-1, data_range=1.0))
    sample_cov = float(structural_similarity(gt, pred, **{**SSIM_KWARGS, "use_sample_covariance": True}))
    uniform = float(structural_similarity(gt, pred, **{**SSIM_KWARGS, "gaussian_weights": False}))
    assert abs(defaults - ref) > 1e-3
    assert abs(uniform - ref) > 1e-3
    assert abs(sample_cov - ref) > 1e-5  # the subtle one: n/(n-1) on the variances
    assert abs(ssim(pred, gt) - ref) < 1e-6


def test_ssim_identical_is_one_and_small_images_are_refused():
    _, gt = _pair()
    assert ssim(gt, gt) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(np.zeros((10, 20, 3)), np.zeros((10, 20, 3)))


# ---- protocol -----------------------------------------------------------------------------------------
def test_protocol_is_json_and_states_the_ssim_settings_used():
    text = json.dumps(IMAGE_METRIC_PROTOCOL, allow_nan=False)
    assert json.loads(text)["ssim"]["kwargs"] == SSIM_KWARGS
    assert SSIM_KWARGS == {"channel_axis": -1, "data_range": 1.0, "gaussian_weights": True, "sigma": 1.5,
                           "use_sample_covariance": False}
    assert IMAGE_METRIC_PROTOCOL["lpips"]["net"] == "alex" and IMAGE_METRIC_PROTOCOL["lpips"]["version"] == "0.1"


def test_image_metrics_without_lpips_model_reports_none():
    pred, gt = _pair()
    out = image_metrics(pred, gt, None)
    assert out["lpips"] is None
    assert out["psnr"] == psnr(pred, gt) and out["ssim"] == ssim(pred, gt)
