"""Which model wins, and by how much: the numbers behind the report.

Ordering and naming of models, selection on validation views (the best single model, the best
control, the reference a mixture is measured against), paired per-view gains, time to match,
the cost of each dB over the reference, and Pareto fronts.  Pure functions of model records
(:mod:`pipelines.results`); no files, no plots.
"""

from __future__ import annotations

import math
from typing import Any

from pipelines import stats

ROLE_ORDER = {"baseline": 0, "control": 1, "moe": 2, "ensemble": 3, "expert": 4}
SINGLE_ROLES = ("expert", "baseline", "control")
CONTROL_ROLES = ("baseline", "control")
MIXTURE_ROLES = ("moe", "ensemble")
CONTROL_ORDER = {"baseline": 0, "restart": 1, "equal_time": 2}


# ---- collecting ---------------------------------------------------------------------------------------
def ordered(models: list[dict[str, Any]]) -> list[dict[str, Any]]:
    def key(m):
        label = m["label"]
        k = int(label[3:]) if label.startswith("top") and label[3:].isdigit() else 0
        e = int(label[6:]) if label.startswith("expert") and label[6:].isdigit() else 0
        return (ROLE_ORDER.get(m["role"], 9), k, e)

    return sorted(models, key=key)


def display_name(label: str) -> str:
    if label.startswith("top") and label[3:].isdigit():
        return f"Top-{label[3:]}"
    return {"ensemble": "Ens", "baseline": "baseline", "restart": "restart", "equal_time": "equal-time"}.get(label, label)


# ---- numbers ----------------------------------------------------------------------------------------------
def select_on_validation(models: list[dict[str, Any]], roles: tuple[str, ...]) -> dict[str, Any] | None:
    """The model of ``roles`` with the best *validation* PSNR (None when no model of those roles
    has validation views).  Test PSNR never enters: it is what the choice is then reported on."""
    cands = [m for m in models if m["role"] in roles and m.get("val_psnr") is not None]
    return max(ordered(cands), key=lambda m: m["val_psnr"]) if cands else None


def best_single(models: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The best single model: every pretrained expert and every control, chosen on validation."""
    return select_on_validation(models, SINGLE_ROLES)


def best_control(models: list[dict[str, Any]]) -> dict[str, Any] | None:
    return select_on_validation(models, CONTROL_ROLES)


def reference(models: list[dict[str, Any]]) -> dict[str, Any] | None:
    """What gains are measured against: the best single model chosen on validation views; without
    validation views the extended baseline, else the highest expert (and the report says so)."""
    best = best_single(models)
    if best is not None:
        return best
    for m in models:
        if m["role"] == "baseline":
            return m
    experts = [m for m in models if m["role"] == "expert"]
    return ordered(experts)[-1] if experts else None


def paired_gain(model: dict[str, Any], ref: dict[str, Any], split: str = "test") -> dict[str, Any] | None:
    """``model - ref`` per view on ``split`` (test: what is reported)."""
    key = "test_psnr_per_view" if split == "test" else "val_psnr_per_view"
    a, b = model.get(key) or [], ref.get(key) or []
    if not a or len(a) != len(b):
        return None
    return stats.paired_difference(a, b)


def comparisons(models: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For every mixture: the paired test-view difference to each control and to the best single
    model (chosen on validation), and to the best control (chosen on validation)."""
    controls = sorted([m for m in models if m["role"] in CONTROL_ROLES], key=lambda m: CONTROL_ORDER.get(m["label"], 9))
    best, best_ctl = best_single(models), best_control(models)
    rows = []
    for m in ordered(models):
        if m["role"] not in MIXTURE_ROLES:
            continue
        row = {"label": m["label"], "vs": {c["label"]: paired_gain(m, c) for c in controls},
               "best_single": best["label"] if best else None, "best_control": best_ctl["label"] if best_ctl else None}
        row["vs_best_single"] = paired_gain(m, best) if best else None
        row["vs_best_control"] = paired_gain(m, best_ctl) if best_ctl else None
        row["time_to_match"] = time_to_match(m, models)
        rows.append(row)
    return rows


def time_to_match(mixture: dict[str, Any], models: list[dict[str, Any]]) -> dict[str, Any] | None:
    """How long the equal-time single expert trained before its validation PSNR reached the
    mixture's: the first point of its curve at or above it (CPU seconds), or None within the budget."""
    control = next((m for m in models if m.get("curve")), None)
    target, cpu = mixture.get("val_psnr"), mixture.get("total_cpu_seconds")
    if control is None or target is None:
        return None
    curve = [p for p in control["curve"] if p.get("val_psnr") is not None]
    hit = next((p for p in curve if p["val_psnr"] >= target), None)
    at_same = _interp(curve, cpu) if cpu is not None else None
    out = {"mixture_val_psnr": target, "mixture_cpu_seconds": cpu, "single_val_psnr_at_same_cpu": at_same,
           "budget_cpu_seconds": curve[-1]["cpu_seconds"] if curve else None,
           "best_single_val_psnr": max((p["val_psnr"] for p in curve), default=None)}
    if hit is None:
        out.update(matched=False, cpu_seconds=None, extra_cpu_seconds=None, ratio=None)
    else:
        out.update(matched=True, cpu_seconds=hit["cpu_seconds"], wall_seconds=hit.get("wall_seconds"), step=hit["step"],
                   at_start=hit is curve[0],
                   extra_cpu_seconds=hit["cpu_seconds"] - cpu if cpu is not None else None,
                   ratio=hit["cpu_seconds"] / cpu if cpu else None)
    return out


def _interp(curve: list[dict[str, Any]], x: float) -> float | None:
    """The curve's validation PSNR at ``x`` CPU seconds (linear between points; None outside)."""
    for a, b in zip(curve, curve[1:]):
        if a["cpu_seconds"] <= x <= b["cpu_seconds"]:
            span = b["cpu_seconds"] - a["cpu_seconds"]
            w = 0.0 if span <= 0 else (x - a["cpu_seconds"]) / span
            return a["val_psnr"] + w * (b["val_psnr"] - a["val_psnr"])
    return None


def marginal_costs(models: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For every MoE / ensemble model: dB gained over the reference and what each dB costs."""
    ref = reference(models)
    rows = []
    if ref is None or ref["psnr"] is None:
        return rows
    for m in ordered(models):
        if m["role"] not in ("moe", "ensemble") or m["psnr"] is None:
            continue
        gain = m["psnr"] - ref["psnr"]
        d_time = _diff(m.get("total_train_seconds"), ref.get("total_train_seconds"))
        d_flops = _diff(m.get("gflops_per_image"), ref.get("gflops_per_image"))
        d_render = _diff(m.get("render_seconds_per_image"), ref.get("render_seconds_per_image"))
        paired = paired_gain(m, ref)
        row = {"label": m["label"], "reference": ref["label"], "gain_db": gain, "delta_train_seconds": d_time,
               "delta_gflops_per_image": d_flops, "delta_render_seconds_per_image": d_render,
               "paired": paired, "significance": stats.verdict(paired) if paired else None}
        if gain > 0:
            row["train_seconds_per_db"] = d_time / gain if d_time is not None else None
            row["gflops_per_db"] = d_flops / gain if d_flops is not None else None
            row["verdict"] = "gain"
        else:
            row["train_seconds_per_db"] = row["gflops_per_db"] = None
            row["verdict"] = "no gain"
        rows.append(row)
    return rows


def _diff(a, b):
    return None if a is None or b is None else float(a) - float(b)


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats on both cost (lower) and PSNR (higher),
    sorted by cost."""
    idx = [i for i, (c, p) in enumerate(points) if c is not None and p is not None and math.isfinite(c) and math.isfinite(p)]
    idx.sort(key=lambda i: (points[i][0], -points[i][1]))
    front, best = [], -math.inf
    for i in idx:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return front
