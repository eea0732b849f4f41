"""A DVGO-style dense-grid expert (Sun et al., "Direct Voxel Grid Optimization").

A density grid and a 12-channel feature grid on the vertices of one voxel grid
over the scene box, read by trilinear interpolation; a shallow MLP decodes the
features plus a positional encoding of the view direction to colour.

What we take of DVGO's recipe, and what we leave:

* density activation with its shift: sigma = softplus(raw + shift) / s, where
  shift = log(1/(1-alpha_init) - 1) and s is the voxel size of the *final* grid
  (world units).  Keeping sigma in physical units (per world unit) rather than
  per base voxel means experts of different resolutions speak the same units,
  which the mixture relies on (the authors' code does not; see
  reference/authors-code.md section 4);
* resolution set by a voxel budget ``num_voxels`` (voxels along each axis in
  proportion to the box's extent);
* progressive upscaling: the grids start at ``num_voxels / 2**len(upsample_steps)``
  and double their voxel count at each listed step (DVGO's ``pg_scale``).  As sigma
  is physical, no shift change is needed when the grid is resampled;
* per-group learning rates: grids 0.1, MLP 1e-3 (DVGO's fine stage);
* defaults sized for 100x100 views on 2 CPU cores: 80^3 voxels (about one voxel per pixel
  footprint at the built-in cameras' distance), a 64-wide colour MLP (DVGO: 128), grids
  growing 40^3 -> 80^3 over the first 1000 steps;
* optional total variation on the density grid (off by default, as DVGO's
  fine stage on synthetic scenes);
* left out: the coarse geometry stage and its bbox search (our scenes carry their
  box), the per-voxel learning rate and masked Adam.  Empty space is skipped with
  an occupancy grid the trainer refreshes from the field itself.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from moenerf import cost
from moenerf.fields import register
from moenerf.fields.base import Field
from moenerf.fields.encoding import MLP, DenseGrid, lookup_grids, positional_encoding_dim, view_encoding


DECODER_SCALINGS = ("fixed", "resolution")


def grid_shape_for_budget(aabb: Tensor, num_voxels: int) -> list[int]:
    """Voxels per axis with a product of about ``num_voxels``, cubic voxels over the box."""
    extent = (aabb[1] - aabb[0]).double()
    voxel = float((extent.prod() / num_voxels) ** (1.0 / 3.0))
    return [max(2, int(round(float(e) / voxel))) for e in extent]


# lower bounds of the integer arguments: a grid of fewer than 2^3 voxels has no interior to
# interpolate (the grid would silently be clamped to 2x2x2)
_MIN_INT_ARGS = {"num_voxels": 8, "current_num_voxels": 8, "feature_channels": 1, "mlp_hidden": 1, "mlp_layers": 0,
                 "view_freqs": 0}


def _check_arguments(**args) -> None:
    """One line naming the argument and what it allows (``num_voxels: must be an integer >= 8, got 0``)."""
    for name, low in _MIN_INT_ARGS.items():
        value = args[name]
        if value is None and name == "current_num_voxels":
            continue
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    if not 0 < args["alpha_init"] < 1:
        raise ValueError(f"alpha_init: must be a number in (0, 1), got {args['alpha_init']!r}")
    for name in ("lr_grid", "lr_mlp"):
        if not args[name] > 0:
            raise ValueError(f"{name}: must be a number > 0, got {args[name]!r}")
    if not args["tv_weight"] >= 0:
        raise ValueError(f"tv_weight: must be a number >= 0, got {args['tv_weight']!r}")


@register("dense")
class DenseGridField(Field):
    def __init__(
        self,
        aabb: list | Tensor,
        num_voxels: int = 80**3,
        feature_channels: int = 12,
        mlp_hidden: int = 64,
        mlp_layers: int = 2,
        view_freqs: int = 4,
        alpha_init: float = 1e-2,
        upsample_steps: list[int] | tuple[int, ...] = (250, 500, 1000),
        current_num_voxels: int | None = None,
        lr_grid: float = 0.1,
        lr_mlp: float = 1e-3,
        tv_weight: float = 0.0,
        decoder_scaling: str = "fixed",
    ) -> None:
        super().__init__(aabb)
        _check_arguments(num_voxels=num_voxels, feature_channels=feature_channels, mlp_hidden=mlp_hidden,
                         mlp_layers=mlp_layers, view_freqs=view_freqs, current_num_voxels=current_num_voxels,
                         alpha_init=alpha_init, lr_grid=lr_grid, lr_mlp=lr_mlp, tv_weight=tv_weight)
        if decoder_scaling not in DECODER_SCALINGS:
            raise ValueError(f"decoder_scaling must be one of {', '.join(DECODER_SCALINGS)}, got {decoder_scaling!r}")
        upsample_steps = [int(s) for s in upsample_steps]
        if current_num_voxels is None:
            current_num_voxels = int(num_voxels / 2 ** len(upsample_steps))
        self._init_kwargs = dict(
            aabb=self.aabb.tolist(),
            num_voxels=int(num_voxels),
            feature_channels=int(feature_channels),
            mlp_hidden=int(mlp_hidden),
            mlp_layers=int(mlp_layers),
            view_freqs=int(view_freqs),
            alpha_init=float(alpha_init),
            upsample_steps=upsample_steps,
            current_num_voxels=int(current_num_voxels),
            lr_grid=float(lr_grid),
            lr_mlp=float(lr_mlp),
            tv_weight=float(tv_weight),
            decoder_scaling=str(decoder_scaling),
        )
        self.num_voxels = int(num_voxels)
        self.upsample_steps = upsample_steps
        self.view_freqs = int(view_freqs)
        self.lr_grid, self.lr_mlp, self.tv_weight = float(lr_grid), float(lr_mlp), float(tv_weight)
        final_shape = grid_shape_for_budget(self.aabb, self.num_voxels)
        self.voxel_size = float(((self.aabb[1] - self.aabb[0]) / torch.tensor(final_shape)).mean())
        self.act_shift = math.log(1.0 / (1.0 - alpha_init) - 1.0)
        shape = grid_shape_for_budget(self.aabb, int(current_num_voxels))
        self.density_grid = DenseGrid(1, shape)
        self.feature_grid = DenseGrid(feature_channels, shape)
        mlp_in = feature_channels + positional_encoding_dim(3, view_freqs)
        self.rgbnet = MLP([mlp_in] + [mlp_hidden] * mlp_layers + [3])
        with torch.no_grad():
            self.rgbnet[-1].bias.zero_()

    # ---- the field -----------------------------------------------------------------------------
    def _sigma(self, xn: Tensor) -> Tensor:
        return self._activate(self.density_grid(xn)[:, 0])

    def _activate(self, raw: Tensor) -> Tensor:
        return F.softplus(raw + self.act_shift) / self.voxel_size

    def density(self, x: Tensor) -> Tensor:
        cost.record(self.cost_name + ".density", x.shape[0], self._density_flops())
        return self._sigma(self.normalize(x))

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        cost.record(self.cost_name + ".forward", x.shape[0], self.flops_per_point()["forward"])
        xn = self.normalize(x)
        raw, feat = lookup_grids(xn, self.density_grid, self.feature_grid)  # one pass for both where it can
        sigma = self._activate(raw[:, 0])
        view, runs = view_encoding(d, self.view_freqs, feat.dtype)  # once per ray where d comes per ray
        rgb = torch.sigmoid(self.rgbnet(feat, view, groups=runs))
        return rgb, sigma

    # ---- accounting ------------------------------------------------------------------------------
    def resolution(self) -> dict[str, Any]:
        return {
            "voxel_grid": list(self.density_grid.shape),
            "final_voxel_grid": grid_shape_for_budget(self.aabb, self.num_voxels),
            "num_voxels": self.num_voxels,
        }

    def _density_flops(self) -> int:
        return cost.trilinear_flops(1)

    def flops_per_point(self) -> dict[str, float]:
        forward = (
            cost.trilinear_flops(1) + cost.trilinear_flops(self.feature_grid.channels) + cost.mlp_flops(self.rgbnet.widths)
        )
        return {"forward": float(forward), "density": float(self._density_flops())}

    def param_groups(self) -> list[dict[str, Any]]:
        return [
            {"name": "density_grid", "params": [self.density_grid.grid], "lr": self.lr_grid},
            {"name": "feature_grid", "params": [self.feature_grid.grid], "lr": self.lr_grid},
            {"name": "rgbnet", "params": list(self.rgbnet.parameters()), "lr": self.lr_mlp},
        ]

    def regularization(self) -> dict[str, Tensor]:
        if self.tv_weight <= 0:
            return {}
        return {"tv_density": self.tv_weight * self.density_grid.total_variation()}

    def update_schedule(self, step: int) -> bool:
        if step not in self.upsample_steps:
            return False
        k = self.upsample_steps.index(step) + 1
        current = int(self.num_voxels / 2 ** (len(self.upsample_steps) - k))
        shape = grid_shape_for_budget(self.aabb, current)
        self.density_grid.resample(shape)
        self.feature_grid.resample(shape)
        self._init_kwargs["current_num_voxels"] = current
        return True

    @classmethod
    def scale_capacity(cls, kwargs: dict[str, Any], factor: float) -> dict[str, Any]:
        """The voxel budget (hence the grid parameters, which dominate) scales by ``factor``; with
        ``decoder_scaling="resolution"`` the colour MLP's width scales with the voxels per axis
        (factor^(1/3)), so an expert's cost per point falls with its resolution (the mixture's
        cheap low-resolution experts, docs/moe.md).  ``"fixed"``: every expert the same MLP."""
        out = dict(kwargs)
        out["num_voxels"] = int(round(kwargs.get("num_voxels", 80**3) * factor))
        if kwargs.get("decoder_scaling", "fixed") == "resolution":
            out["mlp_hidden"] = max(1, int(round(kwargs.get("mlp_hidden", 64) * float(factor) ** (1.0 / 3.0))))
        out.pop("current_num_voxels", None)
        return out
