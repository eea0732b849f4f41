"""The TensoRF (VM decomposition) expert and its reusable VM encoding."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from moenerf import cost
from moenerf.fields import build_field, families
from moenerf.fields.checkpoint import load_checkpoint, save_checkpoint
from moenerf.fields.encoding import weighted_row_gather
from moenerf.fields.tensorf import LINE_AXES, PLANE_AXES, TensoRFField, VMEncoding, voxel_schedule

AABB = [[-1.0, -1.0, -0.5], [1.0, 1.0, 0.5]]


def small(**kw):
    args = dict(aabb=AABB, num_voxels=12 * 12 * 6, density_components=2, app_components=3, app_dim=4, mlp_hidden=8,
                upsample_steps=[])
    return build_field("tensorf", **{**args, **kw})


def reference_vm(enc: VMEncoding, xn: torch.Tensor) -> torch.Tensor:
    """TensoRF's own formulation: grid_sample on [1, C, H, W] planes and [1, C, n, 1] lines."""
    out = []
    for (a, b), v, plane, line in zip(PLANE_AXES, LINE_AXES, enc.plane_views(), enc.line_views()):
        pf = F.grid_sample(plane[None], xn[:, [a, b]].view(1, -1, 1, 2), align_corners=True).view(enc.channels, -1)
        g = torch.stack([torch.zeros_like(xn[:, v]), xn[:, v]], -1).view(1, -1, 1, 2)
        lf = F.grid_sample(line[None, :, :, None], g, align_corners=True).view(enc.channels, -1)
        out.append((pf * lf).T)
    return torch.cat(out, dim=1)


def test_registered():
    assert families()["tensorf"] is TensoRFField


def test_vm_encoding_matches_tensorf_grid_sample_formulation():
    enc = VMEncoding([5, 7, 4], 3).double()
    xn = torch.rand(200, 3, dtype=torch.float64) * 2 - 1
    out = enc(xn)
    assert out.shape == (200, 9) and enc.out_dim == 9
    assert torch.allclose(out, reference_vm(enc, xn), atol=1e-12)


def test_vm_encoding_gradcheck_in_factors_and_positions():
    enc = VMEncoding([4, 3, 5], 2).double()
    xn = (torch.rand(6, 3, dtype=torch.float64) * 1.8 - 0.9).requires_grad_()

    def fn(planes, lines, x):
        c = enc.corners(x)
        (p,) = weighted_row_gather(c.plane_idx, c.plane_w, planes)
        (l,) = weighted_row_gather(c.line_idx, c.line_w, lines)
        return p * l

    planes = enc.planes.detach().clone().requires_grad_()
    lines = enc.lines.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(fn, (planes, lines, xn))


def test_weighted_row_gather_gradcheck_wide_and_narrow_tables():
    # wide tables take the sort path, narrow ones the per-channel histogram path
    idx = torch.randint(0, 9, (15, 4))
    w = torch.rand(15, 4, dtype=torch.float64, requires_grad=True)
    wide = torch.randn(9, 6, dtype=torch.float64, requires_grad=True)
    narrow = torch.randn(9, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, a, b: weighted_row_gather(idx, w, a, b), (w, wide, narrow))
    assert torch.autograd.gradcheck(lambda a: weighted_row_gather(idx.int(), w.detach(), a), (wide,))


@pytest.mark.parametrize("channels", [6, 2])
def test_weighted_row_gather_with_a_stencil_matches_the_plain_backward(channels):
    # two groups of rows (two grids of one table, corners at other offsets in each), more stencils
    # than table rows so the backward pass sorts first rows only; narrow tables ignore the stencil
    g = torch.Generator().manual_seed(6)
    groups = ((0, 20, (0, 1, 5, 6)), (20, 32, (0, 1, 4, 5)))
    first = torch.cat([torch.randint(0, 14, (30,), generator=g), 20 + torch.randint(0, 7, (25,), generator=g)])
    shifts = torch.tensor([groups[0][2]] * 30 + [groups[1][2]] * 25)
    idx = (first[:, None] + shifts).int()
    w = torch.rand(55, 4, dtype=torch.float64, generator=g)
    table = torch.randn(32, channels, dtype=torch.float64, requires_grad=True)
    (out,) = weighted_row_gather(idx, w, table, stencil=groups)
    (ref,) = weighted_row_gather(idx, w, table)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    gout = torch.randn_like(out)
    torch.testing.assert_close(torch.autograd.grad(out, table, gout)[0], torch.autograd.grad(ref, table, gout)[0],
                               rtol=1e-12, atol=1e-12)  # other summation orders, float64
    assert torch.autograd.gradcheck(lambda t: weighted_row_gather(idx, w, t, stencil=groups), (table,))


def test_vertices_box_corners_and_cell_boundaries_read_stored_values_exactly():
    enc = VMEncoding([3, 4, 5], 2).double()
    res = torch.tensor(enc.resolution, dtype=torch.float64)
    # every vertex of the grid, including the eight box corners (xn = +-1)
    ii = torch.stack(torch.meshgrid(*[torch.arange(n) for n in enc.resolution], indexing="ij"), -1).reshape(-1, 3)
    xn = ii.double() / (res - 1) * 2 - 1
    assert ((xn.abs() == 1).all(-1)).sum() == 8
    out = enc(xn).view(-1, 3, 2)
    planes, lines = enc.plane_views(), enc.line_views()
    for i, ((a, b), v) in enumerate(zip(PLANE_AXES, LINE_AXES)):
        expect = planes[i][:, ii[:, b], ii[:, a]].T * lines[i][:, ii[:, v]].T
        # i / (n - 1) * 2 - 1 and back to cell units need not land exactly on the integer i, so
        # the weights may be 1 - ulp and ulp rather than 1 and 0: close at float64 rounding.  A
        # wrong vertex, axis pairing or weight reads another stored value, off by O(init_scale = 0.1).
        torch.testing.assert_close(out[:, i], expect, rtol=1e-10, atol=1e-12)


def test_points_outside_the_box_read_zero_and_have_zero_density():
    enc = VMEncoding([4, 4, 4], 2)
    outside = torch.tensor([[1.5, 0.0, 0.0], [0.0, -1.01, 0.0], [0.2, 0.3, 3.0]])
    # exact zeros on purpose: outside the box the weights are 0, not merely small
    assert torch.equal(enc(outside), torch.zeros(3, 6))
    f = small()
    lo, hi = torch.tensor(AABB)
    x = torch.stack([hi + 0.1, lo - 0.2, torch.tensor([0.0, 0.0, 0.7])])
    assert torch.equal(f.density(x), torch.zeros(3))
    rgb, sigma = f(x, F.normalize(torch.randn(3, 3), dim=-1))
    assert torch.equal(sigma, torch.zeros(3)) and torch.isfinite(rgb).all()


def test_density_is_physical_and_starts_at_alpha_init_over_one_voxel():
    f = small(alpha_init=1e-2)
    with torch.no_grad():
        for p in (f.density_vm.planes, f.density_vm.lines):
            p.zero_()
    sigma = f.density(torch.rand(10, 3) - 0.5)
    alpha = 1 - torch.exp(-sigma * f.voxel_size)
    assert torch.allclose(alpha, torch.full_like(alpha, 1e-2), rtol=1e-4)
    # an explicit shift wins (TensoRF's own -10)
    g = small(density_shift=-10.0)
    assert g.density_shift == -10.0


def test_forward_shapes_ranges_and_empty_input():
    f = small()
    x, d = torch.rand(7, 3) - 0.5, F.normalize(torch.randn(7, 3), dim=-1)
    rgb, sigma = f(x, d)
    assert rgb.shape == (7, 3) and sigma.shape == (7,)
    assert ((rgb >= 0) & (rgb <= 1)).all() and (sigma >= 0).all()
    rgb0, sigma0 = f(torch.zeros(0, 3), torch.zeros(0, 3))
    assert rgb0.shape == (0, 3) and sigma0.shape == (0,)
    assert f.density(torch.zeros(0, 3)).shape == (0,)


def test_forward_density_equals_density():
    f = small()
    x, d = torch.rand(50, 3) - 0.5, F.normalize(torch.randn(50, 3), dim=-1)
    assert torch.allclose(f(x, d)[1], f.density(x))


def test_flops_per_point_hand_count_and_counters_agree():
    f = small(density_components=2, app_components=3, app_dim=4, mlp_hidden=8, feature_freqs=2, view_freqs=2)
    # density VM, C=2: 3 pairs x (bilinear 2*4*2 + linear 2*2*2 + 2 products) = 3 * 26 = 78, + 6 adds = 84
    density = 3 * (16 + 8 + 2) + 6
    # appearance VM, C=3: 3 x (24 + 12 + 3) = 117; basis 9 -> 4: 2*9*4 = 72
    # MLP in: PE(4 features, 2 freqs) = 20, PE(view, 2) = 15 -> 35; 35 -> 8 -> 8 -> 3
    mlp = 2 * (35 * 8 + 8 * 8 + 8 * 3)
    assert f.flops_per_point() == {"forward": float(density + 117 + 72 + mlp), "density": float(density)}
    x, d = torch.rand(64, 3) - 0.5, F.normalize(torch.randn(64, 3), dim=-1)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        f(x, d)
    assert counter.get_total_flops() == 64 * (72 + mlp)  # the matmuls: basis (as bmm) and MLP
    with cost.FlopMeter() as meter, torch.no_grad():
        f(x, d)
        f.density(x[:10])
    assert meter.points == {"tensorf.forward": 64, "tensorf.density": 10}
    assert meter.flops["tensorf.forward"] == 64 * f.flops_per_point()["forward"]
    assert meter.flops["tensorf.density"] == 10 * density


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    f = small(upsample_steps=[3], num_voxels_init=6 * 6 * 3)
    assert f.update_schedule(3)  # the saved field has the upsampled shapes
    x, d = torch.rand(40, 3) - 0.5, F.normalize(torch.randn(40, 3), dim=-1)
    save_checkpoint(tmp_path / "f.pt", f)
    g, _ = load_checkpoint(tmp_path / "f.pt")
    assert type(g) is TensoRFField and g.resolution() == f.resolution()
    with torch.no_grad():
        a, b = f(x, d), g(x, d)
    # bit-exact on purpose: the same computation on the same (reloaded) parameters
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_upsampling_schedule_grows_the_grid_and_keeps_linear_factors_exact():
    f = small(num_voxels=16 * 16 * 8, upsample_steps=[10, 20], num_voxels_init=4 * 4 * 2).double()
    assert f.voxel_counts == voxel_schedule(32, 2048, 2) == [32, 256, 2048]
    assert f.resolution()["voxel_grid"] == [4, 4, 2]
    # factors linear in the coordinates are reproduced exactly by (bi)linear resampling
    with torch.no_grad():
        for planes, lines in [(f.density_vm.plane_views(), f.density_vm.line_views())]:
            for (a, b), p in zip(PLANE_AXES, planes):
                u = torch.linspace(-1, 1, p.shape[2], dtype=torch.float64)
                v = torch.linspace(-1, 1, p.shape[1], dtype=torch.float64)
                p.copy_((0.3 * u[None, :] - 0.2 * v[:, None] + 0.1).expand_as(p))
            for line in lines:
                line.copy_(torch.linspace(0.5, 1.5, line.shape[1], dtype=torch.float64).expand_as(line))
    xn = torch.rand(30, 3, dtype=torch.float64) * 2 - 1
    before = f.density_vm(xn)
    assert not f.update_schedule(5)
    assert f.update_schedule(10)
    assert f.resolution()["voxel_grid"] == [8, 8, 4]
    assert f.init_kwargs()["current_num_voxels"] == 256
    assert torch.allclose(f.density_vm(xn), before, atol=1e-12)
    assert f.update_schedule(20) and f.resolution()["voxel_grid"] == [16, 16, 8]
    assert f.app_vm.resolution == [16, 16, 8]


def test_param_groups_cover_every_parameter_once_with_tensorf_rates():
    f = small()
    groups = f.param_groups()
    assert [g["name"] for g in groups] == ["density_factors", "app_factors", "basis", "rgbnet"]
    assert [g["lr"] for g in groups] == [0.02, 0.02, 1e-3, 1e-3]
    ids = [id(p) for g in groups for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in f.parameters())


def test_l1_on_density_factors_is_off_by_default_and_weighted_when_on():
    assert small().regularization() == {}
    f = small(l1_weight=1e-3)
    reg = f.regularization()["l1_density"]
    expect = sum(b.abs().mean() for b in torch.split(f.density_vm.planes, VMEncoding._plane_sizes(f.density_vm.resolution)))
    expect = expect + sum(b.abs().mean() for b in torch.split(f.density_vm.lines, VMEncoding._line_sizes(f.density_vm.resolution)))
    assert torch.allclose(reg, 1e-3 * expect)
    reg.backward()
    assert f.density_vm.planes.grad is not None and f.app_vm.planes.grad is None


@pytest.mark.parametrize("factor", [2.0, 4.0, 0.5])
def test_scale_capacity_scales_the_parameter_count(factor):
    base = small(num_voxels=32**3, density_components=4, app_components=8)
    kwargs = TensoRFField.scale_capacity(base.init_kwargs(), factor)
    bigger = build_field("tensorf", **kwargs)
    assert bigger.num_parameters() / base.num_parameters() == pytest.approx(factor, rel=0.05)


def test_bad_arguments_are_one_line_errors():
    with pytest.raises(ValueError, match="VM resolution"):
        VMEncoding([1, 4, 4], 2)
    with pytest.raises(ValueError, match="alpha_init"):
        small(alpha_init=1.5)
    with pytest.raises(ValueError, match="capacity factor"):
        TensoRFField.scale_capacity(small().init_kwargs(), 0)


@pytest.mark.slow
def test_fitting_a_smooth_field_drives_the_loss_down():
    """A few hundred Adam steps on TensoRF's learning rates fit a known smooth density and colour."""
    torch.manual_seed(0)
    f = small(num_voxels=16 * 16 * 8, density_components=4, app_components=6, app_dim=8, mlp_hidden=16)
    x = (torch.rand(2048, 3) * 2 - 1) * torch.tensor([0.9, 0.9, 0.45])
    d = F.normalize(torch.randn(2048, 3), dim=-1)
    target_sigma = 5.0 * torch.exp(-4.0 * (x**2).sum(-1))
    target_rgb = 0.5 + 0.4 * torch.stack([torch.sin(2 * x[:, 0]), torch.cos(2 * x[:, 1]), x[:, 2] + d[:, 2] * 0.2], -1)
    opt = torch.optim.Adam([{"params": g["params"], "lr": g["lr"] * 5} for g in f.param_groups()])

    def loss_fn():
        rgb, sigma = f(x, d)
        return ((rgb - target_rgb) ** 2).mean() + ((sigma.clamp(max=50).log1p() - target_sigma.log1p()) ** 2).mean()

    with torch.no_grad():
        first = float(loss_fn())
    for _ in range(300):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = float(loss_fn())
    assert math.isfinite(last) and last < 0.1 * first


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("channels", [(3, 4), (6, 8)])  # narrow tables (histograms), wide ones (stencil sort)
def test_fused_vm_features_match_products_sum_and_projection(dtype, channels):
    # vm_features (one autograd function, in-place backward, shared sorts) against the plain
    # composition vm_products -> sum / matmul, outputs and every table gradient; points in, on the
    # faces of and outside the box.  float64 at 1e-10 (summation order only), float32 at its defaults.
    from moenerf.fields.tensorf import vm_features, vm_products

    torch.manual_seed(3)
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else {}
    dv, av = VMEncoding([5, 7, 4], channels[0]).to(dtype), VMEncoding([5, 7, 4], channels[1]).to(dtype)
    basis = torch.randn(6, 3 * channels[1], dtype=dtype, requires_grad=True)
    xn = torch.rand(300, 3, dtype=dtype) * 2.2 - 1.1
    xn[:10, 0] = 1.0
    c = dv.corners(xn)
    params = [dv.planes, dv.lines, av.planes, av.lines, basis]
    dens, feat = vm_features(c, (dv.planes, dv.lines), (av.planes, av.lines, basis))
    pd, pa = vm_products(c, dv.planes, dv.lines, av.planes, av.lines)
    dens_ref, feat_ref = pd.sum(dim=1), pa @ basis.t()
    torch.testing.assert_close(dens, dens_ref, **tol)
    torch.testing.assert_close(feat, feat_ref, **tol)
    gd, gf = torch.randn_like(dens), torch.randn_like(feat)
    fused = torch.autograd.grad((dens * gd).sum() + (feat * gf).sum(), params)
    plain = torch.autograd.grad((dens_ref * gd).sum() + (feat_ref * gf).sum(), params, retain_graph=True)
    for a, b in zip(fused, plain):
        torch.testing.assert_close(a, b, **tol)
    alone, none = vm_features(c, (dv.planes, dv.lines))
    assert none.shape == (300, 0)
    torch.testing.assert_close(alone, dens_ref, **tol)
    for a, b in zip(torch.autograd.grad((alone * gd).sum(), params[:2]), torch.autograd.grad((dens_ref * gd).sum(), params[:2])):
        torch.testing.assert_close(a, b, **tol)
