"""The renderer's native passes (moenerf/fields/native/render.c) against the PyTorch path.

Tolerances.  The sampler repeats sample_uniform's float32 operations one by one (+, *, /, min,
none contracted), so its values match to the last bits; it is compared at atol 1e-6 on
coordinates of size ~3 (a few ulps), not bit for bit.  Which samples an occupancy grid keeps
is a comparison of such values with voxel faces: the rays with a sample within 1e-3 of a voxel
face are left out, so a few ulps cannot move a sample across one and the kept sets must be
equal.  The exclusive sums add the same float64 terms in the same order: rtol 1e-12."""

from __future__ import annotations

import pytest
import torch

from moenerf import render
from moenerf.fields import native
from moenerf.occupancy import OccupancyGrid

needs_native = pytest.mark.skipif(native._compiler() is None, reason="no C compiler on this machine")

FIELDS = ("positions", "directions", "ray_ids", "t", "deltas")
BOX = torch.tensor([[-1.3, -0.7, -1.1], [1.2, 0.9, 1.4]])


def _rays(n: int = 3000, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=g) * 3
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g) - 0.2 * origins, dim=-1)
    return origins, dirs


def _torch_path(fn, *args, **kwargs):
    lib, native._lib = native._lib, None  # what runs without the library
    try:
        return fn(*args, **kwargs)
    finally:
        native._lib = lib


def _grid(resolution: int = 23, seed: int = 2) -> OccupancyGrid:
    grid = OccupancyGrid(BOX, resolution)
    grid.occupied = torch.rand((resolution,) * 3, generator=torch.Generator().manual_seed(seed)) > 0.5
    return grid


def _clear_of_faces(origins, dirs, step, jitter, grid: OccupancyGrid, margin: float = 1e-3):
    """The rays none of whose samples lies within ``margin`` voxels of a voxel face or of the box."""
    s = render.sample_uniform(origins, dirs, BOX, 0.1, 6.0, step, 1024, jitter)
    u = (s.positions - grid.aabb[0]) / (grid.aabb[1] - grid.aabb[0]) * grid.resolution
    near_face = ((u - u.round()).abs() < margin).any(dim=-1)
    bad = torch.zeros(origins.shape[0], dtype=torch.bool)
    bad[s.ray_ids[near_face]] = True
    return ~bad


def _assert_same_samples(a: render.Samples, b: render.Samples) -> None:
    assert len(a) == len(b) and a.num_rays == b.num_rays
    assert torch.equal(a.ray_ids, b.ray_ids)
    for name in ("positions", "directions", "t", "deltas"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-6, msg=name)


@needs_native
@pytest.mark.parametrize("step", [0.013, 1 / 61])
@pytest.mark.parametrize("jittered", [False, True])
def test_native_samples_equal_the_torch_path(step, jittered):
    origins, dirs = _rays()
    jitter = torch.rand(origins.shape[0], generator=torch.Generator().manual_seed(4)) if jittered else None
    assert native.applies_to_rays(origins, dirs)
    ours = render.sample_occupied(origins, dirs, BOX, 0.1, 6.0, step, 1024, jitter)
    ref = _torch_path(render.sample_uniform, origins, dirs, BOX, 0.1, 6.0, step, 1024, jitter)
    assert len(ref) > 10_000  # most rays cross the box, tens of samples each
    _assert_same_samples(ours, ref)


@needs_native
@pytest.mark.parametrize("jittered", [False, True])
def test_native_sampling_keeps_what_the_occupancy_grid_keeps(jittered):
    grid, step = _grid(), 0.0217
    origins, dirs = _rays()
    jitter = torch.rand(origins.shape[0], generator=torch.Generator().manual_seed(5)) if jittered else None
    clear = _clear_of_faces(origins, dirs, step, jitter, grid)
    assert clear.float().mean() > 0.5
    origins, dirs = origins[clear], dirs[clear]
    jitter = jitter[clear] if jitter is not None else None
    assert native.applies_to_rays(origins, dirs, grid.occupied, grid.aabb)
    ours = render.sample_occupied(origins, dirs, BOX, 0.1, 6.0, step, 1024, jitter, grid)
    every = _torch_path(render.sample_uniform, origins, dirs, BOX, 0.1, 6.0, step, 1024, jitter)
    kept = grid.query(every.positions)
    assert 0.2 < kept.float().mean() < 0.8  # the grid drops some samples and keeps others
    _assert_same_samples(ours, every.select(kept))
    # and the fallback of sample_occupied is the same query
    _assert_same_samples(ours, _torch_path(render.sample_occupied, origins, dirs, BOX, 0.1, 6.0, step, 1024, jitter, grid))


@needs_native
def test_a_point_outside_the_grid_box_is_dropped():
    # the grid's box can be smaller than the sampling box (a mixture's filter): outside it is empty
    grid = OccupancyGrid(torch.tensor([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]]), 8)  # all occupied
    origins = torch.tensor([[-3.0, 0.01, 0.02]])
    dirs = torch.tensor([[1.0, 0.0, 0.0]])
    s = render.sample_occupied(origins, dirs, BOX, 0.0, 10.0, 0.1, 1024, None, grid)
    assert len(s) > 0 and bool((s.positions[:, 0].abs() <= 0.5).all())
    every = render.sample_occupied(origins, dirs, BOX, 0.0, 10.0, 0.1, 1024, None, None)
    assert len(every) == 25  # x from -1.3 to 1.2 at 0.1
    assert len(s) == int(((every.positions[:, 0] >= -0.5) & (every.positions[:, 0] <= 0.5)).sum())


@needs_native
def test_rays_without_samples_give_an_empty_batch():
    origins = torch.tensor([[0.0, 5.0, 0.0], [float("nan"), 0.0, 0.0]])
    dirs = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # away from the box; NaN
    s = render.sample_occupied(origins, dirs, BOX, 0.1, 6.0, 0.05, 1024, None, _grid())
    assert len(s) == 0 and s.positions.shape == (0, 3) and s.num_rays == 2


@needs_native
def test_native_exclusive_sums_and_their_gradient_equal_the_table():
    origins, dirs = _rays(800)
    s = render.sample_uniform(origins, dirs, BOX, 0.1, 6.0, 0.02, 1024, None)
    g = torch.Generator().manual_seed(6)
    values = torch.rand(len(s), generator=g, dtype=torch.float64) * 3
    values[::97] = float("inf")  # an opaque sample: what follows on its ray is inf, no other ray
    ours_in = values.clone().requires_grad_()
    ref_in = values.clone().requires_grad_()
    assert native.applies_to_sums(ours_in, s.ray_ids)
    ours = render.segmented_exclusive_sum(ours_in, s.ray_ids, s.num_rays)
    ref = render._segmented_exclusive_sum_table(ref_in, s.ray_ids, s.num_rays)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=0)
    assert bool(torch.isinf(ours).any()) and bool(torch.isfinite(ours).any())
    weights = torch.randn(len(s), generator=g, dtype=torch.float64)
    finite = torch.isfinite(ref)
    (ours[finite] * weights[finite]).sum().backward()
    (ref[finite] * weights[finite]).sum().backward()
    torch.testing.assert_close(ours_in.grad, ref_in.grad, rtol=1e-12, atol=1e-12)


@needs_native
def test_a_nan_stays_on_its_ray():
    ray_ids = torch.tensor([0, 0, 0, 1, 1, 2])
    values = torch.tensor([1.0, float("nan"), 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    out = render.segmented_exclusive_sum(values, ray_ids, 3)
    assert out[:2].tolist() == [0.0, 1.0] and bool(torch.isnan(out[2]))
    assert out[3:].tolist() == [0.0, 3.0, 0.0]


@needs_native
def test_a_rendered_batch_and_its_gradient_match_the_torch_path():
    # render_rays end to end: native sampling, filtering and sums against the PyTorch path
    from moenerf.fields.dense_grid import DenseGridField

    torch.manual_seed(0)
    field = DenseGridField(BOX, num_voxels=12**3, mlp_hidden=16, alpha_init=0.2, upsample_steps=())
    origins, dirs = _rays(400, seed=7)
    grid = _grid(16, seed=8)
    settings = render.RenderSettings(0.03, 0.1, 6.0, skip_threshold=1e-4)
    clear = _clear_of_faces(origins, dirs, settings.step_size, None, grid)
    origins, dirs = origins[clear], dirs[clear]

    def run(fn):
        field.zero_grad(set_to_none=True)
        out = fn(render.render_rays, field, origins, dirs, settings, grid)
        out.rgb.square().sum().backward()
        return out.rgb.detach(), {n: p.grad.clone() for n, p in field.named_parameters() if p.grad is not None}

    rgb, grads = run(lambda f, *a: f(*a))
    ref_rgb, ref_grads = run(_torch_path)
    torch.testing.assert_close(rgb, ref_rgb, rtol=0, atol=1e-5)
    assert grads.keys() == ref_grads.keys() and grads
    for name in grads:
        torch.testing.assert_close(grads[name], ref_grads[name], rtol=1e-4, atol=1e-5, msg=name)


@needs_native
@pytest.mark.parametrize("num_freqs", [1, 4, 6])
def test_the_encoding_rows_are_the_torch_path_s_values(num_freqs):
    # the C pass only copies the sines and cosines PyTorch computed into the output's columns:
    # the same values, compared exactly; the gradient reads them back from the output
    from moenerf.fields.encoding import positional_encoding

    x = torch.randn(1000, 3, generator=torch.Generator().manual_seed(9)) * 2
    out = positional_encoding(x, num_freqs)
    ref = _torch_path(positional_encoding, x, num_freqs)
    assert out.shape == (1000, 3 * (1 + 2 * num_freqs)) and torch.equal(out, ref)
    torch.testing.assert_close(out[:, 3 : 3 + 3 * num_freqs].reshape(1000, 3, num_freqs)[:, :, 0], torch.sin(x))
    xg, xr = x.clone().requires_grad_(), x.clone().requires_grad_()
    g = torch.randn(1000, out.shape[1], generator=torch.Generator().manual_seed(10))
    (positional_encoding(xg, num_freqs) * g).sum().backward()
    (_torch_path(positional_encoding, xr, num_freqs) * g).sum().backward()
    assert torch.equal(xg.grad, xr.grad)


@needs_native
@pytest.mark.parametrize("m", [1, 2, 3, 5, 64])
def test_the_top_k_order_is_the_stable_descending_sort_s(m):
    # ties (values on a coarse lattice), NaN, +-inf and -0.0 against 0.0: the same first k indices
    gen = torch.Generator().manual_seed(m)
    probs = torch.randint(-2, 3, (2000, m), generator=gen).float() / 2
    probs[::7, 0] = float("nan")
    probs[::11, -1] = float("nan")
    probs[::13, m // 2] = float("inf")
    probs[::17, 0] = -float("inf")
    probs[::5, m // 2] = -0.0
    probs[::3, 0] = 0.0
    probs = torch.cat([probs, torch.softmax(torch.randn(500, m, generator=gen), dim=1)])
    expected = torch.sort(probs, dim=1, descending=True, stable=True).indices
    for k in sorted({1, min(2, m), m}):
        assert torch.equal(native.top_k_order(probs, k), expected[:, :k])


@needs_native
def test_top_k_routes_the_same_with_and_without_the_native_order(monkeypatch):
    from moenerf.moe.router import top_k

    probs = torch.softmax(torch.randn(300, 3), dim=1).requires_grad_()
    probs_ties = torch.tensor([[0.25, 0.5, 0.25], [1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0]])
    for p in (probs, probs_ties):
        fast = top_k(p, 2, renormalize=True)
        monkeypatch.setattr(native, "applies_to_top_k", lambda probs: False)
        slow = top_k(p, 2, renormalize=True)
        monkeypatch.undo()
        assert torch.equal(fast[1], slow[1]) and torch.equal(fast[0], slow[0])
    values, _ = top_k(probs, 1)
    values.sum().backward()  # the gathered values carry the gate's gradient
    assert probs.grad is not None and (probs.grad.sum(1) == 1).all()
