"""Sec. 3.5: load balancing (Eq. 10) and the resolution-weighted auxiliary loss (Eq. 11-12).

    L_rw-aux = M / |B|^2 * sum_i c_i m_i w_i,   m_i = sum_{x in B} G(x)_i

c_i are *hard* counts (how many points the router dispatched to expert i; no
gradient), m_i the *soft* sums of the full softmax probabilities (before top-k):
the gradient reaches the gate through m_i alone.

Values to keep in mind (k = experts per point):

* a perfectly balanced batch gives L_aux = k with the paper's |B| (``"batch"``),
  1/k with the authors' k|B| (``"k_batch"``); both are 1 for k = 1;
* total imbalance (every point to one expert with probability 1) gives M (k = 1);
* an empty batch gives 0, still attached to the graph so ``backward`` works.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# The list hard-coded in the authors' dvgo/moe_main.py; "3,35" (a decimal comma) split into 3 and 35.
AUTHORS_WEIGHTS = (1.0, 1.5, 2.23, 3.0, 35.0)

WEIGHT_SCHEMES = ("paper", "authors", "uniform")
NORMALIZERS = ("batch", "k_batch")


def resolution_weights(num_experts: int, scheme: str = "paper") -> Tensor:
    """w_i for experts sorted by increasing resolution, [M] float64.

    ``"paper"``: Eq. 12, w_i = M^(i/(M-1)) for i = 0..M-1 (1 for the lowest, M for the highest);
    ``"authors"``: the released list [1, 1.5, 2.23, 3, 35] truncated to M (at most 5 experts);
    ``"uniform"``: all ones, i.e. plain L_aux (Eq. 10).
    """
    m = int(num_experts)
    if m < 1:
        raise ValueError(f"resolution_weights: need at least one expert, got {num_experts}")
    if scheme == "paper":
        if m == 1:
            return torch.ones(1, dtype=torch.float64)
        i = torch.arange(m, dtype=torch.float64)
        return torch.exp(i * (math.log(m) / (m - 1)))
    if scheme == "authors":
        if m > len(AUTHORS_WEIGHTS):
            raise ValueError(f"the authors' weight list has {len(AUTHORS_WEIGHTS)} entries, cannot weight {m} experts")
        return torch.tensor(AUTHORS_WEIGHTS[:m], dtype=torch.float64)
    if scheme == "uniform":
        return torch.ones(m, dtype=torch.float64)
    raise ValueError(f"unknown aux-loss weight scheme {scheme!r}; expected one of {', '.join(WEIGHT_SCHEMES)}")


def expert_counts(indices: Tensor, num_experts: int) -> Tensor:
    """c_i: how many (point, slot) pairs the router sent to each expert.  indices: [N, k] -> [M]."""
    return torch.bincount(indices.reshape(-1), minlength=num_experts)


def load_balance_loss(
    probs: Tensor,
    counts: Tensor | list[int],
    weights: Tensor | None = None,
    normalizer: str = "batch",
    k: int = 1,
) -> Tensor:
    """Eq. 11 (Eq. 10 when ``weights`` is None).

    probs:   [N, M] full softmax probabilities of the points in the batch (differentiable)
    counts:  [M] hard counts c_i (detached; a list of ints is accepted)
    weights: [M] w_i, or None for ones
    normalizer: ``"batch"`` divides by |B|^2 = N^2 (paper), ``"k_batch"`` by (kN)^2 (authors)
    """
    if probs.dim() != 2:
        raise ValueError(f"load_balance_loss: probs must be [N, M], got shape {list(probs.shape)}")
    if normalizer not in NORMALIZERS:
        raise ValueError(f"unknown aux-loss normalizer {normalizer!r}; expected one of {', '.join(NORMALIZERS)}")
    n, m = probs.shape
    if n == 0:
        return probs.sum() * 0.0  # an empty batch: 0, and backward still works
    dtype = torch.promote_types(probs.dtype, torch.float32)
    c = torch.as_tensor(counts, device=probs.device).to(dtype).detach()
    if c.shape != (m,):
        raise ValueError(f"load_balance_loss: counts must have {m} entries, got shape {list(c.shape)}")
    w = torch.ones(m, dtype=dtype, device=probs.device) if weights is None else weights.to(device=probs.device, dtype=dtype)
    batch = float(n) if normalizer == "batch" else float(k * n)
    # Divide each factor by |B| before multiplying: no N^2-sized intermediate, whatever the batch.
    m_i = probs.to(dtype).sum(dim=0) / batch
    return m * torch.sum((c / batch) * m_i * w)
