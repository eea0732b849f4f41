"""Pure readers of ``results.json`` (what ``moenerf.evaluate`` writes): the summary a stage
logs, each expert's share of the points, the records the report is built from.  Used by
the stages, the report and the command line; imports nothing of either (no import circle)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipelines import stats


def load_results(path: str | Path) -> dict[str, Any]:
    """A ``results.json`` as a dict; a missing or unreadable file names itself."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such results file") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable results file ({exc})") from None


def summarize_results(results: dict[str, Any]) -> dict[str, Any]:
    m = results["metrics"]
    out = {"psnr": m["psnr"]["mean"], "ssim": m["ssim"]["mean"], "lpips": m["lpips"]["mean"],
           "gflops_per_image": m["gflops_per_image"], "nonzero_parameters": m["nonzero_parameters"],
           "render_seconds_per_image": results["timings"]["render_seconds_per_image"]}
    val = (results.get("validation") or {}).get("psnr") or {}
    if val.get("mean") is not None:
        out["val_psnr"] = val["mean"]
    for name, share in expert_shares(results).items():
        out[f"share_{name}"] = share
    return out


def expert_shares(results: dict[str, Any]) -> dict[str, float]:
    """Share of the points each sub-model evaluated on the test views, as the field reported it
    (``metrics.point_shares``, from ``Field.extra_results``; a mixture lists every expert, an
    unrouted one with 0); empty for a single model."""
    shares = (results.get("metrics") or {}).get("point_shares") or {}
    return {str(k): float(v) for k, v in shares.items()}


def collect_models(models_cfg: list[dict[str, Any]], inputs: dict[str, dict[str, Any]], workdir: str | Path) -> list[dict[str, Any]]:
    """One record per evaluated model from the report stage's inputs (results.json + training)."""
    workdir = Path(workdir)
    out = []
    for m in models_cfg:
        ev = inputs[m["evaluate"]]
        path = Path(ev["files"]["results"])
        results = load_results(path if path.is_absolute() else workdir / path)
        own = inputs[m["train"][-1]].get("training") or {}
        total = sum(float((inputs[t].get("training") or {}).get("train_seconds") or 0.0) for t in m["train"])
        rec = model_record(m["label"], m["role"], results, own.get("train_seconds"), total, ev.get("run_id"))
        cpu = [inputs[t].get("cpu_seconds") for t in m["train"]]
        rec["total_cpu_seconds"] = sum(cpu) if all(c is not None for c in cpu) else None
        rec["key"] = ev.get("key")  # the evaluation's stage key: one model shared by several jobs of a sweep
        curve = inputs[m["train"][-1]].get("curve")
        if curve:  # the equal-time control's validation PSNR along its run
            rec["curve"] = curve
            rec["time_budget"] = inputs[m["train"][-1]].get("budget")
            # its training CPU is the curve's end (its stage's CPU also holds the validation renders)
            rec["total_cpu_seconds"] = curve[-1]["cpu_seconds"]
        out.append(rec)
    return out


def model_record(label: str, role: str, results: dict[str, Any], train_seconds: float | None, total_train_seconds: float | None,
                 run_id: str | None = None) -> dict[str, Any]:
    m = results["metrics"]
    test_views = [r.get("psnr") for r in results.get("per_image") or []]
    validation = results.get("validation") or {}
    val_views = [r.get("psnr") for r in validation.get("per_image") or []]
    return {
        "label": label, "role": role,
        "psnr": m["psnr"]["mean"], "ssim": m["ssim"]["mean"], "lpips": m["lpips"]["mean"],
        # per-view PSNR on the test views (reported) and the validation views (what selection reads)
        "psnr_ci": stats.mean_ci(test_views) if test_views else None,
        "test_psnr_per_view": test_views,
        "val_psnr": (validation.get("psnr") or {}).get("mean"),
        "val_psnr_per_view": val_views,
        "nonzero_parameters": m["nonzero_parameters"], "total_parameters": m.get("total_parameters"),
        # a mixture's ||w||_0 after pruning the grid entries no routed test point reads (issue 4);
        # single experts are not pruned, so this row is n/a for them
        "nonzero_reachable": m.get("nonzero_parameters_reachable"),
        "gflops_per_image": m["gflops_per_image"],
        "train_seconds": train_seconds, "total_train_seconds": total_train_seconds,
        "render_seconds_per_image": (results.get("timings") or {}).get("render_seconds_per_image"),
        "expert_share": expert_shares(results),
        # the FLOP split by part (results.json cost.flops_share_by_part): the gate's share, and
        # the points per ray the field evaluated, say where a mixture's GFLOPs go
        "gate_flops_share": ((results.get("cost") or {}).get("flops_share_by_part") or {}).get("gate"),
        "samples_per_ray": m.get("samples_per_ray"),
        "budget": results.get("budget"), "run_id": run_id,
    }
