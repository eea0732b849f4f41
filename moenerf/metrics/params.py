"""Non-zero parameters ||w||_0, the paper's model-size figure.

Which tensors count is the field's decision (:meth:`Field.counted_tensors`);
this module only counts exactly non-zero entries and says so in the results.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

PARAMETER_CONVENTION = (
    "||w||_0 = number of exactly non-zero entries of the tensors a field lists in counted_tensors() "
    "(all trainable parameters: grids, factors, hash tables, MLP weights and biases); "
    "buffers such as the box and occupancy masks are not counted"
)


def _counted(field: Any) -> dict[str, Tensor]:
    if hasattr(field, "counted_tensors"):
        tensors = field.counted_tensors()
    elif isinstance(field, nn.Module):
        tensors = dict(field.named_parameters())
    else:
        raise TypeError(f"count_nonzero needs a field (or nn.Module), got {type(field).__name__}")
    if not isinstance(tensors, dict):
        raise TypeError(f"counted_tensors() must return a dict name -> tensor, got {type(tensors).__name__}")
    for name, t in tensors.items():
        if not isinstance(t, Tensor):
            raise TypeError(f"counted tensor {name!r} is a {type(t).__name__}, not a tensor")
    return tensors


@torch.no_grad()
def count_nonzero(field: Any) -> dict[str, Any]:
    """{"total", "nonzero", "tensors": {name: {"shape", "total", "nonzero"}}, "convention"}.

    ``total`` is the number of entries, ``nonzero`` those != 0 (NaN counts as non-zero).
    """
    per: dict[str, dict[str, Any]] = {}
    for name, t in _counted(field).items():
        per[name] = {"shape": list(t.shape), "total": int(t.numel()), "nonzero": int(torch.count_nonzero(t))}
    return {
        "total": sum(v["total"] for v in per.values()),
        "nonzero": sum(v["nonzero"] for v in per.values()),
        "tensors": per,
        "convention": PARAMETER_CONVENTION,
    }
