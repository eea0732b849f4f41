"""Non-finite guards: a NaN or inf in a field, a loss or a gradient stops the work with one
line naming where it is, instead of training on (one Adam step spreads a NaN gradient into
most parameter tensors) or evaluating a broken field into a plausible-looking number."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import Tensor, nn
from torch.multiprocessing.reductions import StorageWeakRef


class NonFiniteError(ValueError):
    """A NaN or infinity where numbers must be finite; the message says where, in one line."""


def _floating(named: Iterable[tuple[str, Tensor]]) -> Iterable[tuple[str, Tensor]]:
    for name, t in named:
        if t is not None and t.is_floating_point():
            yield name, t


def nonfinite_tensors(module: nn.Module) -> list[tuple[str, int, int]]:
    """(name, non-finite count, numel) of every floating parameter or buffer holding a NaN/inf."""
    bad = []
    for name, t in _floating(list(module.named_parameters()) + list(module.named_buffers())):
        count = int((~torch.isfinite(t.detach())).sum())
        if count:
            bad.append((name, count, t.numel()))
    return bad


def _describe(bad: list[tuple[str, int, int]], limit: int = 3) -> str:
    parts = [f"{name} ({count} of {numel} values)" for name, count, numel in bad[:limit]]
    more = f" and {len(bad) - limit} more" if len(bad) > limit else ""
    return ", ".join(parts) + more


def check_finite_field(field: nn.Module, what: str) -> None:
    """Raise :class:`NonFiniteError` if any parameter or buffer of ``field`` is NaN or inf."""
    bad = nonfinite_tensors(field)
    if bad:
        raise NonFiniteError(f"{what}: the field holds non-finite values in {_describe(bad)}")


# ---- gradients known finite without reading them ---------------------------------------------
# A kernel that makes a gradient can often prove it finite from much less than the gradient: a
# grid's gradient from a trilinear backward (moenerf/fields/native) is, cell by cell, a float
# sum of upstream values times weights in [0, 1], so every cell is finite when the upstream
# values' absolute sum is finite and far enough below the float32 maximum (how far: the rounding
# bound below).  The guard's per-step norm then skips that tensor -- for a dense expert, a pass
# over its whole grids (millions of values) replaced by one over the points' values.

# FLT_MAX / 4: n additions (rounded to nearest) of products (each rounded once) give at most
# (1 + 2^-24)^(n + 1) times the exact sum of the products' magnitudes, under e < 4 for n < 2^24
# additions a cell, with room to spare for the float64 rounding of the absolute sum itself
_CERTIFIED_LIMIT = torch.finfo(torch.float32).max / 4
_MAX_CERTIFIED_TERMS = 2**24
# by storage (its StorageImpl address): a weak reference to the storage, which keeps that address
# from being reused while the entry lives, and the certified tensor's extent and version
_certified: dict[int, tuple[StorageWeakRef, int, int, int]] = {}


def certify_finite(grad: Tensor, abs_sum: float, terms: int) -> bool:
    """Record that ``grad`` (float32, every element a float sum of at most ``terms`` products of
    an upstream value with a weight in [0, 1], starting from zero) is finite, when the upstream
    values' absolute sum ``abs_sum`` (exact or rounded up, e.g. in float64) proves it.  Returns
    whether it did.  The record holds while ``grad``, or a view of all of it, is unchanged (views
    share its version counter)."""
    for key in [k for k, entry in _certified.items() if entry[0].expired()]:
        del _certified[key]
    storage = grad.untyped_storage()
    if grad.dtype != torch.float32 or not abs_sum < _CERTIFIED_LIMIT or terms >= _MAX_CERTIFIED_TERMS:
        _certified.pop(storage._cdata, None)
        return False  # NaN or inf sums fail the comparison too
    _certified[storage._cdata] = (StorageWeakRef(storage), grad.storage_offset(), grad.numel(), grad._version)
    return True


def certified_finite(grad: Tensor) -> bool:
    """Whether ``grad`` is, or is a view of all of, a tensor :func:`certify_finite` recorded, with
    nothing written to it since."""
    entry = _certified.get(grad.untyped_storage()._cdata)
    return (entry is not None and not entry[0].expired() and entry[1:] == (grad.storage_offset(), grad.numel(), grad._version)
            and grad.dtype == torch.float32)


def nonfinite_gradients(module: nn.Module) -> list[tuple[str, int, int]]:
    """Like :func:`nonfinite_tensors` for the parameters' gradients.  One fused norm per step on
    the happy path (a NaN or inf anywhere makes the norm non-finite), over the gradients not
    already known finite (:func:`certify_finite`); names only when it fails."""
    named = [(n, p.grad) for n, p in module.named_parameters() if p.grad is not None]
    unproven = [g for _, g in named if not certified_finite(g)]
    if not unproven:
        return []
    norms = torch._foreach_norm(unproven)
    if bool(torch.isfinite(torch.stack(norms)).all()):
        return []
    # the norm can also overflow on finite values: only tensors holding a NaN/inf are named,
    # and none named means no error
    bad = []
    for name, g in named:
        count = int((~torch.isfinite(g)).sum())
        if count:
            bad.append((name, count, g.numel()))
    return bad


def describe_losses(total: Tensor, terms: Mapping[str, Tensor]) -> str:
    values = {"loss": total, **terms}
    return ", ".join(f"{k}={float(v.detach()):.6g}" for k, v in values.items())


def step_problem(step: int, loss: Tensor, terms: Mapping[str, Tensor], field: nn.Module, stage: str) -> str | None:
    """None when the step's loss is finite (checked before backward), else the reason."""
    if bool(torch.isfinite(loss.detach())):
        return None
    bad_terms = [k for k, v in terms.items() if not bool(torch.isfinite(v.detach()).all())]
    where = f"non-finite {', '.join(bad_terms)}" if bad_terms else "non-finite loss"
    bad = nonfinite_tensors(field)
    cause = f"; the field holds non-finite values in {_describe(bad)}" if bad else ""
    return f"step {step}: {where} during {stage} ({describe_losses(loss, terms)}){cause}"


def gradient_problem(step: int, loss: Tensor, terms: Mapping[str, Tensor], field: nn.Module) -> str | None:
    """None when every gradient is finite (checked after backward, before the optimizer step)."""
    bad = nonfinite_gradients(field)
    if not bad:
        return None
    return f"step {step}: non-finite gradient of {_describe(bad)} ({describe_losses(loss, terms)})"
