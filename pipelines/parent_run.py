"""What the pipeline's MLflow parent run shows at first sight.

- params: only what tells pipelines apart (what differs between their models and what a sweep
  varies) -- not the ~100 keys of the flattened config, a third of them scene-simulator details
  and many null; the full config is the run's ``config.json`` artifact;
- headline metrics: a few well-named numbers (best mixture's PSNR, the baseline's, the gain in
  dB), so the runs table's default columns show the comparison;
- description (``mlflow.note.content``): the report's table and the links to its evaluations.
"""

from __future__ import annotations

from typing import Any

from pipelines.config import flatten

NOTE_TAG = "mlflow.note.content"  # what the UI shows (and edits) as the run's description

# keys a sweep varies and that make one pipeline's models differ from another's
PARAM_KEYS = ("scene.name", "scene.path", "expert.family", "expert.capacity_factors", "moe.num_experts", "moe.top_k",
              "moe.ensemble", "moe.lambda_aux", "train.pretrain.steps", "train.finetune.steps", "train.pretrain.batch_rays",
              "train.finetune.batch_rays", "data.resolution", "seed", "baseline")
PARAM_PREFIXES = ("moe.", "expert.kwargs.")  # every set (non-null) option of the mixture and of the expert


def parent_params(cfg: dict[str, Any]) -> dict[str, Any]:
    flat = flatten(cfg)
    keep = {k: flat[k] for k in PARAM_KEYS if k in flat and flat[k] is not None}
    keep.update({k: v for k, v in flat.items() if k.startswith(PARAM_PREFIXES) and v not in (None, {}, [])})
    return keep


def headline_metrics(models: list[dict[str, Any]]) -> dict[str, float]:
    """``psnr_best_mixture``, ``psnr_baseline``, ``psnr_gain_db`` (best mixture minus baseline),
    ``gflops_best_mixture``: the comparison in four columns."""
    mixtures = [m for m in models if m.get("role") in ("moe", "ensemble") and m.get("psnr") is not None]
    baseline = next((m for m in models if m.get("role") == "baseline" and m.get("psnr") is not None), None)
    out: dict[str, float] = {}
    if mixtures:
        best = max(mixtures, key=lambda m: m["psnr"])
        out["psnr_best_mixture"] = best["psnr"]
        if best.get("gflops_per_image") is not None:
            out["gflops_best_mixture"] = best["gflops_per_image"]
    if baseline is not None:
        out["psnr_baseline"] = baseline["psnr"]
    if mixtures and baseline is not None:
        out["psnr_gain_db"] = out["psnr_best_mixture"] - baseline["psnr"]
    return out


def description(report_markdown_table: str, links: list[str]) -> str:
    """The parent run's description: the report's table, then where to compare the models."""
    parts = ["## Comparison", "", report_markdown_table.strip(), ""]
    if links:
        parts += ["", *[f"- {line}" for line in links]]
    return "\n".join(parts) + "\n"


def finish_parent(tracker: Any, run_id: str, models: list[dict[str, Any]], outputs: dict[str, dict[str, Any]]) -> None:
    """On success: the headline metrics and the description with the report's table and the
    compare link of the evaluate runs (the per-model metrics are logged by the caller)."""
    from pipelines.links import compare_url, evaluate_image_keys, evaluate_run_ids, ui_base, write_comparison_view
    from pipelines.report import table_markdown

    tracker.log_metrics(run_id, headline_metrics(models))
    links = []
    base, ids = ui_base(tracker.tracking), evaluate_run_ids(outputs)
    if ids:  # the shared view now lists exactly the evaluations, the cached ones too
        name = tracker.client.get_run(run_id).info.run_name
        write_comparison_view(tracker, run_id, ids, name=f"{name} ({run_id[:8]})", image_keys=evaluate_image_keys(outputs))
    if base and ids:
        url = compare_url(base, tracker.experiment_id, ids)
        links.append(f"[compare the evaluations]({url})")
        tracker.set_tags(run_id, {"moenerf.compare_url": url})
    if models:
        tracker.set_tags(run_id, {NOTE_TAG: description(table_markdown(models), links)})
