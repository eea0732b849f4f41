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

from pipelines.results import collect_models, expert_shares, model_record  # noqa: F401  (re-exported for callers)

ROLE_ORDER = {"baseline": 0, "moe": 1, "ensemble": 2, "expert": 3}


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
    return {"ensemble": "Ens", "baseline": "baseline"}.get(label, label)


# ---- numbers ----------------------------------------------------------------------------------------------
def reference(models: list[dict[str, Any]]) -> dict[str, Any] | None:
    """What gains are measured against: the extended baseline, else the highest expert."""
    for m in models:
        if m["role"] == "baseline":
            return m
    experts = [m for m in models if m["role"] == "expert"]
    return ordered(experts)[-1] if experts else None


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
        row = {"label": m["label"], "reference": ref["label"], "gain_db": gain, "delta_train_seconds": d_time,
               "delta_gflops_per_image": d_flops, "delta_render_seconds_per_image": d_render}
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
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1 else (f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}")
    return str(v)


TABLE_ROWS = [
    ("PSNR ↑", "psnr", ""), ("SSIM ↑", "ssim", ""), ("LPIPS ↓", "lpips", ""),
    ("‖w‖₀ ↓", "nonzero_parameters", "params"), ("GFLOPs/img ↓", "gflops_per_image", ""),
    ("Time ↓ (own stage)", "train_seconds", "time"), ("Time incl. pretraining", "total_train_seconds", "time"),
    ("Render s/img", "render_seconds_per_image", ""),
    ("‖w‖₀ read by the test rays (pruned)", "nonzero_reachable", "params"),
    ("CPU s of the training stages", "total_cpu_seconds", "time"),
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
            out.append(f"{name}: {_fmt(r['gain_db'], 'db')} over the {r['reference']}, costing " + " and ".join(parts) + ".")
    return out


def best_expert_sentence(models: list[dict[str, Any]]) -> str | None:
    """The other fair reference: the best single-expert model of the run, whichever it is -- any
    pretrained expert on its own (fewer steps, but possibly a better resolution for the scene) or
    the extended baseline (the highest expert at the mixture's iteration budget)."""
    singles = [m for m in models if m["role"] in ("expert", "baseline") and m["psnr"] is not None]
    mixtures = [m for m in ordered(models) if m["role"] in ("moe", "ensemble") and m["psnr"] is not None]
    if not singles or not mixtures:
        return None
    best = max(singles, key=lambda m: m["psnr"])
    parts = [f"{display_name(m['label'])} {m['psnr'] - best['psnr']:+.2f} dB" for m in mixtures]
    return f"Against the best single expert ({best['label']}, {best['psnr']:.2f} dB): " + ", ".join(parts) + "."


# ---- plots ---------------------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_pareto(models: list[dict[str, Any]], cost_key: str, xlabel: str, path: Path, title: str) -> Path | None:
    pts = [(m.get(cost_key), m.get("psnr")) for m in models]
    if not any(c is not None and p is not None for c, p in pts):
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=110)
    colours = {"baseline": "black", "moe": "tab:blue", "ensemble": "tab:red", "expert": "tab:gray"}
    for m, (c, p) in zip(models, pts):
        if c is None or p is None:
            continue
        ax.scatter([c], [p], color=colours.get(m["role"], "tab:green"), s=40, zorder=3)
        ax.annotate(m.get("plot_label") or display_name(m["label"]), (c, p), textcoords="offset points", xytext=(4, 4), fontsize=8)
    front = pareto_front(pts)
    if len(front) > 1:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "--", color="tab:orange", label="Pareto front", zorder=2)
        ax.legend(loc="best", fontsize=8)
    ax.margins(x=0.12, y=0.12)  # room for the labels of the extreme points
    ax.set_xlabel(xlabel)
    ax.set_ylabel("test PSNR (dB)")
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
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    main = [m for m in models if m["role"] != "expert"]
    experts = [m for m in models if m["role"] == "expert"]
    costs = marginal_costs(models)
    files: dict[str, Path] = {}
    title = _title(meta)
    if plots:
        for name, key, label in (("psnr_vs_gflops", "gflops_per_image", "GFLOPs per image"),
                                 ("psnr_vs_time", "total_train_seconds", "training seconds (incl. pretraining)")):
            p = plot_pareto(ordered(models), key, label, out_dir / f"{name}.png", title)
            if p:
                files[name] = p
        p = plot_expert_share(models, out_dir / "expert_share.png")
        if p:
            files["expert_share"] = p

    budget = next((m["budget"] for m in models if m["role"] == "baseline" and m.get("budget")), None)
    moe_budget = next((m["budget"] for m in models if m["role"] in ("moe", "ensemble") and m.get("budget")), None)
    lines = [f"# Report: {title}", "", "## Comparison (shape of the paper's Table 1)", "", table_markdown(main) if main else "_no models_", ""]
    if experts:
        lines += ["Single experts (pretraining only):", "", table_markdown(experts), ""]
    lines += ["## What each dB costs", "", costs_markdown(costs), ""]
    lines += [f"- {s}" for s in cost_sentences(costs)]
    best = best_expert_sentence(models)
    if best:
        lines.append(f"- {best}")
    lines += ["", "## Iteration budget", ""]
    if budget:
        lines.append(f"- baseline: {budget.get('statement')}")
    if moe_budget:
        lines.append(f"- MoE / ensemble: {moe_budget.get('statement')}")
    lines += ["", "Times are training wall seconds as measured by the stages that produced each model "
                  "(a stage reused from the cache keeps the time it took when it ran).  On a shared machine wall "
                  "time depends on the other load; the CPU seconds of the stages (all threads, including data "
                  "loading) say what the work itself cost.", ""]
    lines += ["## Figures", ""] + [f"![{k}]({v.name})" for k, v in files.items()]
    md = out_dir / "report.md"
    md.write_text("\n".join(lines) + "\n")
    js = out_dir / "report.json"
    js.write_text(json.dumps({"meta": meta, "models": models, "costs": costs}, indent=2, default=str))
    return {"report": md, "report_json": js, **files}


def summary_text(models: list[dict[str, Any]], meta: dict[str, Any] | None = None) -> str:
    """A few lines for the terminal."""
    rows = ordered([m for m in models if m["role"] != "expert"]) or ordered(models)
    header = f"{'model':<10} {'PSNR':>7} {'SSIM':>6} {'LPIPS':>6} {'||w||0':>8} {'GFLOPs':>8} {'train s':>8} {'total s':>8}"
    lines = [header]
    for m in rows:
        lines.append(f"{display_name(m['label']):<10} {_fmt(m['psnr']):>7} {_fmt(m['ssim']):>6} {_fmt(m['lpips']):>6} "
                     f"{_fmt(m['nonzero_parameters'], 'params'):>8} {_fmt(m['gflops_per_image']):>8} "
                     f"{_fmt(m['train_seconds']):>8} {_fmt(m['total_train_seconds']):>8}")
    lines += cost_sentences(marginal_costs(models))
    best = best_expert_sentence(models)
    if best:
        lines.append(best)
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
        costs = marginal_costs(j["models"])
        for r in costs:
            best.append((r["gain_db"], j["meta"], r))
    if best:
        g, meta, r = max(best, key=lambda t: t[0])
        verdict = "no gain anywhere in the sweep" if g <= 0 else f"best gain {g:+.2f} dB"
        lines += ["## Verdict", "", f"- {verdict}: {display_name(r['label'])} at M={meta['num_experts']}, λ={meta['lambda_aux']:g}", ""]
    lines += ["## Figures", ""] + [f"![{k}]({v.name})" for k, v in files.items()]
    md = out_dir / "sweep_report.md"
    md.write_text("\n".join(lines) + "\n")
    js = out_dir / "sweep_report.json"
    js.write_text(json.dumps([{"meta": j["meta"], "models": j["models"], "run_id": j.get("run_id")} for j in jobs], indent=2, default=str))
    return {"sweep_report": md, "sweep_report_json": js, **files}
