"""The report: what accuracy costs in time.

For one pipeline (:func:`write_report`): the comparison table in the shape of the paper's
Table 1 (baseline / Top-k / Ens x PSNR, SSIM, LPIPS, ||w||_0, GFLOPs, time), the cost of
each dB gained over the baseline (training seconds and GFLOPs per image per dB), and plots
-- PSNR vs GFLOPs/image and PSNR vs training time with their Pareto fronts (the paper's
Fig. 3), the share of points per expert (:mod:`pipelines.plots`; the numbers: :mod:`pipelines.compare`).
For a sweep (:func:`pipelines.sweep_report.write_sweep_report`): PSNR
over lambda x M for each k, every model of every job on one Pareto plot, and what the stage
cache saved.  Markdown + PNG; :func:`summary_text` is the short version for a terminal.

A loss is a result: a model below the baseline is reported as "no gain" with its negative
difference, never as a cost per dB.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from pipelines import stats
from pipelines.compare import (
    CONTROL_ORDER,
    CONTROL_ROLES,
    MIXTURE_ROLES,
    ROLE_ORDER,
    SINGLE_ROLES,
    best_single,
    comparisons,
    display_name,
    marginal_costs,
    ordered,
    paired_gain,
    select_on_validation,
)
from pipelines.plots import plot_expert_share, plot_pareto
from pipelines.results import collect_models, expert_shares, model_record  # noqa: F401  (re-exported for callers)


# ---- formatting -----------------------------------------------------------------------------------------------
def _fmt(v: Any, kind: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if kind == "params":
        return f"{v / 1e6:.2f}M" if v >= 1e5 else f"{v / 1e3:.1f}k"
    if kind == "time":
        return f"{v:.0f} s" if v >= 10 else f"{v:.1f} s"
    if kind == "db":
        return f"{v:+.2f} dB"
    if kind == "ci":
        return "n/a" if not isinstance(v, dict) or v.get("ci_low") is None else f"[{v['ci_low']:.2f}, {v['ci_high']:.2f}] n={v['n']}"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1 else (f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}")
    return str(v)


TABLE_ROWS = [
    ("PSNR ↑", "psnr", ""), ("PSNR 95% CI (test views)", "psnr_ci", "ci"), ("val PSNR (selects)", "val_psnr", ""), ("SSIM ↑", "ssim", ""), ("LPIPS ↓", "lpips", ""),
    ("‖w‖₀ ↓", "nonzero_parameters", "params"), ("GFLOPs/img ↓", "gflops_per_image", ""),
    ("Time ↓ (own stage)", "train_seconds", "time"), ("Time incl. pretraining", "total_train_seconds", "time"),
    ("Render s/img", "render_seconds_per_image", ""),
    ("‖w‖₀ read by the test rays (pruned)", "nonzero_reachable", "params"),
    ("CPU s of the training stages", "total_cpu_seconds", "time"),
    ("gate share of the GFLOPs", "gate_flops_share", ""), ("points per ray", "samples_per_ray", ""),
]


def table_markdown(models: list[dict[str, Any]]) -> str:
    cols = ordered(models)
    head = "| Metric | " + " | ".join(display_name(m["label"]) for m in cols) + " |"
    sep = "|---|" + "---:|" * len(cols)
    lines = [head, sep]
    for title, key, kind in TABLE_ROWS:
        lines.append(f"| {title} | " + " | ".join(_fmt(m.get(key), kind) for m in cols) + " |")
    return "\n".join(lines)


def costs_markdown(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "_No MoE model and reference to compare._"
    lines = [f"| Model | gain over {rows[0]['reference']} | Δ train time | Δ GFLOPs/img | train s per dB | GFLOPs per dB |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        if r["verdict"] == "gain":
            s_db = _per_db(r["train_seconds_per_db"], "s")
            f_db = _per_db(r["gflops_per_db"], "GFLOPs")
        else:
            s_db = f_db = "no gain"
        lines.append(f"| {display_name(r['label'])} | {_fmt(r['gain_db'], 'db')} | {_signed(r['delta_train_seconds'], ' s')} | "
                     f"{_signed(r['delta_gflops_per_image'], '')} | {s_db} | {f_db} |")
    return "\n".join(lines)


def _signed(v, unit: str) -> str:
    return "n/a" if v is None else f"{v:+.1f}{unit}" if abs(v) < 1000 else f"{v:+.0f}{unit}"


def _per_db(v, unit: str) -> str:
    if v is None:
        return "n/a"
    if v <= 0:
        return f"none (saves {abs(v):.1f} {unit}/dB)"
    return f"{v:.1f} {unit}/dB" if v < 1000 else f"{v:.0f} {unit}/dB"


def cost_sentences(rows: list[dict[str, Any]]) -> list[str]:
    out = []
    for r in rows:
        name = display_name(r["label"])
        if r["verdict"] == "no gain":
            out.append(f"{name}: no gain over the {r['reference']} ({_fmt(r['gain_db'], 'db')}).")
        else:
            parts = []
            if r["train_seconds_per_db"] is not None:
                parts.append(f"{r['train_seconds_per_db']:.1f} s of training per dB" if r["train_seconds_per_db"] > 0
                             else "no extra training time")
            if r["gflops_per_db"] is not None:
                parts.append(f"{r['gflops_per_db']:.3f} GFLOPs/image per dB" if r["gflops_per_db"] > 0 else "no extra GFLOPs")
            sig = f" ({r['significance']})" if r.get("significance") == "not significant" else ""
            out.append(f"{name}: {_fmt(r['gain_db'], 'db')} over the {r['reference']}{sig}, costing " + " and ".join(parts) + ".")
    return out


def best_expert_sentence(models: list[dict[str, Any]]) -> str | None:
    """The best single model of the run -- any pretrained expert on its own (fewer steps, but
    possibly a better resolution for the scene) or any control -- chosen on validation views,
    and every mixture's test-view difference to it."""
    mixtures = [m for m in ordered(models) if m["role"] in MIXTURE_ROLES and m["psnr"] is not None]
    singles = [m for m in models if m["role"] in SINGLE_ROLES]
    if not singles or not mixtures:
        return None
    best = best_single(models)
    if best is None:
        return "No validation views: the best single model is not chosen (choosing it on the test views would flatter it)."
    parts = []
    for m in mixtures:
        d = paired_gain(m, best)
        parts.append(f"{display_name(m['label'])} {stats.format_diff(d)}" if d else f"{display_name(m['label'])} {m['psnr'] - best['psnr']:+.2f} dB")
    return (f"Against the best single model on validation ({display_name(best['label'])}, val {best['val_psnr']:.2f} dB, "
            f"test {best['psnr']:.2f} dB): " + "; ".join(parts) + ".")


def highest_expert_note(models: list[dict[str, Any]]) -> str | None:
    """Only the highest expert is extended (the paper's protocol); say when another pretrained
    expert was better on validation, so the reader knows which expert the controls are not."""
    experts = [m for m in models if m["role"] == "expert"]
    best = select_on_validation(models, ("expert",))
    if not experts or best is None:
        return None
    top = ordered(experts)[-1]
    if best["label"] == top["label"]:
        return f"The highest expert ({top['label']}), which the controls extend, is also the best pretrained expert on validation."
    return (f"The controls extend the highest expert ({top['label']}, val {top['val_psnr']:.2f} dB), but {best['label']} was the "
            f"best pretrained expert on validation ({best['val_psnr']:.2f} dB); the best single model is chosen among all of them.")


def comparisons_markdown(rows: list[dict[str, Any]], models: list[dict[str, Any]]) -> str:
    if not rows:
        return "_No mixture to compare._"
    labels = list(rows[0]["vs"])
    head = "| Model | " + " | ".join(f"vs {display_name(c)}" for c in labels) + " | vs best single (val-chosen) |"
    lines = [head, "|---|" + "---|" * (len(labels) + 1)]
    for r in rows:
        cells = [stats.format_diff(r["vs"][c]) if r["vs"][c] else "n/a" for c in labels]
        best = stats.format_diff(r["vs_best_single"]) + f" ({display_name(r['best_single'])})" if r["vs_best_single"] else "n/a"
        lines.append(f"| {display_name(r['label'])} | " + " | ".join(cells) + f" | {best} |")
    return "\n".join(lines)


def comparison_sentences(rows: list[dict[str, Any]]) -> list[str]:
    """One sentence per mixture: its gain over the best control (chosen on validation), in words,
    and what a single expert needed to match it."""
    out = []
    for r in rows:
        name = display_name(r["label"])
        d = r.get("vs_best_control")
        if d:
            out.append(f"{name} vs the best control ({display_name(r['best_control'])}, chosen on validation): {stats.format_diff(d)}.")
        t = r.get("time_to_match")
        if t:
            if t["matched"]:
                rel = (f", {t['ratio']:.2f}x the mixture's {t['mixture_cpu_seconds']:.0f} CPU s" if t.get("ratio") is not None else "")
                first = " (the baseline's end, where the equal-time run starts, was already there)" if t.get("at_start") else ""
                out.append(f"{name}: the single expert reached its validation PSNR ({t['mixture_val_psnr']:.2f} dB) after "
                           f"{t['cpu_seconds']:.0f} CPU s of training{rel}{first}.")
            else:
                out.append(f"{name}: the single expert never reached its validation PSNR ({t['mixture_val_psnr']:.2f} dB) within "
                           f"the budget of {t['budget_cpu_seconds']:.0f} CPU s (best {t['best_single_val_psnr']:.2f} dB).")
    return out



# ---- one pipeline ----------------------------------------------------------------------------------------------------
def _title(meta: dict[str, Any]) -> str:
    return (f"{meta.get('scene', '?')} · {meta.get('family', '?')} · M={meta.get('num_experts', '?')} · "
            f"λ={meta.get('lambda_aux', '?'):g}" if isinstance(meta.get("lambda_aux"), (int, float)) else str(meta.get("name", "")))


def write_report(models: list[dict[str, Any]], meta: dict[str, Any], out_dir: str | Path, plots: bool = True) -> dict[str, Path]:
    """report.md, report.json and (``plots``) the PNGs in ``out_dir``; returns name -> path."""
    from pipelines.stages import COMPARISON_PROTOCOL

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    main = [m for m in models if m["role"] != "expert"]
    experts = [m for m in models if m["role"] == "expert"]
    costs = marginal_costs(models)
    comps = comparisons(models)
    curve = next((m["curve"] for m in models if m.get("curve")), None)
    files: dict[str, Path] = {}
    title = _title(meta)
    if plots:
        p = plot_pareto(ordered(models), "gflops_per_image", "GFLOPs per image", out_dir / "psnr_vs_gflops.png", title)
        if p:
            files["psnr_vs_gflops"] = p
        p = plot_pareto(ordered(models), "total_cpu_seconds", "training CPU seconds (incl. pretraining)", out_dir / "psnr_vs_time.png",
                        title, y_key="val_psnr", ylabel="validation PSNR (dB)", curve=curve)
        if p:
            files["psnr_vs_time"] = p
        p = plot_expert_share(models, out_dir / "expert_share.png")
        if p:
            files["expert_share"] = p

    budgets = [(m["label"], m["budget"]) for m in sorted(main, key=lambda m: (ROLE_ORDER.get(m["role"], 9), CONTROL_ORDER.get(m["label"], 9)))
               if m["role"] in CONTROL_ROLES and m.get("budget")]
    moe_budget = next((m["budget"] for m in models if m["role"] in MIXTURE_ROLES and m.get("budget")), None)
    lines = [f"# Report: {title}", "", "## Comparison (shape of the paper's Table 1)", "", table_markdown(main) if main else "_no models_", ""]
    if experts:
        lines += ["Single experts (pretraining only):", "", table_markdown(experts), ""]
    lines += ["## Mixtures against the controls (paired per test view)", "",
              comparisons_markdown(comps, models), ""]
    lines += [f"- {s}" for s in comparison_sentences(comps)]
    best = best_expert_sentence(models)
    if best:
        lines.append(f"- {best}")
    note = highest_expert_note(models)
    if note:
        lines.append(f"- {note}")
    lines += ["", "## What each dB costs", "", costs_markdown(costs), ""]
    lines += [f"- {s}" for s in cost_sentences(costs)]
    lines += ["", "## Iteration and time budget", ""]
    for label, b in budgets:
        lines.append(f"- {display_name(label)}: {b.get('statement')}")
    if moe_budget:
        lines.append(f"- MoE / ensemble: {moe_budget.get('statement')}")
    if curve:
        lines += ["", "Equal-time single expert, validation PSNR along its run:", "",
                  "| step | training CPU s | training wall s | val PSNR |", "|---:|---:|---:|---:|"]
        lines += [f"| {p['step']} | {p['cpu_seconds']:.0f} | {p['wall_seconds']:.0f} | {_fmt(p.get('val_psnr'))} |" for p in curve]
    lines += ["", "Selection (the best single model, the best control) reads validation views only; every PSNR in the "
                  "tables is on the test views.  A difference whose 95% CI includes 0 is not significant.  Times are "
                  "training wall seconds as measured by the stages that produced each model (a stage reused from the "
                  "cache keeps the time it took when it ran); the CPU seconds of the stages (all threads, including data "
                  "loading) say what the work itself cost and are what the equal-time control matches.", ""]
    lines += ["## Figures", ""] + [f"![{k}]({v.name})" for k, v in files.items()]
    md = out_dir / "report.md"
    md.write_text("\n".join(lines) + "\n")
    js = out_dir / "report.json"
    js.write_text(json.dumps({"meta": meta, "protocol": COMPARISON_PROTOCOL, "models": models, "costs": costs,
                              "comparisons": comps}, indent=2, default=str))
    return {"report": md, "report_json": js, **files}


def summary_text(models: list[dict[str, Any]], meta: dict[str, Any] | None = None) -> str:
    """A few lines for the terminal."""
    rows = ordered([m for m in models if m["role"] != "expert"]) or ordered(models)
    header = (f"{'model':<10} {'PSNR':>7} {'95% CI':>15} {'val':>7} {'SSIM':>6} {'LPIPS':>6} {'||w||0':>8} {'GFLOPs':>8} "
              f"{'train s':>8} {'total s':>8} {'CPU s':>8}")
    lines = [header]
    for m in rows:
        ci = m.get("psnr_ci") or {}
        ci_s = f"[{ci['ci_low']:.2f},{ci['ci_high']:.2f}]" if ci.get("ci_low") is not None else "n/a"
        lines.append(f"{display_name(m['label']):<10} {_fmt(m['psnr']):>7} {ci_s:>15} {_fmt(m.get('val_psnr')):>7} {_fmt(m['ssim']):>6} "
                     f"{_fmt(m['lpips']):>6} {_fmt(m['nonzero_parameters'], 'params'):>8} {_fmt(m['gflops_per_image']):>8} "
                     f"{_fmt(m['train_seconds']):>8} {_fmt(m['total_train_seconds']):>8} {_fmt(m.get('total_cpu_seconds')):>8}")
    lines += comparison_sentences(comparisons(models))
    lines += cost_sentences(marginal_costs(models))
    best = best_expert_sentence(models)
    if best:
        lines.append(best)
    note = highest_expert_note(models)
    if note:
        lines.append(note)
    return "\n".join(lines)
