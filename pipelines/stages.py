"""Stages: pure functions of their resolved config and their inputs' outputs.

:func:`run_stage` is the one entry point (the CLI runs it in-process, the service's
workers call it remotely): it takes a serialisable :class:`~pipelines.graph.StageSpec`
(or its dict), the outputs of the stage's dependencies (by stage name) and a work
folder, and returns the stage's outputs -- a JSON-serialisable dict whose ``files``
hold paths relative to the work folder.  It is idempotent: a stage whose key is in the
cache returns the cached outputs without running; a stage that was killed resumes from
its last checkpoint (its folder is a function of its key).

Stage kinds are a registry (``kind -> callable(StageContext) -> dict``) so tests and
other front ends can inject their own functions (:func:`override_stages`).  The real
ones import torch lazily: importing this module stays cheap.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import random
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from pipelines.cache import StageCache
from pipelines.config import flatten
from pipelines.graph import StageSpec, code_version
from pipelines.results import expert_shares, summarize_results  # noqa: F401  (re-exported: callers import them from here)
from pipelines.runtime import _restore_torch_threads, _sigterm_as_exit, seed_everything  # noqa: F401  (seed_everything re-exported)
from pipelines.tracking import STAGE_KEY_TAG, MetricBuffer, Tracker

OUTPUTS_NAME = "outputs.json"
FIELD_NAME = "field.pt"


@dataclass
class StageContext:
    """What a stage function sees.  ``inputs``: dependency name -> its outputs (as returned
    by :func:`run_stage`); ``log_metrics(step, dict)`` logs stepped metrics; ``log_artifact``
    attaches a file or folder to the stage's MLflow run."""

    spec: StageSpec
    inputs: dict[str, dict[str, Any]]
    stage_dir: Path
    workdir: Path
    log_metrics: Callable[[int, dict[str, Any]], None]
    log_artifact: Callable[..., None]
    log_summary: Callable[[dict[str, float]], None] = lambda metrics: None
    tracking: dict[str, Any] | None = None
    run_id: str | None = None

    @property
    def config(self) -> dict[str, Any]:
        return self.spec.config

    def file(self, dep: str, name: str) -> Path:
        """Absolute path of the file ``name`` produced by dependency ``dep``."""
        files = self.inputs[dep].get("files") or {}
        if name not in files:
            raise KeyError(f"stage {self.spec.name!r}: input {dep!r} has no file {name!r} (has {sorted(files)})")
        p = Path(files[name])
        return p if p.is_absolute() else self.workdir / p

    def dep_of_kind(self, kind: str) -> list[str]:
        return [d for d in self.spec.deps if self.inputs[d].get("kind") == kind]


StageFn = Callable[[StageContext], dict[str, Any]]
_KINDS: dict[str, StageFn] = {}


def register_stage(kind: str) -> Callable[[StageFn], StageFn]:
    def deco(fn: StageFn) -> StageFn:
        _KINDS[kind] = fn
        return fn

    return deco


def stage_kinds() -> dict[str, StageFn]:
    return dict(_KINDS)


@contextlib.contextmanager
def override_stages(fns: dict[str, StageFn]) -> Iterator[None]:
    """Temporarily replace stage functions (tests inject fakes; the registry is restored after)."""
    saved = dict(_KINDS)
    _KINDS.update(fns)
    try:
        yield
    finally:
        _KINDS.clear()
        _KINDS.update(saved)


class StageFailed(RuntimeError):
    """A stage raised; ``stage`` names it, the cause is chained."""

    def __init__(self, stage: str, cause: BaseException) -> None:
        self.stage = stage
        super().__init__(f"stage {stage!r} failed: {type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}")


# ---- the entry point -------------------------------------------------------------------------------------
def run_stage(spec: StageSpec | dict[str, Any], inputs: dict[str, dict[str, Any]], workdir: str | Path,
              tracking: dict[str, Any] | None = None, *, cache: bool = True) -> dict[str, Any]:
    """Run one stage (or return its cached outputs).

    ``tracking``: None (no MLflow) or ``{"uri", "experiment", "artifact_location",
    "parent_run_id", "log_checkpoints", "tags"}`` (see :func:`pipelines.tracking.resolve_tracking`).
    ``cache=False`` runs the stage afresh in a new folder and records nothing in the index
    (what a "no cache" comparison measures).  Returns the outputs; ``cached`` says whether
    this call ran the stage."""
    spec = spec if isinstance(spec, StageSpec) else StageSpec.from_dict(spec)
    missing = [d for d in spec.deps if d not in inputs]
    if missing:
        raise ValueError(f"stage {spec.name!r}: missing inputs {missing}")
    if spec.kind not in _KINDS:
        raise ValueError(f"stage {spec.name!r}: unknown stage kind {spec.kind!r}; known: {', '.join(sorted(_KINDS))}")
    store = StageCache(workdir)
    if cache:
        hit = store.get(spec.key)
        if hit is not None:
            return {**hit, "cached": True}
        with store.lock(spec.key):
            hit = store.get(spec.key)  # finished by another process while we waited
            if hit is not None:
                return {**hit, "cached": True}
            return _execute(spec, inputs, store, store.stage_dir(spec.kind, spec.key), tracking, record=True)
    stage_dir = store.stage_dir(spec.kind, spec.key).with_name(f"{spec.key[:16]}-nocache-{uuid.uuid4().hex[:8]}")
    return _execute(spec, inputs, store, stage_dir, tracking, record=False)


def _execute(spec: StageSpec, inputs: dict[str, dict[str, Any]], store: StageCache, stage_dir: Path,
             tracking: dict[str, Any] | None, record: bool) -> dict[str, Any]:
    stage_dir.mkdir(parents=True, exist_ok=True)
    tracker = Tracker(tracking) if tracking else None
    run_id = None
    if tracker is not None:
        if record:  # we hold the stage's lock: a RUNNING run of this key belongs to a dead process
            tracker.fail_stale(spec.key, "the process running this stage died before ending its run (resumed by a later run)")
        resumed = (stage_dir / "checkpoint.pt").is_file()
        tags = {"moenerf.stage": spec.name, "moenerf.kind": spec.kind, STAGE_KEY_TAG: spec.key,
                "moenerf.code_version": code_version(), "moenerf.deps": json.dumps({d: inputs[d].get("key") for d in spec.deps}),
                "moenerf.stage_dir": store.relative(stage_dir), "moenerf.resumed": str(resumed).lower(),
                **(tracking.get("tags") or {})}
        run_id = tracker.start_run(spec.name, parent_run_id=tracking.get("parent_run_id"), tags=tags)
    metrics = MetricBuffer(tracker, run_id)

    def log_artifact(path: str | Path, artifact_path: str | None = None) -> None:
        if tracker is not None:
            tracker.log_artifact(run_id, path, artifact_path)

    def log_summary(values: dict[str, float]) -> None:
        if tracker is not None:
            tracker.log_metrics(run_id, values)

    from pipelines.progress import tee  # the pipeline's live progress, when one reports

    ctx = StageContext(spec, inputs, stage_dir, store.workdir, tee(metrics), log_artifact, log_summary, tracking, run_id)
    t0, cpu0 = time.perf_counter(), time.process_time()
    try:
        if tracker is not None:
            tracker.log_params(run_id, flatten(spec.config))
        with _restore_torch_threads(), _sigterm_as_exit():
            result = _KINDS[spec.kind](ctx)
        metrics.flush()
        seconds = time.perf_counter() - t0
        # CPU seconds of this process (all threads): on a shared machine wall time says little
        # about the stage's own cost, CPU time says how long it takes on idle cores
        cpu_seconds = time.process_time() - cpu0
        outputs = _finish_outputs(spec, result, store, seconds, run_id)
        outputs["cpu_seconds"] = cpu_seconds
        (stage_dir / OUTPUTS_NAME).write_text(json.dumps(outputs, indent=2, sort_keys=True))
        if tracker is not None:
            tracker.log_metrics(run_id, {"stage_seconds": seconds, "stage_cpu_seconds": cpu_seconds})
            tracker.end_run(run_id, "FINISHED")
    except BaseException as exc:
        with contextlib.suppress(Exception):
            metrics.flush()
        if tracker is not None:
            status = "KILLED" if isinstance(exc, (KeyboardInterrupt, SystemExit)) else "FAILED"
            with contextlib.suppress(Exception):
                tracker.end_run(run_id, status, exc)
        if isinstance(exc, Exception) and not isinstance(exc, StageFailed):
            raise StageFailed(spec.name, exc) from exc
        raise
    # the run ends before the index entry is written: a crash in between reruns the stage
    # (a no-op resume from its final checkpoint) rather than leaving a run RUNNING forever
    if record:
        store.put(spec.key, spec.name, spec.kind, outputs, seconds)
    return {**outputs, "cached": False}


def _finish_outputs(spec: StageSpec, result: dict[str, Any], store: StageCache, seconds: float, run_id: str | None) -> dict[str, Any]:
    result = dict(result or {})
    files = {k: store.relative(v) for k, v in (result.pop("files", None) or {}).items()}
    out = {**result, "files": files, "name": spec.name, "kind": spec.kind, "key": spec.key, "seconds": seconds,
           "run_id": run_id, "code_version": code_version()}
    json.dumps(out)  # fail here, not in a worker's result backend, if a stage returns something odd
    return out


# ---- helpers of the real stages ------------------------------------------------------------------------------
def _prepare(ctx: StageContext) -> None:
    """Per-stage process state: thread count and seeds (no leak from the previous job)."""
    import numpy as np
    import torch

    threads = int(ctx.spec.runtime.get("threads") or 0)
    if threads > 0:
        torch.set_num_threads(threads)
    seed = int(ctx.spec.key[:8], 16)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@functools.lru_cache(maxsize=2)
def _load_scene_cached(path: str, background: str, downscale: int):
    from moenerf.data.formats import load_scene  # Blender, NSVF or LLFF, detected from the folder

    return load_scene(path, background=background, downscale=downscale)


def _scene(ctx: StageContext):
    scene_dep = next(d for d in ctx.spec.deps if ctx.inputs[d].get("kind") == "scene")
    load = ctx.config.get("load") or {}
    return _load_scene_cached(str(ctx.file(scene_dep, "dataset")), load.get("background", "white"), int(load.get("downscale", 1)))


def _train_config(train: dict[str, Any], ctx: StageContext, **overrides: Any):
    from moenerf.train import TrainConfig

    return TrainConfig(**{**train, **overrides, "progress": bool(ctx.spec.runtime.get("progress", False))})


def _training_outputs(res, field_path: Path, stage_dir: Path) -> dict[str, Any]:
    return {
        "files": {"checkpoint": field_path, "training_state": stage_dir / "checkpoint.pt"},
        "training": {"start_step": res.start_step, "steps_run": res.steps_run, "final_step": res.final_step,
                     "train_seconds": res.total_seconds, "seconds_this_run": res.seconds,
                     "final": {k: v for k, v in (res.history[-1] if res.history else {}).items() if isinstance(v, (int, float))}},
        "num_parameters": int(res.field.num_parameters()),
        "resolution": res.field.resolution(),
    }


def _train(ctx: StageContext, field, scene, train_cfg):
    from moenerf.train import train_field

    return train_field(field, scene, train_cfg, out_dir=ctx.stage_dir, on_log=ctx.log_metrics)


def _save_field(ctx: StageContext, field, step: int, occupancy) -> dict[str, Any]:
    """Write the stage's model (with the occupancy grid it was trained with: space that grid marks
    empty was never trained) and name its files."""
    from moenerf.fields.checkpoint import save_checkpoint

    field_path = ctx.stage_dir / FIELD_NAME
    save_checkpoint(field_path, field, train_step=step, stage=ctx.spec.name, stage_key=ctx.spec.key, occupancy=occupancy)
    if (ctx.tracking or {}).get("log_checkpoints", True):
        ctx.log_artifact(field_path, "checkpoint")
    return {"files": {"checkpoint": field_path, "training_state": ctx.stage_dir / "checkpoint.pt"},
            "num_parameters": int(field.num_parameters()), "resolution": field.resolution()}


def _train_and_save(ctx: StageContext, field, scene, train_cfg) -> dict[str, Any]:
    res = _train(ctx, field, scene, train_cfg)
    occupancy = res.occupancy.state_dict() if res.occupancy is not None else None
    _save_field(ctx, res.field, res.final_step, occupancy)
    return _training_outputs(res, ctx.stage_dir / FIELD_NAME, ctx.stage_dir)


# ---- the real stages -----------------------------------------------------------------------------------------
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
    # the box goes in before scaling: a family may size itself from it (TensoRF's parameter count)
    kwargs = known[cfg["family"]].scale_capacity({**cfg["kwargs"], "aabb": scene.aabb.tolist()}, float(cfg["capacity_factor"]))
    field = build_field(cfg["family"], **kwargs)
    out = _train_and_save(ctx, field, scene, _train_config(cfg["train"], ctx))
    out["kwargs"] = {k: v for k, v in kwargs.items() if k != "aabb"}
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


@register_stage("equal_time")
def equal_time_stage(ctx: StageContext) -> dict[str, Any]:
    """The equal-time control: the baseline's run (expert M-1, optimizer state and all) keeps
    training, at the baseline's per-step LR decay, until the expert's training CPU seconds
    (its pretraining + the baseline's extension + this stage's training) equal the most
    expensive mixture's (the pretraining of every expert + its finetune).  Every
    ``eval_every_steps`` it renders the validation views: the single-expert PSNR-vs-time curve.
    Resumable: the curve so far is in ``curve.json`` next to the training checkpoint."""
    from moenerf.fields.checkpoint import load_checkpoint
    from moenerf.train import CHECKPOINT_NAME, TrainConfig

    _prepare(ctx)
    cfg = ctx.config
    scene = _scene(ctx)
    baseline = ctx.inputs[_baseline_dep(ctx)]
    top = ctx.inputs[ctx.dep_of_kind("pretrain")[-1]]
    budget = moe_cpu_budget(ctx.inputs)
    start_cpu = float(top.get("cpu_seconds") or 0.0) + float(baseline.get("cpu_seconds") or 0.0)
    start_wall = float(top["training"].get("train_seconds") or 0.0) + float(baseline["training"].get("train_seconds") or 0.0)
    base_steps = int(cfg["base_steps"])
    lr_decay = float(cfg["train"].get("lr_decay") or TrainConfig.lr_decay)
    every = int(cfg["eval_every_steps"])

    state = ctx.stage_dir / CHECKPOINT_NAME
    curve_path = ctx.stage_dir / "curve.json"
    if not state.is_file() or not curve_path.is_file():
        tmp = state.with_suffix(".copy")
        shutil.copyfile(ctx.file(_baseline_dep(ctx), "training_state"), tmp)
        tmp.replace(state)
        field, saved = load_checkpoint(ctx.file(_baseline_dep(ctx), "checkpoint"))
        step = int(baseline["training"]["final_step"])
        val = validation_metrics(field, scene, cfg["eval"], saved.get("occupancy"))
        curve = [{"step": step, "cpu_seconds": start_cpu, "wall_seconds": start_wall,
                  "val_psnr": (val or {}).get("psnr", {}).get("mean")}]
        _write_json(curve_path, curve)
    curve = json.loads(curve_path.read_text())
    step = int(curve[-1]["step"])
    field, _ = load_checkpoint(ctx.file(_baseline_dep(ctx), "checkpoint"))  # train_field resumes the state in the stage folder
    res = None
    while curve[-1]["cpu_seconds"] < budget["cpu_seconds"]:
        remaining = budget["cpu_seconds"] - curve[-1]["cpu_seconds"]
        chunk = every
        if len(curve) > 1:  # the last chunk stops near the budget instead of overshooting by a chunk
            per_step = (curve[-1]["cpu_seconds"] - curve[-2]["cpu_seconds"]) / max(1, curve[-1]["step"] - curve[-2]["step"])
            chunk = max(1, min(every, math.ceil(remaining / max(per_step, 1e-9))))
        target = step + chunk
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
    out["training"] = {"start_step": int(curve[0]["step"]), "steps_run": step - int(curve[0]["step"]), "final_step": step,
                       "train_seconds": curve[-1]["wall_seconds"] - start_wall}
    out["training"]["train_cpu_seconds"] = curve[-1]["cpu_seconds"] - start_cpu
    out["curve"] = curve
    out["budget"] = budget
    ctx.log_artifact(curve_path)
    return out


def _baseline_dep(ctx: StageContext) -> str:
    return next(d for d in ctx.spec.deps if ctx.inputs[d].get("kind") == "baseline")


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)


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
    if (ctx.stage_dir / "renders").is_dir():
        ctx.log_artifact(ctx.stage_dir / "renders", "renders")
        if ctx.tracking and ctx.run_id:  # triptychs and gate legends in MLflow's image grid
            from pipelines.images import log_evaluation_images

            log_evaluation_images(Tracker(ctx.tracking).client, ctx.run_id, scene.split(eval_cfg.split), ctx.stage_dir / "renders", field)
    return {"files": {"results": ctx.stage_dir / "results.json", "renders": ctx.stage_dir / "renders"},
            "model": cfg["model"], "metrics": summary}


COMPARISON_PROTOCOL = {
    "splits": "train views train; validation views select (the best single model, the best control, a sweep's "
              "objective and verdict); test views are reported and never selected on",
    "controls": {
        "baseline": "the highest-resolution expert continues its pretraining run for the finetune's steps (Adam state "
                    "and step kept; its LR follows the tail of a (pretrain + finetune)-step schedule, 0.1^(s/(P+F)), "
                    "so it restarts at about 0.2x after pretraining ended at 0.1x): the paper's same-iterations baseline",
        "restart": "the highest-resolution expert through the finetune stage's own optimizer and schedule (fresh Adam, "
                   "LR from 1.0x, the same steps, batch, seed and losses), without a gate: what a mixture's gain owes "
                   "to the restart alone",
        "equal_time": "the baseline's run kept training (same per-step LR decay) until the expert's training CPU seconds "
                      "equal the most expensive mixture's, pretraining of every expert included; its validation PSNR is "
                      "recorded along the way (the single-expert PSNR-vs-time curve)",
    },
    "best_single_model": "the best on validation PSNR of every pretrained expert and every control",
    "statistics": "per model: mean and 95% Student-t CI over the test views; per mixture and control: the paired "
                  "per-view difference (mean, 95% CI, views won); a difference whose CI includes 0 is not significant",
}


@register_stage("report")
def report_stage(ctx: StageContext) -> dict[str, Any]:
    from pipelines.report import collect_models, write_report

    models = collect_models(ctx.config["models"], ctx.inputs, ctx.workdir)
    files = write_report(models, ctx.config["meta"], ctx.stage_dir)
    for path in files.values():
        ctx.log_artifact(path, "report")
    return {"files": files, "models": models}
