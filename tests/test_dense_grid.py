"""The DVGO-style dense-grid expert."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from moenerf import cost
from moenerf.fields import build_field, families
from moenerf.fields.checkpoint import load_checkpoint, save_checkpoint
from moenerf.fields.dense_grid import DenseGridField, grid_shape_for_budget

AABB = [[-1.0, -1.0, -0.5], [1.0, 1.0, 0.5]]


def small(**kw):
    return build_field("dense", aabb=AABB, num_voxels=16**3, **kw)


def test_registered_and_built_by_name():
    assert families()["dense"] is DenseGridField
    with pytest.raises(ValueError, match="unknown expert family 'nope'"):
        build_field("nope", aabb=AABB)


def test_voxel_budget_gives_cubic_voxels_over_the_box():
    shape = grid_shape_for_budget(torch.tensor(AABB), 32 * 32 * 16)
    assert shape == [32, 32, 16]


def test_density_is_physical_and_starts_at_alpha_init():
    f = small(alpha_init=1e-2)
    x = torch.rand(10, 3) - 0.5
    sigma = f.density(x)
    # softplus(shift) = -log(1 - alpha_init): one voxel of travel has alpha == alpha_init
    alpha_one_voxel = 1 - torch.exp(-sigma * f.voxel_size)
    assert torch.allclose(alpha_one_voxel, torch.full_like(alpha_one_voxel, 1e-2), rtol=1e-4)


def test_forward_shapes_ranges_and_empty_input():
    f = small()
    x, d = torch.rand(7, 3) - 0.5, torch.nn.functional.normalize(torch.randn(7, 3), dim=-1)
    rgb, sigma = f(x, d)
    assert rgb.shape == (7, 3) and sigma.shape == (7,)
    assert ((rgb >= 0) & (rgb <= 1)).all() and (sigma >= 0).all()
    rgb0, sigma0 = f(torch.zeros(0, 3), torch.zeros(0, 3))
    assert rgb0.shape == (0, 3) and sigma0.shape == (0,)


def test_flops_per_point_hand_count_and_flop_counter_agree():
    f = build_field("dense", aabb=AABB, num_voxels=8**3, feature_channels=12, mlp_hidden=128, mlp_layers=2, view_freqs=4)
    # grids: 2*8*1 (density) + 2*8*12 (features); MLP 39->128->128->3 at 2 FLOPs per MAC
    hand = 16 + 192 + 2 * (39 * 128 + 128 * 128 + 128 * 3)
    assert f.flops_per_point()["forward"] == hand
    assert f.flops_per_point()["density"] == 16
    x, d = torch.rand(64, 3) - 0.5, torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        f(x, d)
    assert counter.get_total_flops() == 64 * 2 * (39 * 128 + 128 * 128 + 128 * 3)  # matmuls only
    with cost.FlopMeter() as meter, torch.no_grad():
        f(x, d)
        f.density(x[:10])
    assert meter.points == {"dense.forward": 64, "dense.density": 10}
    assert meter.total_flops == 64 * hand + 10 * 16


def test_progressive_upscaling_keeps_the_field_and_updates_kwargs():
    f = build_field("dense", aabb=AABB, num_voxels=32**3 // 2, upsample_steps=[5])
    before = f.resolution()["voxel_grid"]
    x = torch.rand(50, 3) - 0.5
    with torch.no_grad():
        f.density_grid.grid.normal_()
    sigma_before = f.density(x)
    assert f.update_schedule(4) is False
    assert f.update_schedule(5) is True
    after = f.resolution()["voxel_grid"]
    assert after[0] > before[0]
    # trilinear resampling of a trilinear field: close, not exact
    assert torch.corrcoef(torch.stack([sigma_before, f.density(x)]))[0, 1] > 0.9
    rebuilt = DenseGridField(**f.init_kwargs())
    assert rebuilt.resolution()["voxel_grid"] == after


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    f = small()
    with torch.no_grad():
        f.feature_grid.grid.normal_()
        f.density_grid.grid.normal_()
    save_checkpoint(tmp_path / "f.pt", f)
    g, _ = load_checkpoint(tmp_path / "f.pt")
    x, d = torch.rand(30, 3) - 0.5, torch.nn.functional.normalize(torch.randn(30, 3), dim=-1)
    with torch.no_grad():  # bit-exact on purpose: the same computation on the reloaded parameters
        assert all(torch.equal(a, b) for a, b in zip(f(x, d), g(x, d)))


def test_scale_capacity_doubles_the_parameters():
    base = {"num_voxels": 20**3, "upsample_steps": []}
    a = build_field("dense", aabb=AABB, **base)
    b = build_field("dense", aabb=AABB, **DenseGridField.scale_capacity(base, 2.0))
    ratio = b.num_parameters() / a.num_parameters()
    assert 1.7 < ratio < 2.3


def test_param_groups_cover_every_parameter_once():
    f = small()
    grouped = [p for g in f.param_groups() for p in g["params"]]
    assert len(grouped) == len(list(f.parameters()))
    assert {id(p) for p in grouped} == {id(p) for p in f.parameters()}


# ---- the channels-last grid and its lookup -------------------------------------------------------
# The reference is grid_sample(align_corners=True, padding_mode="zeros") on the channels-first view,
# the formulation the grid had before it was stored channels-last.  Both sum 8 weighted vertex
# values, with weights computed in a different order: float32 rounding, a few ulps of values of
# size ~3 (init_std 1, 8 terms) -> atol 1e-5; gradients sum up to a few hundred weighted terms per
# vertex -> atol 1e-4.
def _reference(grid, xn):
    from torch.nn.functional import grid_sample

    ref = grid.channels_first().detach().contiguous().requires_grad_()
    out = grid_sample(ref, xn.flip(-1).reshape(1, 1, 1, -1, 3), align_corners=True).reshape(grid.channels, -1).T
    return ref, out


def _on_faces(n: int) -> torch.Tensor:
    # inside points with a random third of their coordinates moved onto a face (-1 or 1): more
    # points than vertices, so the backward pass takes the stencil path with vertices at u = n - 1
    g = torch.Generator().manual_seed(5)
    xn = torch.rand(n, 3, generator=g) * 2 - 1
    face = torch.rand(n, 3, generator=g) < 1 / 3
    return torch.where(face, torch.sign(xn), xn)


@pytest.mark.parametrize("where", ["inside", "beyond the faces", "on the faces and corners", "many on the faces"])
def test_grid_lookup_equals_grid_sample_with_zero_padding(where):
    from moenerf.fields.encoding import DenseGrid

    torch.manual_seed(0)
    grid = DenseGrid(12, (7, 5, 9), init_std=1.0)
    xn = {
        "inside": torch.rand(4000, 3) * 2 - 1,
        "beyond the faces": torch.rand(4000, 3) * 3.6 - 1.8,  # some more than a cell out: zero
        "on the faces and corners": torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [1.0, 0.0, -1.0], [1.0 + 1e-6, 0.3, 0.2]]),
        "many on the faces": _on_faces(4000),
    }[where]
    out = grid(xn)
    ref, expected = _reference(grid, xn)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-5)
    g = torch.randn_like(out)
    out.backward(g)
    expected.backward(g)
    torch.testing.assert_close(grid.grid.grad, ref.grad.permute(0, 2, 3, 4, 1), rtol=0, atol=1e-4)
    if where == "beyond the faces":
        far = (xn.abs() > 1 + 2.0 / 4).any(dim=-1)  # over a cell (at most 2/(5-1)) beyond a face
        assert far.any() and bool((out[far] == 0).all())


def test_grid_is_contiguous_channels_last_and_its_table_a_view():
    from moenerf.fields.encoding import DenseGrid

    grid = DenseGrid(3, (4, 5, 6))
    assert tuple(grid.grid.shape) == (1, 4, 5, 6, 3) and grid.grid.is_contiguous()
    assert grid.table().data_ptr() == grid.grid.data_ptr() and tuple(grid.table().shape) == (120, 3)
    assert tuple(grid.channels_first().shape) == (1, 3, 4, 5, 6)
    grid.resample((8, 10, 12))
    assert tuple(grid.grid.shape) == (1, 8, 10, 12, 3) and grid.grid.is_contiguous()


def test_a_checkpoint_of_the_channels_first_layout_loads_converted():
    f = small()
    with torch.no_grad():
        for p in (f.density_grid.grid, f.feature_grid.grid):
            p.normal_()
    state = {k: v.clone() for k, v in f.state_dict().items()}
    for key in ("density_grid.grid", "feature_grid.grid"):  # as the earlier layout saved them
        state[key] = state[key].permute(0, 4, 1, 2, 3).contiguous()
    g = small()
    g.load_state_dict(state)
    x = torch.rand(500, 3) - 0.5
    d = torch.nn.functional.normalize(torch.randn(500, 3), dim=-1)
    for a, b in zip(f(x, d), g(x, d)):
        assert torch.equal(a, b)  # the same values in the same places: the same computation
