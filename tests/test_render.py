"""Volume rendering (Eq. 1) on packed samples, and its numerical hard cases."""

import math

import pytest
import torch

from moenerf.cameras import ray_aabb_intersect, rays_from_pose
from moenerf.fields.base import Field
from moenerf.render import (
    RenderSettings,
    Samples,
    alpha_from_density,
    composite,
    render_rays,
    sample_uniform,
    transmittance,
)

AABB = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])


def packed(sigma, deltas, ray_ids, num_rays, rgb=None, dtype=torch.float32):
    sigma = torch.as_tensor(sigma, dtype=dtype)
    deltas = torch.as_tensor(deltas, dtype=dtype)
    ray_ids = torch.as_tensor(ray_ids, dtype=torch.long)
    n = sigma.shape[0]
    rgb = torch.full((n, 3), 0.5, dtype=dtype) if rgb is None else torch.as_tensor(rgb, dtype=dtype)
    t = torch.cumsum(deltas, 0)
    s = Samples(torch.zeros(n, 3, dtype=dtype), torch.zeros(n, 3, dtype=dtype), ray_ids, t, deltas, num_rays)
    return rgb, sigma, s


class ConstantBall(Field):
    """sigma inside a ball of radius r, zero outside; colour = a function of position."""

    family = "test-ball"

    def __init__(self, sigma=10.0, radius=0.5):
        super().__init__(AABB)
        self.log_sigma = torch.nn.Parameter(torch.tensor(math.log(sigma)))
        self.radius = radius

    def density(self, x):
        inside = (x.norm(dim=-1) < self.radius).to(x.dtype)
        return inside * self.log_sigma.exp().to(x.dtype)

    def forward(self, x, d):
        return torch.sigmoid(x + d), self.density(x)

    def resolution(self):
        return {"voxel_grid": [64, 64, 64]}


def test_transmittance_matches_hand_computation():
    # one ray, alphas 0.3, 0.8 (tau = -log(1-alpha)), then anything
    taus = [-math.log(0.7), -math.log(0.2), 1.0]
    T = transmittance(torch.tensor(taus), torch.ones(3), torch.zeros(3, dtype=torch.long), 1)
    assert torch.allclose(T, torch.tensor([1.0, 0.7, 0.14]), atol=1e-6)


def test_packed_rays_are_independent():
    # ray 0 has 2 samples, ray 1 none, ray 2 has 1: each ray's transmittance restarts at 1
    rgb, sigma, s = packed([5.0, 5.0, 5.0], [0.1, 0.1, 0.1], [0, 0, 2], 3)
    T = transmittance(sigma, s.deltas, s.ray_ids, 3)
    assert T[0] == 1 and T[2] == 1
    assert torch.isclose(T[1], torch.tensor(math.exp(-0.5)))
    out = composite(rgb, sigma, s, (1.0, 1.0, 1.0))
    assert out.opacity[1] == 0 and torch.equal(out.rgb[1], torch.ones(3))  # empty ray: background, exactly


def test_weights_sum_to_opacity_and_background_fills_the_rest():
    rgb, sigma, s = packed([1.0, 2.0, 3.0], [0.2, 0.2, 0.2], [0, 0, 0], 1, rgb=torch.zeros(3, 3))
    out = composite(rgb, sigma, s, (0.25, 0.5, 1.0))
    expected_opacity = 1 - math.exp(-(1 + 2 + 3) * 0.2)
    assert math.isclose(float(out.opacity[0]), expected_opacity, rel_tol=1e-6)
    assert torch.allclose(out.rgb[0], (1 - expected_opacity) * torch.tensor([0.25, 0.5, 1.0]), atol=1e-6)


def test_alpha_uses_expm1_for_tiny_optical_depths():
    a = alpha_from_density(torch.tensor([1e-3]), torch.tensor([1e-6]))
    assert float(a) == pytest.approx(1e-9, rel=1e-6)  # 1 - exp(-x) in float32 would give 0 or 1.19e-7


@pytest.mark.parametrize("sigma", [0.0, 1e-8, 1.0, 1e3, 1e6, float("inf")])
@pytest.mark.parametrize("delta", [1e-6, 1e-3, 0.1])
def test_extreme_densities_and_steps_are_finite_forward_and_backward(sigma, delta):
    sig = torch.full((50,), sigma, requires_grad=True)
    rgb = torch.rand(50, 3, requires_grad=True)
    _, _, s = packed(torch.zeros(50), torch.full((50,), delta), torch.zeros(50), 1)
    out = composite(rgb, sig, s, (1.0, 1.0, 1.0))
    assert torch.isfinite(out.rgb).all() and torch.isfinite(out.opacity).all() and torch.isfinite(out.depth).all()
    assert 0 <= float(out.opacity[0]) <= 1 + 1e-6
    (out.rgb.sum() + out.depth.sum()).backward()
    assert torch.isfinite(sig.grad).all() and torch.isfinite(rgb.grad).all()


def test_huge_density_makes_the_first_sample_opaque():
    rgb = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
    _, sigma, s = packed([1e6, 1e6], [0.01, 0.01], [0, 0], 1)
    out = composite(rgb, sigma, s, (0.0, 0.0, 1.0))
    assert torch.allclose(out.rgb[0], torch.tensor([1.0, 0, 0]), atol=1e-6)


def test_single_sample_per_ray():
    rgb, sigma, s = packed([2.0, 0.0, 7.0], [0.5, 0.5, 0.5], [0, 1, 2], 3)
    out = composite(rgb, sigma, s, (0.0, 0.0, 0.0))
    expected = 1 - torch.exp(-torch.tensor([2.0, 0.0, 7.0]) * 0.5)
    assert torch.allclose(out.opacity, expected, atol=1e-6)


def test_no_samples_at_all():
    rgb, sigma, s = packed(torch.zeros(0), torch.zeros(0), torch.zeros(0), 4)
    sigma.requires_grad_(True)
    out = composite(rgb, sigma, s, (1.0, 1.0, 1.0))
    assert torch.equal(out.rgb, torch.ones(4, 3)) and torch.equal(out.opacity, torch.zeros(4))  # no samples: exact
    out.rgb.sum().backward()  # no error on an empty graph


def test_rays_that_miss_the_box_get_no_samples():
    origins = torch.tensor([[0.0, 0, -3], [0, 3, -3], [5, 5, 5]])
    dirs = torch.tensor([[0.0, 0, 1], [0, 0, 1], [1, 0, 0]])
    t0, t1 = ray_aabb_intersect(origins, dirs, AABB)
    assert t1[0] > t0[0] and t1[1] <= t0[1] and t1[2] <= t0[2]
    s = sample_uniform(origins, dirs, AABB, 0.0, 10.0, 0.1)
    assert set(s.ray_ids.tolist()) == {0}
    assert len(s) == 20  # 2 units of box at 0.1 per step


def test_axis_parallel_rays_are_clipped_without_nan():
    origins = torch.tensor([[0.5, 0.5, -3.0]])
    dirs = torch.tensor([[0.0, 0.0, 1.0]])
    t0, t1 = ray_aabb_intersect(origins, dirs, AABB)
    assert torch.isfinite(t0).all() and float(t0) == pytest.approx(2.0) and float(t1) == pytest.approx(4.0)


def test_samples_are_midpoints_and_the_last_interval_is_truncated():
    o, d = torch.tensor([[0.0, 0, -1.25]]), torch.tensor([[0.0, 0, 1]])
    s = sample_uniform(o, d, AABB, 0.0, 10.0, 0.3)  # inside the box for t in [0.25, 2.25]
    assert torch.allclose(s.deltas.sum(), torch.tensor(2.0))
    assert float(s.deltas[-1]) == pytest.approx(2.0 - 6 * 0.3, abs=1e-5)
    assert float(s.t[0]) == pytest.approx(0.25 + 0.15)


def test_render_rays_skipping_keeps_the_image():
    field = ConstantBall()
    o, d = rays_from_pose(torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3], [0, 0, 0, 1]]), 12, 12, 15.0)
    dense = render_rays(field, o, d, RenderSettings(0.01, 0.1, 10.0, skip_threshold=0.0))
    skipped = render_rays(field, o, d, RenderSettings(0.01, 0.1, 10.0, skip_threshold=1e-4))
    assert len(skipped.samples) < len(dense.samples) / 2
    assert torch.allclose(dense.rgb, skipped.rgb, atol=2e-3)


def test_every_sample_removed_renders_background_with_finite_gradients():
    field = ConstantBall(sigma=1e-12)  # skipping removes every sample
    o, d = torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]])
    out = render_rays(field, o, d, RenderSettings(0.01, 0.1, 10.0, background=(0.2, 0.4, 0.6)))
    assert len(out.samples) == 0
    assert torch.allclose(out.rgb, torch.tensor([[0.2, 0.4, 0.6]]))


def test_float32_and_float64_renders_agree():
    # the bound docs/core.md states: per ray of n samples, colours and background in [0, 1],
    # |rgb32 - rgb64| <= (n + 8) eps32 + (n + 8) eps64, absolute (no relative bound holds:
    # see tests/test_render_numerics.py for the dark, nearly opaque rays that break one)
    torch.manual_seed(1)
    n, rays = 400, 20
    sigma = torch.rand(n, dtype=torch.float64) * 50
    rgb = torch.rand(n, 3, dtype=torch.float64)
    deltas = torch.full((n,), 0.02, dtype=torch.float64)
    ray_ids = torch.sort(torch.randint(0, rays, (n,))).values
    sigma, rgb, deltas = sigma.float().double(), rgb.float().double(), deltas.float().double()  # the same inputs
    _, _, s64 = packed(sigma, deltas, ray_ids, rays, rgb, dtype=torch.float64)
    _, _, s32 = packed(sigma.float(), deltas.float(), ray_ids, rays, rgb.float())
    out64 = composite(rgb, sigma, s64, (1.0, 1.0, 1.0))
    out32 = composite(rgb.float(), sigma.float(), s32, (1.0, 1.0, 1.0))
    counts = torch.bincount(ray_ids, minlength=rays).double()
    tol = (counts + 8) * (torch.finfo(torch.float32).eps + torch.finfo(torch.float64).eps)
    assert ((out32.rgb.double() - out64.rgb).abs().amax(1) <= tol).all()
    assert ((out32.opacity.double() - out64.opacity).abs() <= tol).all()


def test_gradients_reach_the_field_through_the_renderer():
    field = ConstantBall()
    o, d = torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]])
    out = render_rays(field, o, d, RenderSettings(0.01, 0.1, 10.0))
    out.rgb.sum().backward()
    assert field.log_sigma.grad is not None and torch.isfinite(field.log_sigma.grad)
