"""Sec. 3.2: the density volume V_D (Eq. 4) and the filter threshold."""

import pytest
import torch

from moenerf.moe.density_filter import DensityFilter, filter_spec, inverse_softplus

from test_moe_helpers import AABB, dense_experts


def test_inverse_softplus_round_trips():
    y = torch.tensor([1e-20, 1e-6, 0.3, 5.0, 800.0], dtype=torch.float64)
    assert torch.allclose(torch.nn.functional.softplus(inverse_softplus(y)), y, rtol=1e-9)
    assert torch.isfinite(inverse_softplus(torch.zeros(3))).all()


def test_baked_filter_equals_the_expert_density_at_vertices():
    expert = dense_experts(sizes=(6,))[0]
    shape = expert.density_grid.shape
    filt = DensityFilter(shape)
    filt.bake(expert.density, torch.tensor(AABB))
    axes = [torch.linspace(-1, 1, s) for s in shape]
    verts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        ref = expert.density(verts)
        got = filt.density(verts)  # the box is [-1,1]^3, so world == normalised here
    mask = ref > 1e-3
    assert torch.allclose(got[mask], ref[mask], rtol=1e-4)
    assert (got[~mask] < 2e-3).all()


def test_threshold_on_alpha_and_outside_the_box():
    filt = DensityFilter((4, 4, 4), threshold=1e-4)
    with torch.no_grad():
        filt.grid.grid.fill_(float(inverse_softplus(torch.tensor(1e-2))))  # sigma = 0.01 everywhere
    x = torch.tensor([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]])
    alpha = filt.alpha(x, step=0.1)
    assert alpha[0].item() == pytest.approx(1 - torch.exp(torch.tensor(-1e-3)).item(), rel=1e-4)
    assert alpha[1].item() == 0.0  # outside the box: empty, although raw 0 would be softplus(0)
    assert (alpha > filt.threshold).tolist() == [True, False]
    assert (filt.alpha(x, step=0.001) > filt.threshold).tolist() == [False, False]


def test_frozen_unless_learned():
    assert not DensityFilter((2, 2, 2)).grid.grid.requires_grad
    assert DensityFilter((2, 2, 2)).param_groups(0.1) == []
    learned = DensityFilter((2, 2, 2), learned=True)
    assert learned.grid.grid.requires_grad and learned.param_groups(0.1)[0]["name"] == "filter/grid"


def test_spec_defaults_and_errors():
    spec = filter_spec({})
    assert spec["init"] == "lowest" and spec["threshold"] == 1e-4 and spec["learned"] is False
    with pytest.raises(ValueError, match="unknown density-filter init 'middle'"):
        filter_spec({"init": "middle"})
    with pytest.raises(ValueError, match="unknown density-filter option"):
        filter_spec({"treshold": 1e-3})


def test_v_d_is_zero_where_the_source_experts_occupancy_grid_is_empty():
    from moenerf.moe import MoEConfig, build_moe
    from moenerf.occupancy import OccupancyGrid

    experts = dense_experts()
    with torch.no_grad():
        experts[0].density_grid.grid.fill_(0.0)  # "fog": never optimised, alpha_init everywhere
    occ = OccupancyGrid(torch.tensor(AABB), 8)
    occ.occupied[:4] = False  # x < 0 carved away
    moe = build_moe(experts, MoEConfig(gate={"resolution": 4}), occupancies=[occ.state_dict(), None, None])
    left, right = torch.tensor([[-0.6, 0.1, 0.2]]), torch.tensor([[0.6, 0.1, 0.2]])
    assert moe.skip_density(left).item() < 1e-20 and moe.skip_density(right).item() > 0.01
    fog = build_moe(experts, MoEConfig(gate={"resolution": 4}))
    assert fog.skip_density(left).item() > 0.01  # softplus(shift) / voxel: alpha_init per voxel
    with pytest.raises(ValueError, match="one entry per expert"):
        build_moe(experts, MoEConfig(gate={"resolution": 4}), occupancies=[occ])


def test_baked_from_a_dense_expert_of_its_shape_it_interpolates_as_the_expert_does():
    from moenerf.render import step_from_voxels

    expert = dense_experts(sizes=(6,))[0]
    shape = expert.density_grid.shape
    filt = DensityFilter(shape, voxel_size=step_from_voxels(torch.tensor(AABB), shape, 1.0))
    filt.bake(expert.density, torch.tensor(AABB))
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(4000, 3, generator=gen) * 1.8 - 0.9  # between vertices too, across the ball's edge
    with torch.no_grad():
        ref, got = expert.density(x), filt.density(x)
    # V_D holds the expert's raw grid + shift (a float64 round trip through softplus, stored in
    # float32): the same interpolation, to float32 rounding of raw values of size ~30
    mask = ref > 1e-6
    torch.testing.assert_close(got[mask], ref[mask], rtol=1e-4, atol=0)
    # so it keeps the same points at the render threshold (not ~10% more, as in units of 1)
    step = 0.05
    keep_expert = -torch.expm1(-ref * step) > 1e-4
    keep_filter = -torch.expm1(-got * step) > 1e-4
    assert (keep_expert != keep_filter).sum() <= 2  # ties at the threshold only


def test_checkpoints_from_before_the_scale_load_with_units_of_one():
    filt = DensityFilter((3, 3, 3), voxel_size=0.5)
    state = {k: v for k, v in filt.state_dict().items() if k != "scale"}
    old = DensityFilter((3, 3, 3), voxel_size=0.5)
    old.load_state_dict(state)
    assert float(old.scale) == 1.0
