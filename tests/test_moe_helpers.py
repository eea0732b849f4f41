"""Shared builders for the mixture-of-experts tests (imported as ``test_moe_helpers``), and
checks that the builders give what the tests assume."""

from __future__ import annotations

import torch

from moenerf.fields import build_field
from moenerf.fields.dense_grid import DenseGridField
from moenerf.render import RenderSettings

AABB = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def dense_experts(
    sizes=(6, 8, 10), hidden: int = 16, seed: int = 0, ball: float = 0.6, layers: int = 1
) -> list[DenseGridField]:
    """Dense experts of increasing resolution with a dense ball of radius ``ball`` (empty
    outside) and random features, so filtering, routing and colour all have something to do."""
    gen = torch.Generator().manual_seed(seed)
    experts = []
    for n in sizes:
        torch.manual_seed(seed + n)
        e = build_field("dense", aabb=AABB, num_voxels=n**3, mlp_hidden=hidden, mlp_layers=layers, upsample_steps=[])
        with torch.no_grad():
            shape = e.density_grid.shape
            axes = [torch.linspace(-1, 1, s) for s in shape]
            r = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).norm(dim=-1)
            raw = torch.where(r < ball, torch.full_like(r, 10.0), torch.full_like(r, -30.0))
            e.density_grid.grid.copy_(raw[None, ..., None] + 0.3 * torch.randn(1, *shape, 1, generator=gen))  # [1, nx, ny, nz, 1]
            e.feature_grid.grid.normal_(0.0, 1.0, generator=gen)
        experts.append(e)
    return experts


def family_experts(family: str) -> list:
    """Three tiny TensoRF or hash experts of increasing resolution (random init)."""
    if family == "tensorf":
        kw = [dict(num_voxels=n**3, density_components=4, app_components=4, app_dim=8, mlp_hidden=16) for n in (6, 8, 10)]
    else:
        kw = [dict(levels=3, log2_table_size=8, base_resolution=4, finest_resolution=n, density_hidden=16, color_hidden=16)
              for n in (8, 12, 16)]
    torch.manual_seed(0)
    return [build_field(family, aabb=AABB, **k) for k in kw]


def points(n: int, seed: int = 1, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 3, generator=gen) * 1.6 - 0.8).to(dtype)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1).to(dtype)
    return x, d


def rays(n: int, seed: int = 2, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from a sphere of radius 3 aimed near the origin."""
    gen = torch.Generator().manual_seed(seed)
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1) * 3.0
    target = (torch.rand(n, 3, generator=gen) - 0.5) * 0.8
    d = torch.nn.functional.normalize(target - o, dim=-1)
    return o.to(dtype), d.to(dtype)


def settings(step: float, skip: float = 1e-4) -> RenderSettings:
    return RenderSettings(step_size=step, near=0.1, far=6.0, background=(1.0, 1.0, 1.0), skip_threshold=skip)


def test_experts_have_a_dense_ball_and_empty_space():
    e = dense_experts()[0]
    inside = e.density(torch.zeros(1, 3))
    outside = e.density(torch.tensor([[0.95, 0.95, 0.95]]))
    assert inside.item() > 10 and outside.item() < 1e-6


def test_experts_grow_in_resolution():
    sizes = [e.resolution()["voxel_grid"][0] for e in dense_experts()]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3
