"""The claims report: for each claim (:mod:`pipelines.claims`) a table of our figures beside the
paper's and a verdict in words -- "holds", "holds at this scale with caveat: ...", "does not
hold" or "not significant" -- with what it rests on; the PSNR-vs-GFLOPs plot of the paper's
Fig. 3 per scene.  Pure functions of the jobs' model records (:mod:`pipelines.results`) but for
the files :func:`write_claims_report` writes.

Every difference is paired over the same test views (:func:`pipelines.stats.paired_difference`,
95% t interval); anything chosen (the best control, the best gate resolution, lambda) is chosen
on validation views.  A difference whose interval includes 0 is "not significant", whatever its sign.
"""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path
from typing import Any

from pipelines import stats
from pipelines.compare import best_single, display_name, paired_gain

HOLDS, NOT_SIGNIFICANT, DOES_NOT_HOLD = "holds", "not significant", "does not hold"
CAVEAT = "holds at this scale with caveat"
COST_RATIO_HALF = 0.6  # C2: "about half" the ensemble's GFLOPs (the paper's ratio: 0.43)
# C2, C6, C8 ask whether one setting is as good as another ("reaches", "suffices", "matters"): a loss
# counts there when it is significant *and* at least this large -- a significant -0.004 dB is no loss
# a reader would act on.  (C1, C4, C5, C7 ask for a gain or a loss as such: significance alone.)
MIN_EFFECT_DB = 0.1

TITLES = {
    "C1": "Top-2 beats the baseline for every expert family",
    "C2": "Top-2 reaches the ensemble's quality at about half its GFLOPs",
    "C3": "resolution-weighted routing favours low-resolution experts; the MoE's pruned ||w||_0 stays below the baseline's",
    "C4": "the naive ways to more quality cost more per dB than the MoE",
    "C5": "diminishing returns beyond k=2",
    "C6": "a low-resolution gate suffices; the grid gate beats a linear and a Switch-NeRF gate",
    "C7": "without pretraining, the MoE trained end to end is worse than the baseline",
    "C8": "lambda matters, and one value works across scenes",
}
PAPER = {
    "C1": "Table 1 (Synthetic-NeRF): Top-2 over the baseline +0.7 dB (DVGO), +1.1 dB (TensoRF), +0.5 dB (NGP)",
    "C2": "Table 1 (DVGO, M=5): Top-2 33.74 dB at 940 GFLOPs, Ens 33.79 dB at 2206 (gap -0.05 dB, 0.43x the GFLOPs)",
    "C3": "Table 1 ||w||_0: the MoE's non-zero parameters below the baseline's; Sec. 3.4: Eq. 11-12 send more points to low-resolution experts than Eq. 10",
    "C4": "Fig. 1: higher resolution, a bigger MLP or a smaller step buy less quality per unit of cost than the MoE",
    "C5": "Fig. 6: the gain from k=1 to k=2 is the largest; beyond k=2 the PSNR flattens",
    "C6": "Table 2: gate 128^3 36.80 dB, 256^3 36.77; linear gate 36.25, Switch-NeRF gate 36.44",
    "C7": "Sec. 5: training the MoE end to end from scratch is worse than the baseline",
    "C8": "Sec. 5: the results depend on lambda; one value serves every scene",
}
FAMILY_PAPER_GAIN = {"dense": 0.7, "tensorf": 1.1, "hash": 0.5}


# ---- small helpers -----------------------------------------------------------------------------------------
def model(rec: dict[str, Any], label: str) -> dict[str, Any] | None:
    return next((m for m in rec["models"] if m["label"] == label), None)


def paired(a: dict[str, Any] | None, b: dict[str, Any] | None) -> dict[str, Any] | None:
    """``a - b`` per test view (None when either is missing or they differ in views)."""
    return None if a is None or b is None else paired_gain(a, b)


def words(d: dict[str, Any] | None) -> str:
    return "n/a" if not d or d.get("mean") is None else stats.verdict(d)


def fmt_diff(d: dict[str, Any] | None) -> str:
    if not d or d.get("mean") is None:
        return "n/a"
    if d.get("ci_low") is None:
        return f"{d['mean']:+.2f} (no CI)"
    return f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"


def num(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def gain_kind(d: dict[str, Any] | None) -> str:
    """"gain" / "loss" (significant) or "ns"."""
    if not d or d.get("mean") is None or not stats.significant(d):
        return "ns"
    return "gain" if d["mean"] > 0 else "loss"


def real_loss(d: dict[str, Any] | None) -> bool:
    """A significant loss of at least :data:`MIN_EFFECT_DB`."""
    return gain_kind(d) == "loss" and d["mean"] <= -MIN_EFFECT_DB


def count_verdict(diffs: list[dict[str, Any] | None], what: str) -> tuple[str, str]:
    """The verdict of a claim that a difference is a gain in every case of ``diffs``."""
    kinds = [gain_kind(d) for d in diffs]
    n, g, lo = len(kinds), kinds.count("gain"), kinds.count("loss")
    because = f"a significant gain in {g} of {n} {what}, a significant loss in {lo}, not significant in {n - g - lo}"
    if n and g == n:
        return HOLDS, because
    if g:
        return f"{CAVEAT}: {because}", because
    if lo:
        return DOES_NOT_HOLD, because
    return NOT_SIGNIFICANT, because


def _table(claim: str, columns: list[str], rows: list[list[str]], data: list[dict[str, Any]], verdict: str,
           because: str) -> dict[str, Any]:
    return {"id": claim, "title": TITLES[claim], "paper": PAPER[claim], "columns": columns, "rows": rows, "data": data,
            "verdict": verdict, "because": because}


# ---- the claims --------------------------------------------------------------------------------------------
def analyse(claim: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    """The table and verdict of ``claim`` from its jobs' records (:func:`pipelines.claims.job_record`)."""
    return {"C1": _c1, "C2": _c2, "C3": _c3, "C4": _c4, "C5": _c5, "C6": _c6, "C7": _c7, "C8": _c8}[claim](records)


def _c1(records):
    rows, data, diffs = [], [], []
    for rec in records:
        top2, base = model(rec, "top2"), model(rec, "baseline")
        d = paired(top2, base)
        # the paper measures against the highest expert; where that expert is undertrained (short
        # schedules) a lower one is better, so the gain over the best single model is shown beside it
        ctl = best_single(rec["models"])
        d_ctl = paired(top2, ctl)
        fam = rec["axes"]["family"]
        diffs.append(d)
        rows.append([fam, rec["axes"]["scene"], num((base or {}).get("psnr")), num((top2 or {}).get("psnr")), fmt_diff(d), words(d),
                     f"{FAMILY_PAPER_GAIN.get(fam, 0):+.1f}", f"{display_name(ctl['label']) if ctl else 'n/a'}: {fmt_diff(d_ctl)}"])
        data.append({"family": fam, "scene": rec["axes"]["scene"], "baseline_psnr": (base or {}).get("psnr"),
                     "top2_psnr": (top2 or {}).get("psnr"), "gain": d, "best_single": ctl["label"] if ctl else None,
                     "gain_vs_best_single": d_ctl})
    verdict, because = count_verdict(diffs, "family x scene pairs (Top-2 - baseline, test views)")
    return _table("C1", ["family", "scene", "baseline PSNR", "Top-2 PSNR", "Top-2 - baseline [95% CI]", "", "paper",
                         "vs the best single model (experts and controls, chosen on val)"], rows, data, verdict, because)


def _c2(records):
    rows, data, quality, cheap = [], [], [], []
    for rec in records:
        top2, ens = model(rec, "top2"), model(rec, "ensemble")
        d = paired(top2, ens)
        ratio = (top2["gflops_per_image"] / ens["gflops_per_image"]) if top2 and ens and ens.get("gflops_per_image") else None
        q = d is not None and not real_loss(d)
        c = ratio is not None and ratio <= COST_RATIO_HALF
        quality.append(q)
        cheap.append(c)
        rows.append([f"M={rec['axes']['M']}", num((top2 or {}).get("psnr")), num((ens or {}).get("psnr")), fmt_diff(d), words(d),
                     num((top2 or {}).get("gflops_per_image"), 3), num((ens or {}).get("gflops_per_image"), 3), num(ratio)])
        data.append({"M": rec["axes"]["M"], "top2_psnr": (top2 or {}).get("psnr"), "ensemble_psnr": (ens or {}).get("psnr"),
                     "gap": d, "gflops_ratio": ratio, "quality_reached": q, "about_half": c})
    n = len(records)
    because = (f"Top-2 not below the ensemble (a significant loss of {MIN_EFFECT_DB} dB or more) in {sum(quality)} of {n} M; "
               f"at <= {COST_RATIO_HALF}x its GFLOPs in {sum(cheap)} of {n}")
    if n and all(quality) and all(cheap):
        verdict = HOLDS
    elif not any(quality):
        verdict = DOES_NOT_HOLD
    else:
        verdict = f"{CAVEAT}: {because}"
    return _table("C2", ["M", "Top-2 PSNR", "Ens PSNR", "Top-2 - Ens [95% CI]", "", "Top-2 GFLOPs/img", "Ens GFLOPs/img",
                         "Top-2 / Ens GFLOPs (paper 0.43)"], rows, data, verdict, because)


def _share_text(share: dict[str, float]) -> str:
    names = sorted(share, key=lambda s: int(s[6:]) if s[6:].isdigit() else 0)
    return " / ".join(f"{100 * share[n]:.0f}%" for n in names) if names else "n/a"


def _low_share(share: dict[str, float]) -> float | None:
    """The share of every expert but the highest-resolution one."""
    if not share:
        return None
    names = sorted(share, key=lambda s: int(s[6:]) if s[6:].isdigit() else 0)
    total = sum(share.values())
    return sum(share[n] for n in names[:-1]) / total if total > 0 else None


def _c3(records):
    rows, data = [], []
    by = {rec["axes"]["weights"]: rec for rec in records}
    for rec in records:
        top2, base = model(rec, "top2"), model(rec, "baseline")
        share = (top2 or {}).get("expert_share") or {}
        w_moe = (top2 or {}).get("nonzero_reachable") or (top2 or {}).get("nonzero_parameters")
        w_base = (base or {}).get("nonzero_reachable") or (base or {}).get("nonzero_parameters")
        rows.append([rec["label"], _share_text(share), num(_low_share(share)), f"{w_moe / 1e6:.3f}M" if w_moe else "n/a",
                     f"{w_base / 1e6:.3f}M" if w_base else "n/a", num(w_moe / w_base if w_moe and w_base else None)])
        data.append({"weights": rec["axes"]["weights"], "share": share, "low_share": _low_share(share),
                     "nonzero_moe": w_moe, "nonzero_baseline": w_base})
    paper_low = _low_share((model(by["paper"], "top2") or {}).get("expert_share") or {}) if "paper" in by else None
    uni_low = _low_share((model(by["uniform"], "top2") or {}).get("expert_share") or {}) if "uniform" in by else None
    row = next((d for d in data if d["weights"] == "paper"), {})
    routing = paper_low is not None and uni_low is not None and paper_low > 0.5 and paper_low > uni_low
    smaller = bool(row.get("nonzero_moe") and row.get("nonzero_baseline") and row["nonzero_moe"] < row["nonzero_baseline"])
    because = (f"with Eq. 11-12 the experts below the highest take {num(paper_low)} of the points "
               f"(Eq. 10: {num(uni_low)}); the Top-2 mixture's pruned ||w||_0 is "
               f"{num(row['nonzero_moe'] / row['nonzero_baseline'] if row.get('nonzero_moe') and row.get('nonzero_baseline') else None)}x the baseline's")
    verdict = HOLDS if routing and smaller else DOES_NOT_HOLD if not (routing or smaller) else (
        f"{CAVEAT}: {'routing favours low resolution' if routing else 'routing does not favour low resolution'}, "
        f"{'pruned ||w||_0 below' if smaller else 'pruned ||w||_0 above'} the baseline's")
    return _table("C3", ["aux-loss weights", "points per expert (low -> high res)", "share below the highest",
                         "Top-2 ||w||_0 (pruned)", "baseline ||w||_0 (pruned)", "ratio"], rows, data, verdict, because)


def _per_db(delta: float | None, gain: dict[str, Any] | None) -> float | None:
    """Cost per dB gained; inf when there is no significant gain."""
    if delta is None or gain is None or gain_kind(gain) != "gain":
        return math.inf
    return max(0.0, delta) / gain["mean"]


def _c4(records):
    by = {rec["axes"]["variant"]: rec for rec in records}
    ref = model(by.get("single expert", {"models": []}), "baseline")
    top2 = model(by.get("mixture", {"models": []}), "top2")
    rows, data, entries = [], [], []
    for name, m in [("Top-2 mixture", top2)] + [(v, model(by[v], "baseline")) for v in by if v not in ("mixture", "single expert")]:
        d = paired(m, ref)
        dflops = (m["gflops_per_image"] - ref["gflops_per_image"]) if m and ref else None
        # CPU seconds of every training stage behind the model (the mixture's: all pretrainings + its
        # finetune), not wall seconds: the same on a busy machine, as the equal-time control compares
        dtime = (m["total_cpu_seconds"] - ref["total_cpu_seconds"]) if m and ref and m.get("total_cpu_seconds") is not None \
            and ref.get("total_cpu_seconds") is not None else None
        f_db, t_db = _per_db(dflops, d), _per_db(dtime, d)
        entries.append((name, f_db, t_db, d))
        rows.append([name, num((m or {}).get("psnr")), fmt_diff(d), words(d), num(dflops, 3), num(dtime, 0),
                     "no gain" if math.isinf(f_db) else num(f_db, 3), "no gain" if math.isinf(t_db) else num(t_db, 0)])
        data.append({"variant": name, "psnr": (m or {}).get("psnr"), "gain": d, "delta_gflops": dflops,
                     "delta_train_cpu_seconds": dtime, "gflops_per_db": None if math.isinf(f_db) else f_db,
                     "train_cpu_seconds_per_db": None if math.isinf(t_db) else t_db})
    rows.insert(0, ["single expert (reference: the baseline's expert, trained like it)", num((ref or {}).get("psnr")), "", "",
                    num((ref or {}).get("gflops_per_image"), 3) + " GFLOPs/img", num((ref or {}).get("total_cpu_seconds"), 0) + " CPU s",
                    "", ""])
    moe = entries[0]
    naive = entries[1:]
    if math.isinf(moe[1]):
        verdict, because = DOES_NOT_HOLD, f"Top-2 gains no significant dB over the single expert ({fmt_diff(moe[3])})"
    else:
        cheaper = [(n, f > moe[1], t > moe[2]) for n, f, t, _ in naive]
        both = [n for n, cf, ct in cheaper if cf and ct]
        because = (f"Top-2 costs {moe[1]:.3f} GFLOPs/img and {moe[2]:.0f} training CPU s per dB; it is cheaper per dB on both "
                   f"than {len(both)} of {len(naive)} naive upgrades ({', '.join(both) or 'none'})")
        verdict = HOLDS if len(both) == len(naive) else f"{CAVEAT}: {because}" if both else DOES_NOT_HOLD
    return _table("C4", ["model", "PSNR", "gain over the single expert [95% CI]", "", "+GFLOPs/img", "+training CPU s",
                         "GFLOPs/img per dB", "training CPU s per dB"], rows, data, verdict, because)


def _c5(records):
    rec = records[0]
    M = int(rec["axes"]["M"])
    rows, data, incs = [], [], []
    prev = None
    for k in range(1, M + 1):
        m = model(rec, f"top{k}")
        d = paired(m, prev) if prev is not None else None
        if prev is not None:
            incs.append(d)
        rows.append([f"k={k}", num((m or {}).get("psnr")), fmt_diff(d) if prev is not None else "", words(d) if prev is not None else "",
                     num((m or {}).get("gflops_per_image"), 3)])
        data.append({"k": k, "psnr": (m or {}).get("psnr"), "increment": d, "gflops_per_image": (m or {}).get("gflops_per_image")})
        prev = m
    ens = model(rec, "ensemble")
    if ens is not None:
        rows.append(["Ens", num(ens.get("psnr")), "", "", num(ens.get("gflops_per_image"), 3)])
    first = incs[0] if incs else None
    later = incs[1:]
    if not first or first.get("mean") is None:
        verdict, because = NOT_SIGNIFICANT, "no k=1 -> 2 increment to compare"
    else:
        smaller = all(d is not None and d["mean"] < first["mean"] for d in later)
        sig_later = [k + 3 for k, d in enumerate(later) if gain_kind(d) == "gain"]
        because = (f"k=1 -> 2 adds {fmt_diff(first)} dB; later increments "
                   f"{', '.join(fmt_diff(d) for d in later) or 'none'}")
        if first["mean"] > 0 and smaller and not sig_later:
            verdict = HOLDS
        elif first["mean"] > 0 and smaller:
            verdict = f"{CAVEAT}: later increments are smaller but significant at k={', '.join(map(str, sig_later))}"
        else:
            verdict = DOES_NOT_HOLD
    return _table("C5", ["k (M=%d)" % M, "PSNR", "increment over k-1 [95% CI]", "", "GFLOPs/img"], rows, data, verdict, because)


def _c6(records):
    default = next(r for r in records if r["axes"].get("resolution") == "default")
    ref = model(default, "top2")
    rows, data = [], []
    for rec in records:
        m = model(rec, "top2")
        d = paired(m, ref) if rec is not default else None
        rows.append([rec["label"], num((m or {}).get("val_psnr")), num((m or {}).get("psnr")),
                     fmt_diff(d) if d else "(reference)", words(d) if d else ""])
        data.append({"label": rec["label"], "axes": rec["axes"], "val_psnr": (m or {}).get("val_psnr"), "psnr": (m or {}).get("psnr"),
                     "vs_default": d})
    grids = [r for r in records if r["axes"]["kind"] == "grid"]
    sized = [r for r in grids if isinstance(r["axes"]["resolution"], int)]
    best = max(grids, key=lambda r: (model(r, "top2") or {}).get("val_psnr") or -math.inf)
    parts, ok = [], []
    if sized:
        lowest = min(sized, key=lambda r: r["axes"]["resolution"])
        d_low = paired(model(lowest, "top2"), model(best, "top2")) if lowest is not best else None
        low_ok = d_low is None or not real_loss(d_low)
        ok.append(low_ok)
        parts.append(f"the lowest gate ({lowest['label']}) against the best on validation ({best['label']}): "
                     f"{fmt_diff(d_low) if d_low else 'it is the best'}")
    for rec in records:
        if rec["axes"]["kind"] != "grid":
            d = paired(ref, model(rec, "top2"))
            ok.append(gain_kind(d) == "gain")
            parts.append(f"grid gate - {rec['label']}: {fmt_diff(d)} ({words(d)})")
    because = "; ".join(parts)
    verdict = HOLDS if ok and all(ok) else DOES_NOT_HOLD if not any(ok) else f"{CAVEAT}: {because}"
    return _table("C6", ["gate (Top-2)", "val PSNR", "test PSNR", "vs the default gate [95% CI]", ""], rows, data, verdict, because)


def _c7(records):
    by = {bool(r["axes"]["scratch"]): r for r in records}
    pre, scr = by.get(False), by.get(True)
    base, top2 = (model(pre, "baseline"), model(pre, "top2")) if pre else (None, None)
    s2 = model(scr, "top2") if scr else None
    d_base, d_pre = paired(s2, base), paired(s2, top2)
    rows = [["baseline (pretrained, extended)", num((base or {}).get("psnr")), "", ""],
            ["Top-2, pretrained experts", num((top2 or {}).get("psnr")), "", ""],
            ["Top-2, experts from scratch (same total steps)", num((s2 or {}).get("psnr")),
             f"vs baseline {fmt_diff(d_base)} ({words(d_base)})", f"vs pretrained Top-2 {fmt_diff(d_pre)} ({words(d_pre)})"]]
    kind = gain_kind(d_base)
    verdict = {"loss": HOLDS, "gain": DOES_NOT_HOLD}.get(kind, NOT_SIGNIFICANT)
    because = f"Top-2 from scratch - the baseline: {fmt_diff(d_base)} dB over the test views"
    return _table("C7", ["model", "PSNR", "", ""], rows,
                  [{"baseline_psnr": (base or {}).get("psnr"), "pretrained_top2_psnr": (top2 or {}).get("psnr"),
                    "scratch_top2_psnr": (s2 or {}).get("psnr"), "scratch_vs_baseline": d_base, "scratch_vs_pretrained": d_pre}],
                  verdict, because)


def _c8(records):
    scenes: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        scenes.setdefault(rec["axes"]["scene"], []).append(rec)
    rows, data = [], []
    lambdas = sorted({r["axes"]["lambda"] for r in records})
    works = {lam: True for lam in lambdas}
    matters = []
    for scene, recs in scenes.items():
        chosen = max(recs, key=lambda r: (model(r, "top2") or {}).get("val_psnr") or -math.inf)
        for rec in recs:
            m = model(rec, "top2")
            d = paired(m, model(chosen, "top2")) if rec is not chosen else None
            if real_loss(d):
                works[rec["axes"]["lambda"]] = False
                matters.append(f"{scene} lambda={rec['axes']['lambda']:g}")
            rows.append([scene, f"{rec['axes']['lambda']:g}" + (" (chosen on val)" if rec is chosen else ""),
                         num((m or {}).get("val_psnr")), num((m or {}).get("psnr")), fmt_diff(d) if d else "", words(d) if d else ""])
            data.append({"scene": scene, "lambda": rec["axes"]["lambda"], "val_psnr": (m or {}).get("val_psnr"),
                         "psnr": (m or {}).get("psnr"), "chosen": rec is chosen, "vs_chosen": d})
    good = [f"{lam:g}" for lam in lambdas if works[lam]]
    because = (f"significantly below the lambda chosen on validation (by {MIN_EFFECT_DB} dB or more): {', '.join(matters) or 'none'}; "
               f"lambda values never significantly below it on any scene: {', '.join(good) or 'none'}")
    if matters and good:
        verdict = HOLDS
    elif good:
        verdict = f"{CAVEAT}: lambda makes no significant difference here ({because})"
    else:
        verdict = DOES_NOT_HOLD
    return _table("C8", ["scene", "lambda", "val PSNR", "test PSNR", "vs the chosen lambda [95% CI]", ""], rows, data, verdict, because)


# ---- files -------------------------------------------------------------------------------------------------
def table_markdown(t: dict[str, Any]) -> str:
    lines = ["| " + " | ".join(c or " " for c in t["columns"]) + " |", "|" + "---|" * len(t["columns"])]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in t["rows"]]
    return "\n".join(lines)


def claims_markdown(tables: list[dict[str, Any]], size: dict[str, Any], *, seconds: float | None = None,
                    overrides: list[str] = (), plots: dict[str, str] | None = None, pending: list[str] = ()) -> str:
    import os

    cmd = " ".join(["python -m pipelines.claims", f"size={size['name']}", *overrides])
    ids = [t["id"] for t in tables] + list(pending)
    if len(ids) < 8:
        cmd += " claims=" + ",".join(ids)
    out = ["# The paper's claims, re-measured", "",
           f"`{cmd}` on {platform.machine()} with {os.cpu_count()} cores"
           + (f", {seconds / 60:.1f} min" if seconds is not None else "") + ".",
           "Differences are paired over the test views (mean [95% CI]); whatever is chosen is chosen on validation views.", "",
           "| claim | verdict |", "|---|---|"]
    out += [f"| {t['id']}: {t['title']} | {t['verdict']} |" for t in tables]
    out += [f"| {c}: {TITLES[c]} | not run yet (the run is still going or stopped before it) |" for c in pending]
    for t in tables:
        out += ["", f"## {t['id']}: {t['title']}", "", f"Paper: {t['paper']}.", "", table_markdown(t), "",
                f"**Verdict: {t['verdict']}.**" + ("" if t["because"] in t["verdict"] else f" Rests on: {t['because']}.")]
    if plots:
        out += ["", "## PSNR against GFLOPs per image (the paper's Fig. 3), C1's models", ""]
        out += [f"![{name}]({path})" for name, path in plots.items()]
    return "\n".join(out) + "\n"


def plot_fig3(records: list[dict[str, Any]], scene: str, path: Path) -> Path | None:
    """Every model of C1's jobs on ``scene``: test PSNR against GFLOPs per image, a colour per family."""
    pts = [(rec["axes"]["family"], m) for rec in records if rec["axes"].get("scene") == scene for m in rec["models"]
           if m.get("gflops_per_image") is not None and m.get("psnr") is not None]
    if not pts:
        return None
    from pipelines.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=110)
    colours = {"dense": "tab:blue", "tensorf": "tab:green", "hash": "tab:red"}
    markers = {"expert": "o", "baseline": "s", "control": "D", "moe": "*", "ensemble": "P"}
    for fam, m in pts:
        ax.scatter([m["gflops_per_image"]], [m["psnr"]], color=colours.get(fam, "tab:gray"), marker=markers.get(m["role"], "o"),
                   s=70 if m["role"] == "moe" else 35, zorder=3)
        if m["role"] != "expert":
            ax.annotate(f"{fam} {display_name(m['label'])}", (m["gflops_per_image"], m["psnr"]), textcoords="offset points",
                        xytext=(4, 3), fontsize=7)
    for fam, c in colours.items():
        if any(f == fam for f, _ in pts):
            ax.scatter([], [], color=c, label=fam)
    ax.legend(loc="best", fontsize=8, title="o expert  s baseline  D restart  * Top-2", title_fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("GFLOPs per image (log)")
    ax.set_ylabel("test PSNR (dB)")
    ax.set_title(f"{scene}: PSNR vs GFLOPs/image", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_claims_report(tables: list[dict[str, Any]], records: dict[str, list[dict[str, Any]]], size: dict[str, Any],
                        out_dir: Path, *, seconds: float | None = None, overrides: list[str] = (),
                        pending: list[str] = ()) -> dict[str, Path]:
    """Write claims_report.md, claims.json and the Fig. 3 plots into ``out_dir`` (``pending``: the
    claims still to run, listed as such)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    plots: dict[str, str] = {}
    for scene in size.get("scenes", []):
        p = plot_fig3(records.get("C1", []), scene, out_dir / f"fig3_{scene}.png")
        if p is not None:
            files[f"fig3_{scene}"] = p
            plots[scene] = p.name
    md = out_dir / "claims_report.md"
    md.write_text(claims_markdown(tables, size, seconds=seconds, overrides=overrides, plots=plots, pending=pending))
    js = out_dir / "claims.json"
    js.write_text(json.dumps({"size": size, "seconds": seconds, "overrides": list(overrides), "claims": tables, "pending": list(pending),
                              "jobs": records}, indent=1, default=str))  # with every model record: the tables can be recomputed
    files["report"] = md
    files["json"] = js
    return files
