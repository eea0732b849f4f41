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
ones live in :mod:`pipelines.train_stages` and :mod:`pipelines.eval_stages` (imported at the
bottom, so importing this module registers them) and import torch lazily: importing this
module stays cheap.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import random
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
def stage_seed(spec: StageSpec) -> int:
    """The seed of a stage's initialisation: a hash of its name and its config (which holds the
    pipeline's ``seed``), not of its cache key.  The key also holds the code version and the
    upstream keys, so seeding from it re-drew every model's initialisation at every source edit,
    and a before/after comparison of a change measured seed noise; now the same config starts
    from the same weights whatever the code version."""
    text = json.dumps({"stage": spec.name, "config": spec.config}, sort_keys=True, default=str)
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


def _prepare(ctx: StageContext) -> None:
    """Per-stage process state: thread count, the C allocator and seeds (no leak from the previous job)."""
    import numpy as np
    import torch

    from moenerf.allocator import keep_heap

    keep_heap()  # large tensors reuse freed heap memory; once per process, MOENERF_MALLOC=system opts out

    threads = int(ctx.spec.runtime.get("threads") or 0)
    if threads > 0:
        torch.set_num_threads(threads)
    seed = stage_seed(ctx.spec)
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


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)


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



# the real stages register themselves on import; last, so that the names above exist when they import them
from pipelines import eval_stages, train_stages  # noqa: E402,F401
