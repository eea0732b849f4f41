"""The report's matplotlib figures: PSNR against a cost with its Pareto front, the share of
points per expert.  matplotlib is imported (Agg backend) only when a plot is drawn."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipelines.compare import display_name, ordered, pareto_front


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
        ax.annotate(f"{m.get('plot_label') or display_name(m['label'])} {p:.2f}", (c, p), textcoords="offset points",
                    xytext=(4, 4), fontsize=8)  # the value itself: differences of tenths of a dB are read, not guessed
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
