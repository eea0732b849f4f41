"""The renderer's numerical guarantees against an independent per-ray float64 product form.

The bound tested here (and stated in docs/core.md): for a ray of n samples with colours and
background in [0, 1], every channel of the composited colour and the opacity are within
``(n + 8) * eps`` of the exact value, eps = torch.finfo(dtype).eps; the depth within that
times the ray's largest t.  The reference is itself float64, so comparisons allow its own
error, the same bound with float64's eps, on top.

Why (n + 8) eps: the weight of a sample carries a few roundings (sigma * delta, expm1, the
float64 transmittance cast to dtype, T * alpha, times the colour: <= 6 units of eps/2), the
transmittance's relative error from the rounded optical depths sums to <= eps/2 over a ray
(sum_i T_i alpha_i x_i <= integral of x e^-x = 1), and summing n terms adds <= (n - 1) eps/2;
opacity alike, then 1 - opacity, the background product and the final add.  No *relative*
bound holds: a dark, nearly opaque ray over a white background is a small number made of
a large cancellation (1 - opacity): the dark-ray test below is 9e-4 off relative in float32.
"""

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moenerf.render import Samples, composite, transmittance

BG = (1.0, 1.0, 1.0)


def bound(n: int, dtype: torch.dtype) -> float:
    return (n + 8) * torch.finfo(dtype).eps + (n + 8) * torch.finfo(torch.float64).eps


def reference(sigma, deltas, rgb, t, ray_ids, num_rays, background=BG):
    """Per ray, in Python floats: T_{i+1} = T_i * exp(-tau_i), w_i = T_i * (1 - exp(-tau_i)),
    colour = sum w c + T_final * background (the product form; no cumulative sum, no clamp)."""
    out = [{"rgb": [0.0, 0.0, 0.0], "opacity": 0.0, "depth": 0.0, "T": 1.0} for _ in range(num_rays)]
    for s, d, c, tt, r in zip(sigma.tolist(), deltas.tolist(), rgb.tolist(), t.tolist(), ray_ids.tolist()):
        ray = out[r]
        tau = 0.0 if d == 0 and not math.isnan(s) else max(s * d, 0.0)
        alpha = -math.expm1(-tau)
        w = ray["T"] * alpha
        ray["rgb"] = [acc + w * ci for acc, ci in zip(ray["rgb"], c)]
        ray["opacity"] += w
        ray["depth"] += w * tt
        ray["T"] *= math.exp(-tau)
    rgb_out = torch.tensor([[acc + ray["T"] * b for acc, b in zip(ray["rgb"], background)] for ray in out], dtype=torch.float64)
    return rgb_out, torch.tensor([ray["opacity"] for ray in out], dtype=torch.float64), torch.tensor([ray["depth"] for ray in out], dtype=torch.float64)


def make(sigma, deltas, counts, dtype, rgb=None, requires_grad=False):
    sigma = torch.as_tensor(sigma, dtype=dtype).clone().requires_grad_(requires_grad)
    deltas = torch.as_tensor(deltas, dtype=dtype)
    counts = torch.as_tensor(counts, dtype=torch.long)
    ray_ids = torch.repeat_interleave(torch.arange(len(counts)), counts)
    n = ray_ids.shape[0]
    if rgb is None:
        rgb = torch.rand(n, 3, dtype=torch.float64)
    rgb = torch.as_tensor(rgb, dtype=dtype).clone().requires_grad_(requires_grad)
    t = torch.cumsum(deltas.detach(), 0) + 2.0
    samples = Samples(torch.zeros(n, 3, dtype=dtype), torch.zeros(n, 3, dtype=dtype), ray_ids, t, deltas, len(counts))
    return rgb, sigma, samples


def check_rays(out, samples, rgb, sigma, rays, counts, dtype):
    out = type(out)(out.rgb.detach(), out.depth.detach(), out.opacity.detach(), out.weights.detach(), samples)
    ref_rgb, ref_op, ref_depth = reference(sigma.detach(), samples.deltas, rgb.detach(), samples.t, samples.ray_ids, samples.num_rays)
    t_max = float(samples.t.abs().max()) if len(samples) else 0.0
    for r in rays:
        tol = bound(int(counts[r]), dtype)
        assert torch.isfinite(out.rgb[r]).all() and torch.isfinite(out.opacity[r]) and torch.isfinite(out.depth[r]), r
        assert (out.rgb[r].double() - ref_rgb[r]).abs().max() <= tol, (r, out.rgb[r], ref_rgb[r], tol)
        assert abs(float(out.opacity[r]) - float(ref_op[r])) <= tol, r
        assert abs(float(out.depth[r]) - float(ref_depth[r])) <= tol * max(t_max, 1.0), r


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_nan_in_one_ray_leaves_the_others_exact(dtype):
    torch.manual_seed(3)
    counts = [40, 17, 0, 33]
    n = sum(counts)
    sigma = torch.rand(n, dtype=torch.float64) * 30
    deltas = torch.full((n,), 0.03, dtype=torch.float64)
    rgb = torch.rand(n, 3, dtype=torch.float64)
    clean = make(sigma, deltas, counts, dtype, rgb)
    poisoned_sigma = sigma.clone()
    poisoned_sigma[5] = float("nan")  # the first ray
    dirty = make(poisoned_sigma, deltas, counts, dtype, rgb)
    a, b = composite(*clean, BG), composite(*dirty, BG)
    assert torch.isnan(b.rgb[0]).all()  # the poisoned ray shows it: nothing hides a NaN
    # the same samples at the same places in the batch: the other rays are bit-for-bit unchanged
    assert torch.equal(a.rgb[1:], b.rgb[1:]) and torch.equal(a.opacity[1:], b.opacity[1:]) and torch.equal(a.depth[1:], b.depth[1:])
    check_rays(b, dirty[2], dirty[0], dirty[1], [1, 2, 3], counts, dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_very_opaque_rays_before_a_ray_do_not_change_it(dtype):
    torch.manual_seed(4)
    opaque_rays, length = 300, 64
    ours = torch.rand(50, dtype=torch.float64) * 5  # the ray of interest: optical depth ~ 0.1 per sample
    deltas_ours = torch.full((50,), 0.02, dtype=torch.float64)
    rgb_ours = torch.rand(50, 3, dtype=torch.float64)
    counts = [length] * opaque_rays + [50]
    sigma = torch.cat([torch.full((opaque_rays * length,), 1e30, dtype=torch.float64), ours])
    deltas = torch.cat([torch.full((opaque_rays * length,), 0.5, dtype=torch.float64), deltas_ours])
    rgb = torch.cat([torch.rand(opaque_rays * length, 3, dtype=torch.float64), rgb_ours])
    batch = make(sigma, deltas, counts, dtype, rgb)
    out = composite(*batch, BG)
    check_rays(out, batch[2], batch[0], batch[1], [opaque_rays], counts, dtype)
    # and its transmittance is the one it has alone, in value and in rounding
    alone = make(ours, deltas_ours, [50], dtype, rgb_ours)
    T_batch = transmittance(batch[1], batch[2].deltas, batch[2].ray_ids, len(counts))[-50:]
    T_alone = transmittance(alone[1], alone[2].deltas, alone[2].ray_ids, 1)
    assert torch.equal(T_batch, T_alone)


def test_transmittance_restarts_at_every_ray():
    taus = torch.tensor([1.0, 2.0, 3.0, 10.0, 20.0, 5.0], dtype=torch.float64)
    ids = torch.tensor([0, 0, 0, 2, 2, 3])
    T = transmittance(taus, torch.ones_like(taus), ids, 4)
    expected = torch.exp(-torch.tensor([0.0, 1.0, 3.0, 0.0, 10.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(T, expected, rtol=4 * torch.finfo(torch.float64).eps, atol=0)  # one exp, exact sums


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_infinite_density_over_a_zero_length_interval_is_no_matter(dtype):
    # the sampler's truncated last interval can have delta == 0; sigma = inf there is inf * 0
    rgb, sigma, s = make([2.0, float("inf"), 3.0], [0.1, 0.0, 0.1], [3], dtype, requires_grad=True)
    out = composite(rgb, sigma, s, BG)
    check_rays(out, s, rgb, sigma, [0], [3], dtype)
    out.rgb.sum().backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dark_nearly_opaque_rays_over_white_meet_the_absolute_bound(dtype):
    # the case where a relative bound fails: colour ~ 1e-3 made of 1 - opacity ~ 1e-4
    torch.manual_seed(5)
    counts = [96] * 64
    n = sum(counts)
    sigma = 5 + torch.rand(n, dtype=torch.float64) * 10
    deltas = torch.full((n,), 0.01, dtype=torch.float64)
    rgb = torch.rand(n, 3, dtype=torch.float64) * 1e-3
    batch = make(sigma, deltas, counts, dtype, rgb)
    out = composite(*batch, BG)
    assert float(out.opacity.min()) > 0.999  # nearly opaque indeed
    check_rays(out, batch[2], batch[0], batch[1], range(len(counts)), counts, dtype)


# ----------------------------------------------------------------------------- fuzz

SPECIALS = st.sampled_from([float("inf"), float("nan")])


@st.composite
def packed_batches(draw):
    counts = draw(st.lists(st.integers(0, 64), min_size=1, max_size=6))
    n = sum(counts)
    sigma = draw(st.lists(st.floats(0.0, 1e30), min_size=n, max_size=n))
    deltas = draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n))
    rgb = draw(st.lists(st.tuples(*[st.floats(0.0, 1.0)] * 3), min_size=n, max_size=n))
    if n:  # a few inf / NaN densities
        for _ in range(draw(st.integers(0, 3))):
            sigma[draw(st.integers(0, n - 1))] = draw(SPECIALS)
    return counts, sigma, deltas, rgb


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(batch=packed_batches())
def test_fuzz_packed_batches(dtype, batch):
    counts, sigma, deltas, rgb = batch
    rgb_t, sigma_t, s = make(sigma, deltas, counts, dtype, rgb if rgb else torch.zeros(0, 3), requires_grad=True)
    out = composite(rgb_t, sigma_t, s, BG)
    nan_ray = torch.zeros(len(counts), dtype=torch.bool)
    nan_ray.index_fill_(0, s.ray_ids[torch.isnan(sigma_t.detach())], True)
    finite_rays = [r for r in range(len(counts)) if not nan_ray[r]]
    check_rays(out, s, rgb_t, sigma_t, finite_rays, counts, dtype)
    # gradients of the rays with finite inputs stay finite, whatever the other rays hold
    keep = ~nan_ray
    (out.rgb[keep].sum() + out.opacity[keep].sum()).backward()
    sample_ok = keep[s.ray_ids]
    assert torch.isfinite(sigma_t.grad[sample_ok]).all() and torch.isfinite(rgb_t.grad[sample_ok]).all()


@pytest.mark.parametrize("index", [None, torch.tensor([0, 1, 2])])
def test_a_gate_weight_of_zero_on_an_infinite_density_adds_nothing(index):
    from moenerf.moe.router import Combiner

    weight = torch.tensor([0.0, 0.5, 1.0], requires_grad=True)
    sigma = torch.tensor([float("inf"), 2.0, 3.0], requires_grad=True)
    combiner = Combiner(3, "density", None, torch.float32, "cpu", with_rgb=False)
    combiner.add(index, weight, sigma)
    combiner.add(index, 1.0 - weight, torch.tensor([4.0, 4.0, 4.0]))
    mixed = combiner.sigma()
    assert torch.equal(mixed, torch.tensor([4.0, 3.0, 3.0]))  # small exact sums of exact products
    mixed.sum().backward()
    assert torch.isfinite(weight.grad).all() and torch.isfinite(sigma.grad).all()
