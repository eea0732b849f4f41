"""The training stages: the scene, each expert's pretraining, the mixtures' finetunes and the
controls (the same-iterations baseline, the restart, the equal-time single expert).

Each registers itself with :func:`pipelines.stages.register_stage`; :mod:`pipelines.stages`
imports this module so the registry holds them.  torch is imported inside the functions.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from typing import Any

from pipelines.eval_stages import validation_metrics
from pipelines.stages import (
    StageContext,
    _prepare,
    _save_field,
    _scene,
    _train,
    _train_and_save,
    _train_config,
    _write_json,
    register_stage,
)

# The equal-time run's last chunk aims this much past the CPU seconds it has left: a step's CPU
# seconds vary by ~10% from chunk to chunk, and a chunk that falls short by a few steps costs a
# whole chunk's fixed part (a resume, a checkpoint, the validation render) for those steps.
LAST_CHUNK_MARGIN = 1.1


@register_stage("scene")
def scene_stage(ctx: StageContext) -> dict[str, Any]:
    """A dataset folder is used where it is; a simulated scene is rendered into the stage folder
    from the spec in the config (not from a file that could change under the key)."""
    cfg = ctx.config
    if cfg["kind"] == "dataset":
        return {"files": {"dataset": cfg["path"]}, "scene": cfg["name"]}
    from moenerf.data.simulate import simulate

    spec = {"name": cfg["name"], "kind": "simulated", "simulator": cfg["simulator"]}
    out = ctx.stage_dir / "dataset"
    if out.exists():  # a previous attempt died mid-write: simulation is deterministic, start over
        shutil.rmtree(out)
    tmp = ctx.stage_dir / "dataset.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    simulate(spec, tmp, **cfg.get("simulate", {}))
    tmp.rename(out)
    (ctx.stage_dir / "scene.json").write_text(json.dumps(spec, indent=2))
    ctx.log_artifact(ctx.stage_dir / "scene.json")
    return {"files": {"dataset": out}, "scene": cfg["name"]}


@register_stage("pretrain")
def pretrain_stage(ctx: StageContext) -> dict[str, Any]:
    from moenerf.fields import build_field, families

    _prepare(ctx)
    cfg = ctx.config
    scene = _scene(ctx)
    known = families()
    if cfg["family"] not in known:
        raise ValueError(f"unknown expert family {cfg['family']!r}; known: {', '.join(sorted(known))}")
    from moenerf.scenebox import scene_box

    train_cfg = _train_config(cfg["train"], ctx)
    # every expert finds the same box (same scene, same train.pretrain box settings): the mixture needs one
    box, box_record = scene_box(scene, train_cfg)
    # the box goes in before scaling: a family may size itself from it (TensoRF's parameter count)
    kwargs = known[cfg["family"]].scale_capacity({**cfg["kwargs"], "aabb": box.tolist()}, float(cfg["capacity_factor"]))
    field = build_field(cfg["family"], **kwargs)
    if cfg.get("scratch"):  # scratch=true: the expert as initialised, trained only inside the mixture
        # at the shape a pretrained expert ends with: its own schedule (upsampling) replayed on the
        # untrained grids, since the mixture's joint training does not replay it
        for step in range(int(train_cfg.steps) + 1):
            field.update_schedule(step)
        out = _save_field(ctx, field, 0, None)
        out["training"] = {"start_step": 0, "steps_run": 0, "final_step": 0, "train_seconds": 0.0, "seconds_this_run": 0.0,
                           "final": {}}
    else:
        out = _train_and_save(ctx, field, scene, train_cfg)
    out["kwargs"] = {k: v for k, v in kwargs.items() if k != "aabb"}
    out["box"] = box_record
    return out


def _experts(ctx: StageContext) -> tuple[list, list]:
    """The pretrained experts and the occupancy grids they were trained with."""
    from moenerf.fields.checkpoint import load_checkpoint

    loaded = [load_checkpoint(ctx.file(d, "checkpoint")) for d in ctx.dep_of_kind("pretrain")]
    return [field for field, _ in loaded], [extra.get("occupancy") for _, extra in loaded]


@register_stage("finetune")
def finetune_stage(ctx: StageContext) -> dict[str, Any]:
    from moenerf.moe import MoEConfig, build_moe

    _prepare(ctx)
    cfg = ctx.config
    scene = _scene(ctx)
    experts, occupancies = _experts(ctx)
    if len(experts) != cfg["num_experts"]:
        raise ValueError(f"expected {cfg['num_experts']} pretrained experts, got {len(experts)}")
    train_cfg = _train_config(cfg["train"], ctx)
    moe = build_moe(experts, MoEConfig.from_any(dict(cfg["moe"])), occupancies=occupancies)
    return _train_and_save(ctx, moe, scene, train_cfg)


@register_stage("baseline")
def baseline_stage(ctx: StageContext) -> dict[str, Any]:
    """The highest-resolution expert keeps training: its pretraining state (optimizer, step,
    occupancy) continues for ``extra_steps`` more steps, so the baseline has the same
    iteration budget as the MoE's finetune on top of that expert's pretraining."""
    from moenerf.fields.checkpoint import load_checkpoint

    _prepare(ctx)
    cfg = ctx.config
    scene = _scene(ctx)
    (expert_dep,) = ctx.dep_of_kind("pretrain")
    state = ctx.stage_dir / "checkpoint.pt"
    if not state.is_file():
        tmp = state.with_suffix(".copy")
        shutil.copyfile(ctx.file(expert_dep, "training_state"), tmp)
        tmp.replace(state)
    field, _ = load_checkpoint(ctx.file(expert_dep, "checkpoint"))
    pretraining = ctx.inputs[expert_dep]["training"]
    steps = int(pretraining["final_step"]) + int(cfg["extra_steps"])
    out = _train_and_save(ctx, field, scene, _train_config(cfg["train"], ctx, steps=steps))
    # the resumed state carries the pretraining's clock: this stage's own time is the extension
    prior = float(pretraining.get("train_seconds") or 0.0)
    out["training"]["pretrain_seconds"] = prior
    out["training"]["train_seconds"] = max(0.0, out["training"]["train_seconds"] - prior)
    return out


@register_stage("restart")
def restart_stage(ctx: StageContext) -> dict[str, Any]:
    """The restart control: the highest expert through exactly what the finetune stage does to a
    mixture -- a fresh optimizer, the finetune's TrainConfig (steps, LR schedule from 1.0x,
    batch, seed, occupancy refreshes, losses) -- without a gate: an M=1 "mixture".  It starts
    from the expert's weights only, never from its pretraining's optimizer state or step."""
    from moenerf.fields.checkpoint import load_checkpoint

    _prepare(ctx)
    scene = _scene(ctx)
    (expert_dep,) = ctx.dep_of_kind("pretrain")
    field, _ = load_checkpoint(ctx.file(expert_dep, "checkpoint"))
    out = _train_and_save(ctx, field, scene, _train_config(ctx.config["train"], ctx))
    out["training"]["pretrain_seconds"] = float(ctx.inputs[expert_dep]["training"].get("train_seconds") or 0.0)
    return out


def moe_cpu_budget(inputs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The CPU seconds of the most expensive mixture among ``inputs``: every pretraining plus
    its own finetune (what the equal-time control must match)."""
    pre = [o for o in inputs.values() if o.get("kind") == "pretrain"]
    fts = {n: o for n, o in inputs.items() if o.get("kind") == "finetune"}
    if not fts:
        raise ValueError("the equal-time control needs at least one finetuned mixture to match")
    pre_cpu = sum(float(o.get("cpu_seconds") or 0.0) for o in pre)
    per = {n: pre_cpu + float(o.get("cpu_seconds") or 0.0) for n, o in fts.items()}
    worst = max(per, key=per.get)
    return {"cpu_seconds": per[worst], "stage": worst, "per_mixture": per, "pretrain_cpu_seconds": pre_cpu}


def pretrain_cpu_floor(inputs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The CPU seconds of every pretraining: what each mixture's budget (those plus its own
    finetune) is at least, hence how far the equal-time run can train before any finetune ended."""
    pre = sum(float(o.get("cpu_seconds") or 0.0) for o in inputs.values() if o.get("kind") == "pretrain")
    return {"cpu_seconds": pre, "stage": None, "per_mixture": {}, "pretrain_cpu_seconds": pre, "lower_bound": True}


@register_stage("equal_time")
def equal_time_stage(ctx: StageContext) -> dict[str, Any]:
    """The equal-time control: the baseline's run (expert M-1, optimizer state and all) keeps
    training, at the baseline's per-step LR decay, until the expert's training CPU seconds
    (its pretraining + the baseline's extension + this stage's training) equal the most
    expensive mixture's (the pretraining of every expert + its finetune).  Every
    ``eval_every_steps`` it renders the validation views: the single-expert PSNR-vs-time curve.
    Resumable: the curve so far is in ``curve.json`` next to the training checkpoint.

    One run in two stages.  The lead (``config.lead``) needs no mixture: it trains to the
    pretrainings' CPU seconds, which every mixture's budget exceeds, while the finetunes run.
    The second stage copies the lead's training state and curve and continues to the budget;
    the chunks join into one run (same per-step LR, optimizer state and sampler state)."""
    from moenerf.fields.checkpoint import load_checkpoint
    from moenerf.train import CHECKPOINT_NAME, TrainConfig

    _prepare(ctx)
    cfg = ctx.config
    scene = _scene(ctx)
    baseline = ctx.inputs[_baseline_dep(ctx)]
    top = ctx.inputs[ctx.dep_of_kind("pretrain")[-1]]
    budget = pretrain_cpu_floor(ctx.inputs) if cfg.get("lead") else moe_cpu_budget(ctx.inputs)
    leads = ctx.dep_of_kind("equal_time")
    start_cpu = float(top.get("cpu_seconds") or 0.0) + float(baseline.get("cpu_seconds") or 0.0)
    start_wall = float(top["training"].get("train_seconds") or 0.0) + float(baseline["training"].get("train_seconds") or 0.0)
    base_steps = int(cfg["base_steps"])
    lr_decay = float(cfg["train"].get("lr_decay") or TrainConfig.lr_decay)
    every = int(cfg["eval_every_steps"])

    state = ctx.stage_dir / CHECKPOINT_NAME
    curve_path = ctx.stage_dir / "curve.json"
    if not state.is_file() or not curve_path.is_file():
        tmp = state.with_suffix(".copy")
        if leads:  # continue the lead run: its training state and its curve so far
            shutil.copyfile(ctx.file(leads[0], "training_state"), tmp)
            curve = json.loads(ctx.file(leads[0], "curve").read_text())
        else:
            shutil.copyfile(ctx.file(_baseline_dep(ctx), "training_state"), tmp)
            field, saved = load_checkpoint(ctx.file(_baseline_dep(ctx), "checkpoint"))
            step = int(baseline["training"]["final_step"])
            val = validation_metrics(field, scene, cfg["eval"], saved.get("occupancy"))
            curve = [{"step": step, "cpu_seconds": start_cpu, "wall_seconds": start_wall,
                      "val_psnr": (val or {}).get("psnr", {}).get("mean")}]
        tmp.replace(state)
        _write_json(curve_path, curve)
    curve = json.loads(curve_path.read_text())
    own_start = int(json.loads(ctx.file(leads[0], "curve").read_text())[-1]["step"]) if leads else int(curve[0]["step"])
    step = int(curve[-1]["step"])
    field, _ = load_checkpoint(ctx.file(_baseline_dep(ctx), "checkpoint"))  # train_field resumes the state in the stage folder
    res = None
    while curve[-1]["cpu_seconds"] < budget["cpu_seconds"]:
        target = step + next_chunk(curve, budget["cpu_seconds"], every)
        # lr_decay ** (step / steps) with lr_decay' = lr_decay ** (target / base_steps): the LR at
        # every step is lr_decay ** (step / base_steps), the baseline's own per-step decay, so the
        # chunks join into one run
        train_cfg = _train_config(cfg["train"], ctx, steps=target, lr_decay=lr_decay ** (target / base_steps))
        cpu0, wall0 = time.process_time(), time.perf_counter()
        res = _train(ctx, field, scene, train_cfg)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        step, field = res.final_step, res.field
        occ = res.occupancy.state_dict() if res.occupancy is not None else None
        val = validation_metrics(res.field, scene, cfg["eval"], occ)
        curve.append({"step": step, "cpu_seconds": curve[-1]["cpu_seconds"] + cpu, "wall_seconds": curve[-1]["wall_seconds"] + wall,
                      "val_psnr": (val or {}).get("psnr", {}).get("mean")})
        _write_json(curve_path, curve)
        ctx.log_metrics(step, {"val_psnr": curve[-1]["val_psnr"] or float("nan"), "train_cpu_seconds": curve[-1]["cpu_seconds"]})
    if res is None:  # nothing left to train (the budget was reached before, or by the baseline): reload the state
        res = _train(ctx, field, scene, _train_config(cfg["train"], ctx, steps=step, lr_decay=lr_decay ** (step / base_steps)))
    out = _save_field(ctx, res.field, res.final_step, res.occupancy.state_dict() if res.occupancy is not None else None)
    out["files"]["curve"] = curve_path
    # steps_run: this stage's own; the times: the whole equal-time run since the baseline's end
    out["training"] = {"start_step": own_start, "steps_run": step - own_start, "final_step": step,
                       "curve_start_step": int(curve[0]["step"]), "train_seconds": curve[-1]["wall_seconds"] - start_wall}
    out["training"]["train_cpu_seconds"] = curve[-1]["cpu_seconds"] - start_cpu
    out["curve"] = curve
    out["budget"] = budget
    ctx.log_artifact(curve_path)
    return out


def next_chunk(curve: list[dict[str, Any]], budget_cpu: float, every: int) -> int:
    """Steps of the equal-time run's next chunk: ``every``, or, when less than a chunk's CPU
    seconds are left (at the last chunk's cost per step), the steps that reach the budget
    with :data:`LAST_CHUNK_MARGIN` to spare, so the run ends near it rather than a chunk past
    it or a few steps short."""
    if len(curve) < 2:
        return every
    remaining = budget_cpu - curve[-1]["cpu_seconds"]
    per_step = (curve[-1]["cpu_seconds"] - curve[-2]["cpu_seconds"]) / max(1, curve[-1]["step"] - curve[-2]["step"])
    return max(1, min(every, math.ceil(LAST_CHUNK_MARGIN * remaining / max(per_step, 1e-9))))


def _baseline_dep(ctx: StageContext) -> str:
    return next(d for d in ctx.spec.deps if ctx.inputs[d].get("kind") == "baseline")
