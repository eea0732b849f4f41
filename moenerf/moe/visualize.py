"""Fig. 5 pictures: the gate's expected assignment per pixel and each expert's own render.

The expected assignment of pixel r to expert i is sum_s w_s G(x_s)_i, the gate's
probability field integrated along the ray with the mixture's rendering weights.
It needs no renderer change: a helper field whose "colour" is the gate probability
of (up to) three experts and whose density is the mixture's renders exactly that
sum plus the background term (1 - opacity) * bg, which a second helper with colour 0
measures and which is then subtracted.  M experts take ceil(M / 3) + 1 renders.

Pictures (all on black: an empty pixel has no assignment):

* ``gate_expert{i}``: expert i's expected assignment, grayscale;
* ``gate_assignment`` (M = 3): the three assignments as red, green, blue;
* ``gate_argmax`` (M != 3): the most-assigned expert's colour, scaled by opacity;
* ``expert{i}``: the view rendered by expert i alone.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor

from moenerf.fields.base import Field

# Distinct colours for the argmax picture (expert 0, 1, ...), cycled beyond ten experts.
PALETTE = torch.tensor(
    [
        [0.90, 0.16, 0.16],
        [0.16, 0.70, 0.24],
        [0.20, 0.35, 0.95],
        [0.95, 0.75, 0.10],
        [0.65, 0.25, 0.85],
        [0.10, 0.80, 0.85],
        [0.95, 0.45, 0.70],
        [0.55, 0.40, 0.20],
        [0.60, 0.60, 0.60],
        [1.00, 1.00, 1.00],
    ]
)


class GateProbe(Field):
    """Renders G(x)_i for the experts in ``channels`` (at most 3) as colour, with the mixture's density."""

    family = "moe-gate-probe"

    def __init__(self, moe, channels: list[int]) -> None:
        super().__init__(moe.aabb)
        if len(channels) > 3:
            raise ValueError(f"a gate probe renders at most 3 experts at once, got {len(channels)}")
        object.__setattr__(self, "_moe", moe)  # a reference, not a submodule
        self.channels = list(channels)
        self.aabb = self.aabb.to(moe.aabb.device)

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        sigma, probs = self._moe.gate_and_density(x, d)
        rgb = torch.zeros(x.shape[0], 3, dtype=sigma.dtype, device=x.device)
        if self.channels:
            rgb[:, : len(self.channels)] = probs[:, self.channels].to(sigma.dtype)
        return rgb, sigma

    def density(self, x: Tensor) -> Tensor:
        return self._moe.density(x)

    def skip_density(self, x: Tensor) -> Tensor:
        return self._moe.skip_density(x)

    def resolution(self) -> dict[str, Any]:
        return self._moe.resolution()


def expected_assignment(moe, render_view: Callable[[Field], dict[str, Tensor]]) -> Tensor:
    """[H, W, M]: sum over each pixel's samples of rendering weight x G(x)_i."""
    background = render_view(GateProbe(moe, []))["rgb"]
    maps = []
    for start in range(0, moe.num_experts, 3):
        channels = list(range(start, min(start + 3, moe.num_experts)))
        rendered = render_view(GateProbe(moe, channels))["rgb"] - background
        maps += [rendered[..., j] for j in range(len(channels))]
    return torch.stack(maps, dim=-1).clamp(0, 1)


def gate_pictures(moe, render_view: Callable[[Field], dict[str, Tensor]]) -> dict[str, Tensor]:
    """The Fig. 5 pictures of one view, {name: [H, W, 3] in [0, 1]} (see the module docstring)."""
    assign = expected_assignment(moe, render_view)
    m = assign.shape[-1]
    out: dict[str, Tensor] = {}
    for i in range(m):
        out[f"gate_expert{i}"] = assign[..., i : i + 1].expand(*assign.shape[:-1], 3).contiguous()
    if m == 3:
        out["gate_assignment"] = assign.contiguous()
    else:
        opacity = assign.sum(dim=-1).clamp(0, 1)
        palette = PALETTE.to(assign.device, assign.dtype)
        colour = palette[assign.argmax(dim=-1) % palette.shape[0]]
        out["gate_argmax"] = colour * opacity[..., None]
    for i, expert in enumerate(moe.experts):
        out[f"expert{i}"] = render_view(expert)["rgb"].clamp(0, 1)
    return out
