"""Sec. 3.2: the density volume V_D that drops points in empty space before the gate.

    sigma_D(x) = softplus(interpolate(x, V_D)) / s        (Eq. 4)
    keep x  <=>  alpha_D(x) = 1 - exp(-sigma_D(x) * step) > T    (T = 1e-4 by default)

V_D is a one-channel dense grid of raw densities on vertices over the mixture's
box.  It is *baked* from one expert, whatever its family: the expert's density is
evaluated at V_D's vertices and stored through the inverse softplus, so
sigma_D equals the expert's density at every vertex.  ``s`` is V_D's voxel size in world
units, the unit a dense expert's raw density is in (DVGO's softplus(raw + shift) / voxel):
V_D baked from a dense expert of its own shape then holds that expert's raw grid plus its
shift and interpolates exactly as the expert does, so it keeps the same points.  (With s = 1
the interpolation ran in a different space, and V_D from the highest expert kept about 10%
more points per ray than that expert's own skip: docs/moe.md.)  The paper initialises V_D
from the lowest-resolution expert (``init="lowest"``, our default); the authors'
code uses the highest one (``init="highest"``).

V_D is a copy: it does not drift when that expert is finetuned.  Frozen by default;
with ``learned=True`` it is trained by distillation towards the mixture: on the
points that survive the filter, (alpha_D - alpha_mixture.detach())^2 is reported as
the ``filter`` loss (the project page speaks of distilling a small density field).
Points the filter has dropped are never seen again, so a learned V_D can only shrink
towards the mixture's support.  (In the authors' code V_D *is* the highest expert's
density grid, trained through that expert's own routed points; the filtering itself
enters no loss there.)

Spec keys (``MoEConfig.filter``): ``init`` "lowest" | "highest" | "none" (no filter: every
point goes to the gate), ``threshold`` (1e-4, on alpha), ``learned`` (False),
``resolution`` (None: the source expert's voxel grid; or an int / three ints), ``lr`` (0.1),
``distill_weight`` (1.0), ``step``: whose voxel the mixture's sampling step is counted in
(Sec. 3.2 samples the ray before filtering it): "finest" (the authors' code, and what the
single-expert baseline does), "lowest", "source" (V_D's expert) or an expert index.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moenerf import cost
from moenerf.fields.encoding import DenseGrid
from moenerf.render import alpha_from_density

FILTER_INITS = ("lowest", "highest", "none")
FILTER_DEFAULTS: dict[str, Any] = {
    "init": "lowest",
    "threshold": 1e-4,
    "learned": False,
    "resolution": None,
    "lr": 0.1,
    "distill_weight": 1.0,
    "step": "finest",
}
STEP_CHOICES = ("finest", "lowest", "source")
# Densities below this bake to the same raw value (softplus^-1(1e-30) ~ -69): empty.
_MIN_BAKED_DENSITY = 1e-30


def filter_spec(spec: dict[str, Any] | None) -> dict[str, Any]:
    spec = {k: v for k, v in dict(spec or {}).items() if v is not None}  # null: the default
    unknown = sorted(set(spec) - set(FILTER_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown density-filter option(s) {', '.join(unknown)}; known: {', '.join(sorted(FILTER_DEFAULTS))}")
    out = {**FILTER_DEFAULTS, **spec}
    if out["init"] not in FILTER_INITS:
        raise ValueError(f"unknown density-filter init {out['init']!r}; expected one of {', '.join(FILTER_INITS)}")
    if not float(out["threshold"]) >= 0:
        raise ValueError(f"density-filter threshold must be >= 0, got {out['threshold']}")
    out["threshold"] = float(out["threshold"])
    step = out["step"]
    if isinstance(step, bool) or not (step in STEP_CHOICES or isinstance(step, int) or (isinstance(step, str) and step.isdigit())):
        raise ValueError(f"density-filter step must be one of {', '.join(STEP_CHOICES)} or an expert index, got {step!r}")
    out["step"] = step if step in STEP_CHOICES else int(step)
    out["learned"] = bool(out["learned"])
    res = out["resolution"]
    if res is not None:
        res = [int(res)] * 3 if isinstance(res, (int, float)) else [int(r) for r in res]
        if len(res) != 3 or min(res) < 2:
            raise ValueError(f"density-filter resolution must be an int >= 2 or three of them, got {out['resolution']}")
        out["resolution"] = res
    return out


def inverse_softplus(y: Tensor) -> Tensor:
    """softplus^-1(y) = y + log(-expm1(-y)), in float64; y is clamped to >= 1e-30 (empty)."""
    y = y.to(torch.float64).clamp(min=_MIN_BAKED_DENSITY)
    return y + torch.log(-torch.expm1(-y))


class DensityFilter(nn.Module):
    """V_D: [1, 1, nx, ny, nz] raw densities on vertices over [-1, 1]^3 (the mixture's box)."""

    cost_name = "filter"

    def __init__(self, shape: list[int] | tuple[int, int, int], threshold: float = 1e-4, learned: bool = False,
                 voxel_size: float = 1.0) -> None:
        super().__init__()
        self.grid = DenseGrid(1, shape)
        self.threshold = float(threshold)
        self.learned = bool(learned)
        self.grid.grid.requires_grad_(self.learned)
        if not float(voxel_size) > 0:
            raise ValueError(f"density-filter voxel_size must be positive, got {voxel_size}")
        self.register_buffer("scale", torch.tensor(float(voxel_size), dtype=torch.float64))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before ``scale`` baked V_D in units of 1
        state_dict.setdefault(prefix + "scale", torch.tensor(1.0, dtype=torch.float64))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.grid.shape

    def density(self, xn: Tensor) -> Tensor:
        """xn: [N, 3] in [-1, 1] -> sigma_D [N] (0 outside the box)."""
        cost.record(self.cost_name, xn.shape[0], cost.trilinear_flops(1))
        raw = self.grid(xn)[:, 0]
        inside = (xn.abs() <= 1).all(dim=-1)
        sigma = F.softplus(raw) / self.scale.to(raw.dtype)
        return torch.where(inside, sigma, torch.zeros_like(raw))

    def alpha(self, xn: Tensor, step: float) -> Tensor:
        sigma = self.density(xn)
        return alpha_from_density(sigma, torch.full_like(sigma, float(step)))

    @torch.no_grad()
    def bake(self, density_fn, aabb: Tensor, chunk: int = 1 << 18) -> None:
        """Set V_D so that sigma_D equals ``density_fn`` (world points [P,3] -> [P]) at every vertex."""
        lo, hi = aabb[0].double(), aabb[1].double()
        axes = [torch.linspace(0.0, 1.0, n, dtype=torch.float64) for n in self.shape]
        u = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        target = self.grid.grid  # [1, nx, ny, nz, 1]
        out = torch.empty(u.shape[0], dtype=torch.float64)
        for s in range(0, u.shape[0], chunk):
            pts = (lo + u[s : s + chunk] * (hi - lo)).to(device=target.device, dtype=target.dtype)
            out[s : s + chunk] = density_fn(pts).reshape(-1).double().cpu()
        raw = inverse_softplus(out * self.scale.double().cpu()).reshape(target.shape)
        target.copy_(raw.to(dtype=target.dtype, device=target.device))

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        return [{"name": "filter/grid", "params": [self.grid.grid], "lr": lr}] if self.learned else []
