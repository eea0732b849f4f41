"""Non-finite guards: a NaN or inf in a field, a loss or a gradient stops the work with one
line naming where it is, instead of training on (one Adam step spreads a NaN gradient into
most parameter tensors) or evaluating a broken field into a plausible-looking number."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import Tensor, nn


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


def nonfinite_gradients(module: nn.Module) -> list[tuple[str, int, int]]:
    """Like :func:`nonfinite_tensors` for the parameters' gradients.  One fused norm per step on
    the happy path (a NaN or inf anywhere makes the norm non-finite); names only when it fails."""
    named = [(n, p.grad) for n, p in module.named_parameters() if p.grad is not None]
    if not named:
        return []
    norms = torch._foreach_norm([g for _, g in named])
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
