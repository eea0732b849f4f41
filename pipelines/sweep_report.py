"""The report of many pipelines: a sweep over lambda x M (:func:`write_sweep_report`: PSNR
over the grid for each k, every model of every job on one Pareto plot, what the stage cache
saved, the verdict chosen on validation) and repeated pipelines over seeds
(:func:`write_seeds_report`, :func:`seeds_table`: mean and spread across seeds, and in how
many seeds each mixture's gain was significant)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipelines import stats
from pipelines.compare import comparisons, display_name, marginal_costs, ordered, reference
from pipelines.plots import _pyplot, plot_pareto
from pipelines.report import _fmt, _title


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
