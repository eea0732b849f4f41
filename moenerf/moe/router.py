"""Sec. 3.4: top-k routing (Eq. 8), sparse dispatch and the weighted combine (Eq. 9).

Each expert evaluates only the points routed to it: the router groups the
(point, slot) pairs by expert with one stable sort and hands each expert the
index list of its points; the outputs are scattered back with ``index_add``.
There is no dense [M, N] buffer, and the only host synchronisation is a single
read of the per-expert counts (an expert needs to know how many points it gets).

Combine modes:

* ``"density"`` (paper, Eq. 9): sigma = sum_i g_i sigma_i, c = sum_i g_i c_i;
* ``"alpha"`` (authors' code): alpha = sum_i g_i alpha_i with alpha_i = 1 - exp(-sigma_i step),
  c = sum_i g_i c_i, returned as the density sigma = -log(1 - alpha) / step that gives that
  alpha over one full step.  ``step`` is the mixture's nominal sampling step; on the last,
  shortened interval of a ray the renderer's alpha then differs slightly from the mixed one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from moenerf.fields import native
from moenerf.render import MAX_OPTICAL_DEPTH

COMBINE_MODES = ("density", "alpha")


def top_k(probs: Tensor, k: int, renormalize: bool = False) -> tuple[Tensor, Tensor]:
    """The k largest probabilities per point and their experts, [N, k] each.

    Ties are broken deterministically in favour of the lower expert index (a stable
    descending sort; ``torch.topk`` gives no such guarantee).  With k = M every expert is
    selected in index order.  ``renormalize`` divides the selected probabilities by their sum
    (the authors' choice for k > 1).
    """
    if probs.dim() != 2:
        raise ValueError(f"top_k: probs must be [N, M], got shape {list(probs.shape)}")
    n, m = probs.shape
    if not 1 <= k <= m:
        raise ValueError(f"top_k: k must be between 1 and the number of experts ({m}), got {k}")
    if k == m:
        values = probs
        indices = torch.arange(m, device=probs.device).expand(n, m)
    elif native.applies_to_top_k(probs):  # the same indices; on three experts about 2x faster than the sort
        indices = native.top_k_order(probs, k)
        values = probs.gather(1, indices)
    else:
        values, indices = torch.sort(probs, dim=-1, descending=True, stable=True)
        values, indices = values[:, :k], indices[:, :k]
    if renormalize:
        values = values / values.sum(dim=-1, keepdim=True).clamp(min=torch.finfo(values.dtype).tiny)
    return values, indices


@dataclass
class Dispatch:
    """(point, slot) pairs grouped by expert.

    counts:      [M] Python ints, points routed to each expert
    point_index: [N*k] point ids, expert 0's first, ascending within an expert (or None when
                 every expert gets every point in order: k = M)
    gate_weight: [N*k] matching gate weights, in the same order (or [N, M] when point_index is None)
    """

    counts: list[int]
    point_index: Tensor | None
    gate_weight: Tensor
    num_points: int

    def expert(self, i: int) -> tuple[Tensor | None, Tensor]:
        """(point ids or None for "all points in order", gate weights [n_i]) of expert i."""
        if self.point_index is None:
            return None, self.gate_weight[:, i]
        start = sum(self.counts[:i])
        end = start + self.counts[i]
        return self.point_index[start:end], self.gate_weight[start:end]


def dispatch(values: Tensor, indices: Tensor, num_experts: int) -> Dispatch:
    """Group the top-k selections [N, k] by expert."""
    n, k = indices.shape
    if k == num_experts:
        return Dispatch([n] * num_experts, None, values, n)
    flat = indices.reshape(-1)
    order = torch.argsort(flat, stable=True)  # stable: points stay ascending within each expert
    counts = torch.bincount(flat, minlength=num_experts).tolist()  # the one host sync
    return Dispatch(counts, order // k, values.reshape(-1).index_select(0, order), n)


class Combiner:
    """Accumulates sum_i g_i E_i(x) into [N] / [N, 3] outputs (Eq. 9), one expert at a time."""

    def __init__(self, num_points: int, mode: str, step: float | None, dtype: torch.dtype, device, with_rgb: bool = True):
        if mode not in COMBINE_MODES:
            raise ValueError(f"unknown combine mode {mode!r}; expected one of {', '.join(COMBINE_MODES)}")
        if mode == "alpha" and not (step and step > 0):
            raise ValueError("combine='alpha' needs a positive sampling step (the mixture's filter_step)")
        self.mode, self.step = mode, step
        self.mixed = torch.zeros(num_points, dtype=dtype, device=device)  # sigma or alpha
        self.rgb = torch.zeros(num_points, 3, dtype=dtype, device=device) if with_rgb else None

    def _density_term(self, sigma: Tensor) -> Tensor:
        if self.mode == "density":
            return sigma
        return -torch.expm1(-(sigma * self.step).clamp(min=0, max=MAX_OPTICAL_DEPTH))

    def add(self, index: Tensor | None, weight: Tensor, sigma: Tensor, rgb: Tensor | None = None) -> None:
        """index: [n] point ids (None: all points in order); weight, sigma: [n]; rgb: [n, 3]."""
        weight = weight.to(self.mixed.dtype)
        sigma = sigma.to(self.mixed.dtype)
        # a gate weight of exactly 0 on an infinite density adds nothing (not 0 * inf = NaN)
        sigma = torch.where((weight == 0) & torch.isinf(sigma), torch.zeros_like(sigma), sigma)
        term = weight * self._density_term(sigma)
        if index is None:
            self.mixed = self.mixed + term
        else:
            self.mixed = self.mixed.index_add(0, index, term)
        if self.rgb is not None and rgb is not None:
            colour = weight[:, None] * rgb.to(self.rgb.dtype)
            self.rgb = self.rgb + colour if index is None else self.rgb.index_add(0, index, colour)

    def sigma(self) -> Tensor:
        if self.mode == "density":
            return self.mixed
        # alpha -> the density giving that alpha over one step; capped where alpha rounds to 1.
        alpha = self.mixed.clamp(min=0, max=1)
        tau = -torch.log1p(-alpha.clamp(max=1 - torch.finfo(alpha.dtype).eps))
        return tau.clamp(max=MAX_OPTICAL_DEPTH) / self.step
