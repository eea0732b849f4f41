"""An occupancy grid for empty-space skipping (DVGO's mask cache, TensoRF's alpha
mask): a boolean voxel grid over the box, refreshed from a field's density."""

from __future__ import annotations

import weakref
from typing import Any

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
        self.carved: Tensor | None = None  # space carved from training-view alpha, if any

    def query(self, x: Tensor) -> Tensor:
        """[P, 3] world points -> [P] bool (nearest voxel; points outside the box are empty)."""
        r = self.resolution
        lo, hi = self.aabb[0].to(x.dtype), self.aabb[1].to(x.dtype)
        u = (x - lo) / (hi - lo)
        # per axis, not .all(dim=-1): a reduction over a dimension of 3 costs more than the rest of the query
        ok = (u >= 0) & (u <= 1)
        inside = ok[:, 0] & ok[:, 1] & ok[:, 2]
        idx = (u * r).to(torch.int32).clamp_(0, r - 1)  # (a point far outside wraps, but is not inside)
        flat = (idx[:, 0] * r + idx[:, 1]) * r + idx[:, 2]
        return self.occupied.reshape(-1).index_select(0, flat) & inside  # (2.6x faster than [flat], same values)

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
        # a NaN density is occupied: skipping it as empty would hide a broken field
        self.occupied = (alpha[0, 0] > threshold) | torch.isnan(alpha[0, 0])
        if self.carved is not None:
            self.occupied &= self.carved
        return float(self.occupied.float().mean())

    @torch.no_grad()
    def carve(self, c2w: Tensor, alphas: Tensor, focal: float, threshold: float = 0.02,
              principal: tuple[float, float] | None = None, min_seen: float = 0.0) -> float:
        """Space carving from the training views' alpha: a voxel whose centre projects onto a
        background pixel (alpha <= threshold after a 3x3 max filter) of any view it falls in is
        empty.  Run once before training; later :meth:`update` calls keep carved voxels empty.
        c2w: [N, 4, 4] OpenGL camera-to-world; alphas: [N, H, W]; principal: (cx, cy) in pixels,
        None for the image centre (the cameras' rays use the same, :mod:`moenerf.cameras`).
        ``min_seen``: a voxel inside fewer than this fraction of the views is empty too (0: kept;
        for a box, not for training: content cropped out of some views is seen by most).
        Returns the occupied fraction."""
        n, h, w = alphas.shape
        cx, cy = (0.5 * w, 0.5 * h) if principal is None else (float(principal[0]), float(principal[1]))
        cover = F.max_pool2d(alphas[:, None].float(), kernel_size=3, stride=1, padding=1)[:, 0] > threshold
        r = self.resolution
        lin = (torch.arange(r, dtype=torch.float32) + 0.5) / r
        lo, hi = self.aabb[0].cpu(), self.aabb[1].cpu()
        centres = lo + torch.stack(torch.meshgrid(lin, lin, lin, indexing="ij"), dim=-1).reshape(-1, 3) * (hi - lo)
        alive = torch.arange(centres.shape[0])  # the voxels no view has carved yet: only those are projected
        seen = torch.zeros(centres.shape[0], dtype=torch.int32)  # (of a carved voxel: no longer counted, not needed)
        w2c = torch.linalg.inv(c2w.double()).float()
        flat_cover = cover.reshape(n, -1)
        for i in range(n):  # one view at a time: memory stays O(voxels)
            cam = centres[alive] @ w2c[i, :3, :3].T + w2c[i, :3, 3]
            z = -cam[:, 2]  # OpenGL: the camera looks down -z
            inv_z = 1.0 / z.clamp(min=1e-6)
            u = focal * cam[:, 0] * inv_z + cx
            v = -focal * cam[:, 1] * inv_z + cy
            inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            pix = v.long().clamp(0, h - 1) * w + u.long().clamp(0, w - 1)
            seen[alive] += inside
            alive = alive[~(inside & ~flat_cover[i][pix])]
        keep = torch.zeros(centres.shape[0], dtype=torch.bool)
        keep[alive] = True
        if min_seen > 0:
            keep &= seen >= min_seen * n
        carved = keep.reshape(1, 1, r, r, r).float()
        carved = F.max_pool3d(carved, kernel_size=3, stride=1, padding=1)[0, 0] > 0  # dilate: stay conservative
        self.carved = carved.to(self.occupied.device)
        self.occupied = self.occupied & self.carved
        return float(self.occupied.float().mean())

    def state_dict(self) -> dict:
        return {"aabb": self.aabb.cpu(), "resolution": self.resolution, "occupied": self.occupied.cpu(),
                "carved": None if self.carved is None else self.carved.cpu()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "OccupancyGrid":
        grid = cls(state["aabb"], state["resolution"])
        grid.occupied = state["occupied"].clone()
        grid.carved = None if state.get("carved") is None else state["carved"].clone()
        return grid


class ObjectCache:
    """The last few results computed from an object (a scene, a split) and a hashable key: a result is
    reused for the same object -- the same one, held by a weak reference, so a cache entry keeps no
    images alive and a new object at a freed address cannot match -- and an equal key."""

    def __init__(self, kept: int = 4) -> None:
        self.kept = kept
        self.entries: list[tuple[weakref.ref, Any, Any]] = []

    def get(self, obj, key):
        for held, k, value in self.entries:
            if held() is obj and k == key:
                return value
        return None

    def put(self, obj, key, value) -> None:
        self.entries = [e for e in self.entries if e[0]() is not None][: self.kept - 1]
        self.entries.insert(0, (weakref.ref(obj), key, value))


# The carvings of this process: a carving is a function of the views and the grid alone, and the
# stages of one pipeline that a worker runs carve the same training views into the same box.
_CARVINGS = ObjectCache()


def carved_grid(aabb: Tensor, resolution: int, split, threshold: float) -> OccupancyGrid:
    """A new grid over ``aabb`` carved from the views of ``split`` (:meth:`OccupancyGrid.carve`
    with its c2w, alphas, focal and principal point).  The carving is kept for the process and
    reused for the same split object, box, resolution and threshold (the grid returned is a new
    one each time: its ``occupied`` is a copy; ``carved`` is shared, and nothing writes to it)."""
    key = (tuple(aabb.detach().cpu().flatten().tolist()), int(resolution), float(threshold))
    grid = OccupancyGrid(aabb, resolution)
    carved = _CARVINGS.get(split, key)
    if carved is not None:
        grid.carved = carved.to(grid.occupied.device)
        grid.occupied = grid.occupied & grid.carved
        return grid
    grid.carve(split.c2w, split.alphas, split.focal, threshold, split.principal)
    _CARVINGS.put(split, key, grid.carved)
    return grid
