"""The evaluation stages: each model on the test views (and its validation PSNR, what selection
reads), and the report of one pipeline.

Each registers itself with :func:`pipelines.stages.register_stage`; :mod:`pipelines.stages`
imports this module so the registry holds them.  torch is imported inside the functions.
"""

from __future__ import annotations

import json
from typing import Any

from pipelines.results import summarize_results
from pipelines.stages import COMPARISON_PROTOCOL, StageContext, _prepare, _scene, _write_json, register_stage
from pipelines.tracking import Tracker


def validation_metrics(field, scene, eval_cfg: dict[str, Any], occupancy=None) -> dict[str, Any] | None:
    """PSNR of every validation view (what model selection reads), rendered as the evaluation
    renders (same step, skip threshold and empty-space grid).  None when the scene has no
    validation views.  Cheaper than the test evaluation: no LPIPS, FLOP meter or renders."""
    import torch

    from moenerf.evaluate import EvalConfig, build_eval_occupancy
    from moenerf.metrics import psnr
    from moenerf.occupancy import OccupancyGrid
    from moenerf.render import render_image
    from moenerf.train import render_settings_for

    if "val" not in scene.splits or scene.split("val").num_images == 0:
        return None
    cfg = EvalConfig(**{k: v for k, v in eval_cfg.items() if k != "split"})
    split = scene.split("val")
    field.eval()
    # render_settings_for lets the field adopt them (Field.adopt_render_settings: a mixture sets its filter's step)
    settings = render_settings_for(field, scene, cfg.step_ratio, cfg.skip_threshold)
    if isinstance(occupancy, dict):
        occupancy = OccupancyGrid.from_state_dict(occupancy)
    if occupancy is None:
        occupancy = build_eval_occupancy(field, settings, cfg.occupancy_resolution)
    origins, dirs = split.rays()
    rows = []
    H, W = split.height, split.width
    with torch.no_grad():
        for i in range(split.num_images):
            out = render_image(field, origins[i].to(field.aabb.device), dirs[i].to(field.aabb.device), settings, occupancy, cfg.chunk)
            pred = out["rgb"].reshape(H, W, 3).clamp(0, 1).float().cpu().numpy()
            rows.append({"name": split.names[i], "psnr": psnr(pred, split.images[i].numpy())})
    vals = [r["psnr"] for r in rows]
    mean = sum(vals) / len(vals)
    return {"split": "val", "num_images": len(rows), "psnr": {"mean": mean}, "per_image": rows}


@register_stage("evaluate")
def evaluate_stage(ctx: StageContext) -> dict[str, Any]:
    from moenerf.evaluate import EvalConfig, evaluate_field
    from moenerf.fields.checkpoint import load_checkpoint

    _prepare(ctx)
    cfg = ctx.config
    scene = _scene(ctx)
    (model_dep,) = [d for d in ctx.spec.deps if ctx.inputs[d].get("kind") != "scene"]
    field, saved = load_checkpoint(ctx.file(model_dep, "checkpoint"))
    eval_cfg = EvalConfig(**cfg["eval"])
    training = ctx.inputs[model_dep].get("training")
    extra = {"model": cfg["model"], "budget": cfg["budget"], "training": training,
             "stage": {"name": ctx.spec.name, "key": ctx.spec.key, "model_stage": model_dep, "model_key": ctx.inputs[model_dep]["key"]}}
    evaluate_field(field, scene, eval_cfg, ctx.stage_dir, extra=extra, occupancy=saved.get("occupancy"))
    results = json.loads((ctx.stage_dir / "results.json").read_text())  # as written (plain JSON types)
    # the validation views (what selection reads) go into the same file; rendering is deterministic,
    # so their order after the test views changes nothing
    results["validation"] = validation_metrics(field, scene, cfg["eval"], saved.get("occupancy"))
    results["protocol"]["comparison"] = COMPARISON_PROTOCOL
    _write_json(ctx.stage_dir / "results.json", results)
    summary = summarize_results(results)
    ctx.log_summary({k: v for k, v in summary.items() if v is not None})
    ctx.log_artifact(ctx.stage_dir / "results.json")
    image_keys: list[str] = []
    if (ctx.stage_dir / "renders").is_dir():
        ctx.log_artifact(ctx.stage_dir / "renders", "renders")
        if ctx.tracking and ctx.run_id:  # truth | prediction | error tiles and gate legends in MLflow's image grid
            from pipelines.images import log_evaluation_images

            image_keys = log_evaluation_images(Tracker(ctx.tracking).client, ctx.run_id, scene.split(eval_cfg.split),
                                               ctx.stage_dir / "renders", field)
    # image_keys: what the pipeline's comparison view lays out (pipelines.links.comparison_state)
    return {"files": {"results": ctx.stage_dir / "results.json", "renders": ctx.stage_dir / "renders"},
            "model": cfg["model"], "metrics": summary, "image_keys": image_keys}


@register_stage("report")
def report_stage(ctx: StageContext) -> dict[str, Any]:
    from pipelines.report import collect_models, write_report

    models = collect_models(ctx.config["models"], ctx.inputs, ctx.workdir)
    files = write_report(models, ctx.config["meta"], ctx.stage_dir)
    for path in files.values():
        ctx.log_artifact(path, "report")
    return {"files": files, "models": models}
