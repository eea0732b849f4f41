"""The report: what accuracy costs in time.

For one pipeline (:func:`write_report`): the comparison table in the shape of the paper's
Table 1 (baseline / Top-k / Ens x PSNR, SSIM, LPIPS, ||w||_0, GFLOPs, time), the cost of
each dB gained over the baseline (training seconds and GFLOPs per image per dB), and plots
-- PSNR vs GFLOPs/image and PSNR vs training time with their Pareto fronts (the paper's
Fig. 3), the share of points per expert.  For a sweep (:func:`write_sweep_report`): PSNR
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
from pipelines.results import collect_models, expert_shares, model_record  # noqa: F401  (re-exported for callers)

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


# ---- plots ---------------------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_pareto(models: list[dict[str, Any]], cost_key: str, xlabel: str, path: Path, title: str, *, y_key: str = "psnr",
                ylabel: str = "test PSNR (dB)", curve: list[dict[str, Any]] | None = None) -> Path | None:
    pts = [(m.get(cost_key), m.get(y_key)) for m in models]
    if not any(c is not None and p is not None for c, p in pts):
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=110)
    colours = {"baseline": "black", "control": "tab:purple", "moe": "tab:blue", "ensemble": "tab:red", "expert": "tab:gray"}
    if curve:
        xs = [p["cpu_seconds"] for p in curve if p.get("val_psnr") is not None]
        ys = [p["val_psnr"] for p in curve if p.get("val_psnr") is not None]
        ax.plot(xs, ys, "-o", color="tab:purple", markersize=3, alpha=0.7, label="single expert kept training (equal-time run)", zorder=1)
    for m, (c, p) in zip(models, pts):
        if c is None or p is None:
            continue
        ax.scatter([c], [p], color=colours.get(m["role"], "tab:green"), s=40, zorder=3)
        ax.annotate(m.get("plot_label") or display_name(m["label"]), (c, p), textcoords="offset points", xytext=(4, 4), fontsize=8)
    front = pareto_front(pts)
    if len(front) > 1:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "--", color="tab:orange", label="Pareto front", zorder=2)
    if len(front) > 1 or curve:
        ax.legend(loc="best", fontsize=8)
    ax.margins(x=0.12, y=0.12)  # room for the labels of the extreme points
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_expert_share(models: list[dict[str, Any]], path: Path) -> Path | None:
    moes = [m for m in ordered(models) if m.get("expert_share")]
    if not moes:
        return None
    plt = _pyplot()
    names = sorted({e for m in moes for e in m["expert_share"]}, key=lambda s: int(s[6:]) if s[6:].isdigit() else 0)
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    width = 0.8 / len(moes)
    for j, m in enumerate(moes):
        xs = [i + (j - (len(moes) - 1) / 2) * width for i in range(len(names))]
        ax.bar(xs, [m["expert_share"].get(n, 0.0) for n in names], width, label=display_name(m["label"]))
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("share of evaluated points")
    ax.set_title("Points per expert on the test views (low -> high resolution)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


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


# ---- a sweep ----------------------------------------------------------------------------------------------------------
def write_sweep_report(jobs: list[dict[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    """``jobs``: pipeline summaries (``run_pipeline``'s return value, or its JSON file)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    lambdas = sorted({float(j["meta"]["lambda_aux"]) for j in jobs})
    ms = sorted({int(j["meta"]["num_experts"]) for j in jobs})
    labels = [lab for lab in ("baseline",) + tuple(f"top{k}" for k in range(1, 17)) + ("ensemble",)
              if any(m["label"] == lab for j in jobs for m in j["models"])]

    def cell(lam, M, label):
        for j in jobs:
            if float(j["meta"]["lambda_aux"]) == lam and int(j["meta"]["num_experts"]) == M:
                for m in j["models"]:
                    if m["label"] == label:
                        return m
        return None

    lines = [f"# Sweep report: {len(jobs)} jobs over λ ∈ {{{', '.join(f'{x:g}' for x in lambdas)}}} × M ∈ {{{', '.join(map(str, ms))}}}", ""]
    for label in labels:
        what = "test PSNR" if label == "baseline" else "test PSNR (gain over that job's baseline)"
        lines += [f"## {display_name(label)}: {what}", "",
                  "| λ \\ M | " + " | ".join(str(M) for M in ms) + " |", "|---|" + "---:|" * len(ms)]
        for lam in lambdas:
            row = []
            for M in ms:
                m = cell(lam, M, label)
                if m is None or m["psnr"] is None:
                    row.append("–")
                    continue
                base = cell(lam, M, "baseline")
                gain = "" if label == "baseline" or base is None else f" ({m['psnr'] - base['psnr']:+.2f})"
                row.append(f"{m['psnr']:.2f}{gain}")
            lines.append(f"| {lam:g} | " + " | ".join(row) + " |")
        lines.append("")

    moe_labels = [lab for lab in labels if lab.startswith("top")]
    if moe_labels and lambdas and ms:
        plt = _pyplot()
        fig, axes = plt.subplots(1, len(moe_labels), figsize=(4.2 * len(moe_labels), 3.6), dpi=110, squeeze=False)
        for ax, label in zip(axes[0], moe_labels):
            grid = [[(cell(lam, M, label) or {}).get("psnr") for M in ms] for lam in lambdas]
            vals = [[v if v is not None else float("nan") for v in r] for r in grid]
            im = ax.imshow(vals, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(ms)), [str(M) for M in ms])
            ax.set_yticks(range(len(lambdas)), [f"{x:g}" for x in lambdas])
            ax.set_xlabel("M (experts)")
            ax.set_ylabel("λ")
            ax.set_title(f"{display_name(label)} PSNR (dB)", fontsize=10)
            for yi, r in enumerate(grid):
                for xi, v in enumerate(r):
                    if v is not None:
                        ax.text(xi, yi, f"{v:.2f}", ha="center", va="center", color="white", fontsize=8)
            fig.colorbar(im, ax=ax, shrink=0.8)
        fig.tight_layout()
        path = out_dir / "psnr_lambda_M.png"
        fig.savefig(path)
        plt.close(fig)
        files["psnr_lambda_M"] = path

    points, seen = [], set()
    for j in jobs:
        for m in j["models"]:
            if m["role"] == "expert" or (m.get("key") and m["key"] in seen):
                continue  # the baseline and the ensemble do not depend on lambda: one point each
            seen.add(m.get("key"))
            lam = f" λ{j['meta']['lambda_aux']:g}" if m["role"] == "moe" else ""
            points.append({**m, "plot_label": f"{display_name(m['label'])} M{j['meta']['num_experts']}{lam}"})
    for name, key, xlabel in (("sweep_psnr_vs_gflops", "gflops_per_image", "GFLOPs per image"),
                              ("sweep_psnr_vs_time", "total_train_seconds", "training seconds (incl. pretraining)")):
        p = plot_pareto(points, key, xlabel, out_dir / f"{name}.png", "all jobs of the sweep")
        if p:
            files[name] = p

    ran = [s for j in jobs for s in (j.get("stages") or {}).values() if not s.get("cached")]
    reused = [s for j in jobs for s in (j.get("stages") or {}).values() if s.get("cached")]
    if ran or reused:
        saved = sum(float(s.get("seconds") or 0.0) for s in reused)
        lines += ["## Stage cache", "",
                  f"- stages run: {len(ran)} ({sum(float(s.get('seconds') or 0) for s in ran):.1f} s); "
                  f"reused from the cache: {len(reused)} (their original runs took {saved:.1f} s)", ""]
    best = []
    for j in jobs:
        ref = reference(j["models"])
        for r in marginal_costs(j["models"]):
            m = next(x for x in j["models"] if x["label"] == r["label"])
            # the verdict picks on validation (test is only reported); without validation views, on nothing
            val_gain = None if ref is None or m.get("val_psnr") is None or ref.get("val_psnr") is None else m["val_psnr"] - ref["val_psnr"]
            best.append((val_gain, j["meta"], r))
    chosen = [b for b in best if b[0] is not None]
    if chosen:
        g, meta, r = max(chosen, key=lambda t: t[0])
        sig = f", {r['significance']}" if r.get("significance") else ""
        verdict = ("no gain on validation anywhere in the sweep" if g <= 0 else
                   f"best validation gain {g:+.2f} dB; on the test views {r['gain_db']:+.2f} dB over {r['reference']}{sig}")
        lines += ["## Verdict (chosen on validation views)", "",
                  f"- {verdict}: {display_name(r['label'])} at M={meta['num_experts']}, λ={meta['lambda_aux']:g}", ""]
    elif best:
        lines += ["## Verdict", "", "- no validation views: no configuration is chosen (the test views are only reported)", ""]
    seeds = seed_groups(jobs)
    if seeds:
        lines += ["## Across seeds", ""] + seeds + [""]
    lines += ["## Figures", ""] + [f"![{k}]({v.name})" for k, v in files.items()]
    md = out_dir / "sweep_report.md"
    md.write_text("\n".join(lines) + "\n")
    js = out_dir / "sweep_report.json"
    js.write_text(json.dumps([{"meta": j["meta"], "models": j["models"], "run_id": j.get("run_id")} for j in jobs], indent=2, default=str))
    return {"sweep_report": md, "sweep_report_json": js, **files}


# ---- repeated pipelines (seeds) ------------------------------------------------------------------------------------------
def seeds_table(jobs: list[dict[str, Any]]) -> dict[str, Any]:
    """Across the pipelines of ``jobs`` (one per seed, same settings otherwise): every model's
    test PSNR mean and spread, and each mixture's gain over its job's best control (chosen on
    that job's validation views) -- the per-seed paired mean, and in how many seeds it was
    significant."""
    labels = []
    for j in jobs:
        for m in ordered(j["models"]):
            if m["label"] not in labels:
                labels.append(m["label"])
    models = {}
    for label in labels:
        recs = [next((m for m in j["models"] if m["label"] == label), None) for j in jobs]
        recs = [r for r in recs if r is not None]
        models[label] = {"role": recs[0]["role"], "psnr": stats.across_seeds([r["psnr"] for r in recs]),
                         "val_psnr": stats.across_seeds([r.get("val_psnr") for r in recs])}
    gains: dict[str, dict[str, Any]] = {}
    for j in jobs:
        for row in comparisons(j["models"]):
            d = row.get("vs_best_control")
            g = gains.setdefault(row["label"], {"means": [], "significant": 0, "losses": 0, "seeds": 0, "against": [], "ci": [],
                                                "match": []})
            g["seeds"] += 1
            g["against"].append(row.get("best_control"))
            g["match"].append(row.get("time_to_match"))
            if d and d.get("mean") is not None:
                g["means"].append(d["mean"])
                g["ci"].append([d.get("ci_low"), d.get("ci_high")])
                g["significant"] += int(bool(d.get("significant")) and d["mean"] > 0)
                g["losses"] += int(bool(d.get("significant")) and d["mean"] < 0)
    for g in gains.values():
        g["across"] = stats.across_seeds(g["means"])
    return {"seeds": [j["meta"].get("seed") for j in jobs], "models": models, "gains": gains}


def seeds_markdown(table: dict[str, Any]) -> str:
    n = len(table["seeds"])
    lines = [f"Seeds {', '.join(str(s) for s in table['seeds'])} ({n} pipelines): test PSNR mean ± std across seeds "
             f"(validation PSNR in brackets).", "", "| model | test PSNR | val PSNR | min | max |", "|---|---:|---:|---:|---:|"]
    for label, m in table["models"].items():
        p, v = m["psnr"], m["val_psnr"]
        lines.append(f"| {display_name(label)} | {_pm(p)} | {_pm(v)} | {_fmt(p['min'])} | {_fmt(p['max'])} |")
    if table["gains"]:
        lines += ["", "| mixture | gain over the best control, mean ± std across seeds | per seed [95% CI over views] | "
                      "seeds with a significant gain | single expert reached its val PSNR (CPU s, x the mixture's) |",
                  "|---|---:|---|---:|---|"]
        for label, g in table["gains"].items():
            per = "; ".join(f"{m:+.2f} [{c[0]:+.2f}, {c[1]:+.2f}] vs {display_name(a or '?')}" if c[0] is not None else f"{m:+.2f}"
                            for m, c, a in zip(g["means"], g["ci"], g["against"]))
            match = "; ".join(_match_words(t) for t in g.get("match") or [])
            lines.append(f"| {display_name(label)} | {_pm(g['across'], signed=True)} | {per} | {g['significant']}/{g['seeds']} | {match} |")
    return "\n".join(lines)


def _match_words(t: dict[str, Any] | None) -> str:
    if not t:
        return "n/a"
    if not t["matched"]:
        return f"never within {t['budget_cpu_seconds']:.0f} s"
    return f"{t['cpu_seconds']:.0f} s ({t['ratio']:.2f}x)" if t.get("ratio") is not None else f"{t['cpu_seconds']:.0f} s"


def _pm(s: dict[str, Any], signed: bool = False) -> str:
    if s.get("mean") is None:
        return "n/a"
    mean = f"{s['mean']:+.2f}" if signed else f"{s['mean']:.2f}"
    return mean if s.get("std") is None else f"{mean} ± {s['std']:.2f}"


def seed_groups(jobs: list[dict[str, Any]]) -> list[str]:
    """Markdown for every group of jobs that differ only in their seed (a multirun over ``seed``)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for j in jobs:
        meta = j["meta"]
        key = (meta.get("scene"), meta.get("family"), meta.get("num_experts"), meta.get("lambda_aux"), tuple(meta.get("top_k") or ()))
        groups.setdefault(key, []).append(j)
    out = []
    for key, group in groups.items():
        if len({j["meta"].get("seed") for j in group}) > 1:
            out += [f"### {key[0]} · {key[1]} · M={key[2]} · λ={key[3]:g}", "", seeds_markdown(seeds_table(group)), ""]
    return out


def write_seeds_report(jobs: list[dict[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    """``seeds_report.md`` / ``.json`` for the pipelines of one ``seeds=[...]`` run."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = seeds_table(jobs)
    md = out_dir / "seeds_report.md"
    md.write_text(f"# Across seeds: {_title(jobs[0]['meta'])}\n\n" + seeds_markdown(table) + "\n")
    js = out_dir / "seeds_report.json"
    js.write_text(json.dumps(table, indent=2, default=str))
    return {"seeds_report": md, "seeds_report_json": js}


def seeds_summary_text(table: dict[str, Any]) -> str:
    lines = [f"across seeds {table['seeds']}:"]
    for label, m in table["models"].items():
        lines.append(f"  {display_name(label):<10} test {_pm(m['psnr'])}  val {_pm(m['val_psnr'])}")
    for label, g in table["gains"].items():
        n, gain, loss = g["seeds"], g["significant"], g["losses"]
        words = ", ".join(w for w in (f"significant gain in {gain} of {n} seeds" if gain else "",
                                      f"significant loss in {loss} of {n} seeds" if loss else "",
                                      f"not significant in {n - gain - loss} of {n} seeds" if n - gain - loss else "") if w)
        lines.append(f"  {display_name(label)} over the best control: {_pm(g['across'], signed=True)} dB ({words})")
    return "\n".join(lines)
