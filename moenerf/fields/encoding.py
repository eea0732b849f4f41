"""Building blocks shared by field families (and the gate): encodings and grids."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def positional_encoding(x: Tensor, num_freqs: int) -> Tensor:
    """[x, sin(2^l x), cos(2^l x)] for l < num_freqs (NeRF/DVGO view encoding): [P, D*(1+2L)]."""
    if num_freqs == 0:
        return x
    freqs = 2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)
    scaled = (x[..., None] * freqs).flatten(-2)
    return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=-1)


def positional_encoding_dim(dim: int, num_freqs: int) -> int:
    return dim * (1 + 2 * num_freqs)


class DenseGrid(nn.Module):
    """A dense C-channel voxel grid over [-1, 1]^3, read by trilinear interpolation.

    Values sit on the grid's vertices (``align_corners=True``: the corner voxels'
    centres are the box corners); points outside the box read zeros.
    """

    def __init__(self, channels: int, shape: list[int] | tuple[int, int, int], init_std: float = 0.0) -> None:
        super().__init__()
        self.channels = int(channels)
        self.shape = tuple(int(s) for s in shape)
        grid = torch.zeros(1, self.channels, *self.shape)
        if init_std > 0:
            grid.normal_(0.0, init_std)
        self.grid = nn.Parameter(grid)

    def forward(self, xn: Tensor) -> Tensor:
        """xn: [P, 3] in [-1, 1] (x, y, z) -> [P, C]."""
        if xn.shape[0] == 0:
            return xn.new_zeros(0, self.channels)
        # grid_sample indexes the last spatial dim with the first coordinate: pass (z, y, x).
        g = xn.flip(-1).reshape(1, 1, 1, -1, 3).to(self.grid.dtype)
        out = F.grid_sample(self.grid, g, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(self.channels, -1).T

    @torch.no_grad()
    def resample(self, shape: list[int] | tuple[int, int, int]) -> None:
        """Trilinearly resample to a new shape (progressive upscaling)."""
        self.shape = tuple(int(s) for s in shape)
        new = F.interpolate(self.grid.data, size=self.shape, mode="trilinear", align_corners=True)
        self.grid = nn.Parameter(new.contiguous())

    def total_variation(self) -> Tensor:
        g = self.grid
        tv = g.new_zeros(())
        for dim in (2, 3, 4):
            if g.shape[dim] > 1:
                tv = tv + (g.diff(dim=dim) ** 2).mean()
        return tv


class MLP(nn.Sequential):
    """Linear-ReLU stack; ``widths`` = [in, hidden..., out]; no activation after the last layer."""

    def __init__(self, widths: list[int]) -> None:
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)
        self.widths = list(widths)
