"""An occupancy grid for empty-space skipping (DVGO's mask cache, TensoRF's alpha
mask): a boolean voxel grid over the box, refreshed from a field's density."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from moenerf.render import alpha_from_density


class OccupancyGrid:
    """occupied[i, j, k] says whether any point of voxel (i, j, k) may carry density."""

    def __init__(self, aabb: Tensor, resolution: int = 64) -> None:
        self.aabb = aabb.detach().clone().float()
        self.resolution = int(resolution)
        self.occupied = torch.ones((resolution,) * 3, dtype=torch.bool, device=aabb.device)

    def query(self, x: Tensor) -> Tensor:
        """[P, 3] world points -> [P] bool (nearest voxel; points outside the box are empty)."""
        lo, hi = self.aabb[0].to(x.dtype), self.aabb[1].to(x.dtype)
        u = (x - lo) / (hi - lo)
        inside = ((u >= 0) & (u <= 1)).all(dim=-1)
        idx = (u * self.resolution).long().clamp(0, self.resolution - 1)
        flat = (idx[:, 0] * self.resolution + idx[:, 1]) * self.resolution + idx[:, 2]
        return self.occupied.reshape(-1)[flat] & inside

    @torch.no_grad()
    def update(self, density_fn, step: float, threshold: float = 1e-4, samples_per_axis: int = 2, chunk: int = 1 << 18) -> float:
        """Recompute from ``density_fn`` at a few points per voxel, dilate by one voxel.
        Returns the occupied fraction."""
        r, s = self.resolution, samples_per_axis
        fine = r * s
        lin = (torch.arange(fine, dtype=torch.float32, device=self.aabb.device) + 0.5) / fine
        lo, hi = self.aabb[0], self.aabb[1]
        alphas = torch.empty(fine**3, device=self.aabb.device)
        grid = torch.stack(torch.meshgrid(lin, lin, lin, indexing="ij"), dim=-1).reshape(-1, 3)
        for c in range(0, grid.shape[0], chunk):
            pts = lo + grid[c : c + chunk] * (hi - lo)
            alphas[c : c + chunk] = alpha_from_density(density_fn(pts), torch.full_like(pts[:, 0], step))
        alpha = alphas.reshape(1, 1, fine, fine, fine)
        alpha = F.max_pool3d(alpha, kernel_size=s, stride=s)  # per voxel
        alpha = F.max_pool3d(alpha, kernel_size=3, stride=1, padding=1)  # dilate
        self.occupied = alpha[0, 0] > threshold
        return float(self.occupied.float().mean())

    def state_dict(self) -> dict:
        return {"aabb": self.aabb.cpu(), "resolution": self.resolution, "occupied": self.occupied.cpu()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "OccupancyGrid":
        grid = cls(state["aabb"], state["resolution"])
        grid.occupied = state["occupied"].clone()
        return grid
