"""The Hydra app: ``python -m pipelines.run [overrides]`` (``-m`` for a sweep).

One job = one pipeline = one MLflow parent run whose children are the stages it ran.  A
sweep (``-m``) gets its own MLflow run, created by :class:`SweepCallback` before the jobs
start; each job's pipeline run is its child.  The sweep run's id travels to the jobs in the
environment variable ``MOENERF_SWEEP_RUN_ID`` (not ``MLFLOW_RUN_ID``, which would make MLflow
resume the parent instead of nesting under it), so it works with process-based launchers
(joblib, submitit).  When the sweep ends the callback writes the sweep report from the jobs'
``pipeline_summary.json`` files and logs it to the sweep run.

:func:`run_pipeline` is the same pipeline without Hydra, for notebooks and tests.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from pipelines.config import ConfigValidationError, validate
from pipelines.executor import StagePool, _run_parallel
from pipelines.graph import Plan, build_plan

SWEEP_RUN_ENV = "MOENERF_SWEEP_RUN_ID"
SUMMARY_NAME = "pipeline_summary.json"


def start_pipeline_run(cfg: dict[str, Any], plan: Plan, tracking: dict[str, Any] | None, *, parent_run_id: str | None = None,
                       run_name: str | None = None, extra_artifacts: list[str | Path] = ()) -> str | None:
    """Open the pipeline's MLflow run (params: :func:`pipelines.parent_run.parent_params`; artifacts: plan, config and
    ``extra_artifacts``) and return its id -- the ``parent_run_id`` of every stage.  None when
    tracking is off.  A distributed runner (the service) calls this, runs the stages wherever it
    likes, then :func:`finish_pipeline_run`."""
    from pipelines.tracking import Tracker

    if not tracking:
        return None
    tracker = Tracker(tracking)
    run_id = tracker.start_run(run_name or f"pipeline:{plan.meta['name']}", parent_run_id=parent_run_id, tags={
        "moenerf.kind": "pipeline", "moenerf.pipeline_key": plan.key, "moenerf.scene": plan.meta["scene"],
        "moenerf.family": plan.meta["family"], "moenerf.num_experts": plan.meta["num_experts"],
        "moenerf.lambda_aux": plan.meta["lambda_aux"], "moenerf.top_k": ",".join(map(str, plan.meta["top_k"])),
        "moenerf.code_version": plan.meta["code_version"], "moenerf.workdir": str(cfg.get("workdir"))})
    try:
        from pipelines.links import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG, write_comparison_view
        from pipelines.parent_run import parent_params

        tracker.log_params(run_id, parent_params(cfg))  # the full config: config.json below
        tracker.client.set_experiment_tag(tracker.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
        # the runs page the printed "comparison" link opens (its evaluate runs, headline columns)
        write_comparison_view(tracker, run_id, name=f"{run_name or 'pipeline'} ({run_id[:8]})")
        tracker.log_dict(run_id, plan.to_dict(), "plan.json")
        tracker.log_dict(run_id, cfg, "config.json")
        for path in extra_artifacts:
            tracker.log_artifact(run_id, path, "hydra")
    except BaseException as exc:
        with contextlib.suppress(Exception):
            tracker.end_run(run_id, "FAILED", exc)
        raise
    return run_id


def record_stage(tracking: dict[str, Any] | None, run_id: str | None, name: str, outputs: dict[str, Any]) -> None:
    """Note on the pipeline run which run produced a stage (a cached stage points at the run that
    originally computed it)."""
    from pipelines.tracking import Tracker

    if tracking and run_id:
        Tracker(tracking).set_tags(run_id, {f"stage.{name}": f"{'cached' if outputs.get('cached') else 'ran'} {outputs.get('run_id')}"})


def finish_pipeline_run(tracking: dict[str, Any] | None, run_id: str | None, workdir: str | Path,
                        outputs: dict[str, dict[str, Any]], *, error: BaseException | str | None = None,
                        seconds: float | None = None) -> None:
    """Close the pipeline run: with the report's metrics (``psnr/<model>``, ...) and files on
    success, FAILED (or KILLED) with the reason otherwise."""
    from pipelines.stages import StageFailed
    from pipelines.tracking import Tracker

    if not tracking or not run_id:
        return
    tracker = Tracker(tracking)
    if error is not None:
        status = "KILLED" if isinstance(error, (KeyboardInterrupt, SystemExit)) else "FAILED"
        reason = error.__cause__ if isinstance(error, StageFailed) and error.__cause__ else error
        with contextlib.suppress(Exception):
            if isinstance(error, StageFailed):
                tracker.set_tags(run_id, {"failed_stage": error.stage})
        tracker.end_run(run_id, status, reason)
        return
    try:
        from pipelines.parent_run import finish_parent

        report = outputs.get("report") or {}
        # per model only what a sweep's runs table plots (PSNR against cost); SSIM, LPIPS, CIs, ... are in
        # the evaluate runs, report.json and the description
        for m in report.get("models", []):
            tracker.log_metrics(run_id, {f"{key}/{m['label']}": m[key] for key in PARENT_MODEL_METRICS if m.get(key) is not None})
        for row in comparison_rows(report.get("models", [])):
            d = row.get("vs_best_control") or {}
            if d.get("mean") is not None:
                tracker.log_metrics(run_id, {f"gain_vs_best_control/{row['label']}": d["mean"]})
        finish_parent(tracker, run_id, report.get("models", []), outputs)  # headline metrics, description
        for name, path in (report.get("files") or {}).items():
            tracker.log_artifact(run_id, Path(workdir) / path, "report")
            if name in PARENT_PLOTS:  # the chart view's image grid: PSNR on an axis that shows 1 dB
                log_plot(tracker, run_id, Path(workdir) / path, f"comparison/{name}")  # "comparison" sorts first
        if seconds is not None:
            tracker.log_metrics(run_id, {"pipeline_seconds": seconds})
    except BaseException as exc:
        with contextlib.suppress(Exception):
            tracker.end_run(run_id, "FAILED", exc)
        raise
    tracker.end_run(run_id, "FINISHED")


PARENT_MODEL_METRICS = ("psnr", "val_psnr", "gflops_per_image", "total_cpu_seconds")
PARENT_PLOTS = ("psnr_vs_gflops", "psnr_vs_time", "expert_share")


def log_plot(tracker, run_id: str, path: Path, key: str) -> None:
    """A report figure as an MLflow image (``log_image``), shown in the run's chart view."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        tracker.client.log_image(run_id, np.asarray(im.convert("RGB")), key=key, step=0)


def comparison_rows(models: list[dict[str, Any]]) -> list[dict[str, Any]]:
    from pipelines.compare import comparisons

    return comparisons(models) if models else []


def objective(models: list[dict[str, Any]]) -> float | None:
    """What a Hydra sweeper optimises: the best mixture's *validation* PSNR (None without
    validation views -- a sweep must not select on the test views)."""
    vals = [m["val_psnr"] for m in models if m["role"] in ("moe", "ensemble") and m.get("val_psnr") is not None]
    return max(vals) if vals else None


def run_seeds(configs: list[dict[str, Any]], out_dir: str | Path, *, extra_artifacts: list[str | Path] = (), echo=None,
              run_name: str | None = None) -> dict[str, Any]:
    """Repeat the pipeline once per config of ``configs`` (the same settings under different seeds)
    and write the across-seed report into ``out_dir``.  With tracking, one MLflow run holds the
    seeds' pipeline runs as children and the across-seed report as artifacts."""
    from pipelines.sweep_report import seeds_table, write_seeds_report
    from pipelines.tracking import Tracker, resolve_tracking

    first = validate(configs[0])
    tracking = resolve_tracking(first.get("tracking"), Path(first["workdir"]).resolve())
    parent = os.environ.get(SWEEP_RUN_ENV) or None
    tracker = Tracker(tracking) if tracking else None
    seeds = [int(c.get("seed", 0)) for c in configs]
    run_id = tracker.start_run(run_name or f"seeds:{','.join(map(str, seeds))}", parent_run_id=parent,
                               tags={"moenerf.kind": "seeds"}) if tracker else None
    summaries = []
    try:
        for cfg in configs:
            say = echo or (lambda s: None)
            say(f"== seed {cfg.get('seed')} ==")
            summaries.append(run_pipeline(cfg, parent_run_id=run_id, run_name=f"seed:{cfg.get('seed')}",
                                          extra_artifacts=extra_artifacts, echo=echo))
        files = write_seeds_report(summaries, out_dir)
    except BaseException as exc:
        if tracker is not None:
            with contextlib.suppress(Exception):
                tracker.end_run(run_id, "FAILED", exc)
        raise
    if tracker is not None:
        for path in files.values():
            tracker.log_artifact(run_id, path, "report")
        table = seeds_table(summaries)
        for label, g in table["gains"].items():
            if g["across"]["mean"] is not None:
                tracker.log_metrics(run_id, {f"gain_vs_best_control_mean/{label}": g["across"]["mean"]})
        tracker.end_run(run_id, "FINISHED")
    return {"summaries": summaries, "files": {k: str(v) for k, v in files.items()}, "run_id": run_id,
            "table": seeds_table(summaries)}


def pipeline_summary(plan: Plan, outputs: dict[str, dict[str, Any]], workdir: str | Path, *, run_id: str | None = None,
                     run_name: str | None = None, parent_run_id: str | None = None, tracking: dict[str, Any] | None = None,
                     seconds: float | None = None) -> dict[str, Any]:
    """The JSON summary of a finished pipeline (what the sweep report and the service read)."""
    report = outputs["report"]
    return {
        "run_id": run_id, "run_name": run_name, "parent_run_id": parent_run_id, "workdir": str(workdir),
        "tracking": tracking, "meta": plan.meta, "plan": plan.to_dict(), "models": report["models"],
        "report_files": {k: str(Path(workdir) / v) for k, v in report["files"].items()},
        "stages": {n: {"cached": bool(o.get("cached")), "seconds": o.get("seconds"), "cpu_seconds": o.get("cpu_seconds"),
                       "key": o["key"], "run_id": o.get("run_id"),
                       "steps_run": (o.get("training") or {}).get("steps_run")} for n, o in outputs.items()},
        "seconds": seconds,
    }


def run_pipeline(cfg: dict[str, Any], workdir: str | Path | None = None, *, parent_run_id: str | None = None,
                 run_name: str | None = None, extra_artifacts: list[str | Path] = (), echo=None,
                 report_progress: bool | None = None) -> dict[str, Any]:
    """Run every stage of ``cfg``'s plan in-process, in dependency order, reusing cached stages.

    ``parent_run_id``: the MLflow run to nest this pipeline's run under (default: the sweep run
    named by ``$MOENERF_SWEEP_RUN_ID``, if any).  Returns :func:`pipeline_summary` (JSON):
    the plan, each stage's outcome, the report's model records and files, run ids.  Progress
    (:mod:`pipelines.progress`, on stderr) is reported when ``report_progress`` (default: with an
    ``echo``, i.e. from the CLI)."""
    from pipelines import progress
    from pipelines.stages import run_stage, seed_everything
    from pipelines.tracking import resolve_tracking

    cfg = validate(cfg)
    workdir = Path(workdir or cfg["workdir"]).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    cfg["workdir"] = str(workdir)
    plan = build_plan(cfg)
    seed_everything(int(cfg.get("seed", 0)))
    tracking = resolve_tracking(cfg.get("tracking"), workdir)
    parent = parent_run_id or os.environ.get(SWEEP_RUN_ENV) or None
    name = run_name or f"pipeline:{plan.meta['name']}"
    say = echo or (lambda s: None)
    outputs: dict[str, dict[str, Any]] = {}
    jobs = int(cfg.get("jobs") or 1)
    # stage-by-stage progress on stderr: one line for one stage at a time, a line per running stage with jobs > 1
    show = echo is not None if report_progress is None else report_progress
    reporter = progress.default_reporter(show, bool(cfg.get("progress"))) if jobs <= 1 else None
    board = progress.default_board(show, bool(cfg.get("progress"))) if jobs > 1 else None
    # with jobs > 1 the workers start first: they warm up while the MLflow run is made
    with StagePool(jobs, board is not None) if jobs > 1 else contextlib.nullcontext() as workers:
        t0 = time.perf_counter()
        if jobs > 1 and tracking:
            from pipelines.tracking import Tracker

            # the store and the experiment exist once this returns: the workers open the store
            # (seconds each) while this process makes the pipeline's run and logs its files
            Tracker(tracking).experiment_id
            workers.warm_tracking(tracking)
        run_id = start_pipeline_run(cfg, plan, tracking, parent_run_id=parent, run_name=name, extra_artifacts=extra_artifacts)
        stage_tracking = {**tracking, "parent_run_id": run_id} if tracking else None
        if run_id:
            from pipelines.links import start_lines
            from pipelines.tracking import Tracker

            for line in start_lines(tracking, Tracker(tracking).experiment_id, run_id):
                say(line)
        try:
            if jobs > 1:
                _run_parallel(plan, outputs, workdir, stage_tracking, bool(cfg.get("cache", True)), workers,
                              int(cfg.get("threads", 0)),
                              lambda name, out, secs: (say(_stage_line(name, out, secs)), record_stage(tracking, run_id, name, out)),
                              board=board)
            else:
                for index, spec in enumerate(plan.stages, 1):
                    t_stage = time.perf_counter()
                    with progress.stage(reporter, index, len(plan.stages), spec):
                        out = run_stage(spec, {d: outputs[d] for d in spec.deps}, workdir, stage_tracking,
                                        cache=bool(cfg.get("cache", True)))
                    outputs[spec.name] = out
                    say(_stage_line(spec.name, out, time.perf_counter() - t_stage))
                    record_stage(tracking, run_id, spec.name, out)
        except BaseException as exc:
            with contextlib.suppress(Exception):
                finish_pipeline_run(tracking, run_id, workdir, outputs, error=exc)
            raise
    seconds = time.perf_counter() - t0
    finish_pipeline_run(tracking, run_id, workdir, outputs, seconds=seconds)
    return pipeline_summary(plan, outputs, workdir, run_id=run_id, run_name=name, parent_run_id=parent, tracking=tracking,
                            seconds=seconds)


def _stage_line(name: str, out: dict[str, Any], seconds: float) -> str:
    return f"[{name}] {'reused from cache' if out.get('cached') else f'ran in {seconds:.1f} s'}"


def steps_executed(summary: dict[str, Any]) -> int:
    """Optimisation steps this pipeline actually ran (cached stages count zero)."""
    return sum(int(s.get("steps_run") or 0) for s in summary["stages"].values() if not s["cached"])


# ---- the Hydra entry point ------------------------------------------------------------------------------------
def _hydra_main():
    import hydra
    from omegaconf import DictConfig

    @hydra.main(version_base="1.3", config_path="../conf", config_name="config")
    def main(cfg: DictConfig) -> float | None:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode
        from omegaconf import OmegaConf

        from pipelines.report import summary_text
        from pipelines.links import final_compare_url, final_comparison_url
        from pipelines.tracking import local_ui_hint

        hc = HydraConfig.get()
        plain = OmegaConf.to_container(cfg, resolve=True)
        try:
            plain = validate(plain)
        except ConfigValidationError as exc:
            print(f"pipelines.run: error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        out_dir = Path(hc.runtime.output_dir)
        multirun = hc.mode == RunMode.MULTIRUN
        run_name = f"job:{hc.job.override_dirname or hc.job.num}" if multirun else None
        hydra_files = sorted((out_dir / hc.output_subdir).glob("*.yaml")) if hc.output_subdir else []
        echo = lambda s: print(s, flush=True)  # noqa: E731
        if plain.get("seeds"):
            from pipelines.sweep_report import seeds_summary_text

            configs = []
            for seed in plain["seeds"]:
                one = cfg.copy()
                one.seed, one.seeds = int(seed), None  # ${seed} interpolations (train.*.seed) follow
                configs.append(validate(OmegaConf.to_container(one, resolve=True)))
            result = run_seeds(configs, out_dir, extra_artifacts=hydra_files, echo=echo, run_name=run_name)
            for summary in result["summaries"]:
                print()
                print(f"seed {summary['meta'].get('seed')}:")
                print(summary_text(summary["models"], summary["meta"]))
            print()
            print(seeds_summary_text(result["table"]))
            print(f"seeds report: {result['files']['seeds_report']}")
            (out_dir / SUMMARY_NAME).write_text(json.dumps({**result["summaries"][0], "seeds": result["summaries"]}, indent=2, default=str))
            vals = [objective(s["models"]) for s in result["summaries"]]
            vals = [v for v in vals if v is not None]
            return sum(vals) / len(vals) if vals else None
        summary = run_pipeline(plain, run_name=run_name, extra_artifacts=hydra_files, echo=echo)
        summary["overrides"] = list(hc.overrides.task)
        (out_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=2, default=str))
        print()
        print(summary_text(summary["models"], summary["meta"]))
        print(f"report: {summary['report_files'].get('report')}")
        if summary["run_id"]:
            print(f"MLflow run {summary['run_id']} in {summary['tracking']['uri']}   (open: {local_ui_hint(summary['tracking'])})")
            print(f"comparison: {final_comparison_url(summary)}")  # the models side by side (runs table, shared view)
            print(f"compare the evaluations: {final_compare_url(summary)}")
        return objective(summary["models"])

    return main


from hydra.experimental.callback import Callback  # noqa: E402  (Hydra is the CLI's own dependency)


class SweepCallback(Callback):
    """One MLflow run per Hydra sweep; each job's pipeline run nests under it (see module doc)."""

    def __init__(self) -> None:
        self.run_id: str | None = None
        self.tracker = None
        self._ended = False

    def on_multirun_start(self, config, **kwargs) -> None:
        from omegaconf import OmegaConf

        from pipelines.tracking import Tracker, resolve_tracking

        tracking_conf = OmegaConf.to_container(config.tracking, resolve=True)
        workdir = Path(OmegaConf.select(config, "workdir")).resolve()
        tracking = resolve_tracking(tracking_conf, workdir)
        if tracking is None:
            return
        self.tracker = Tracker(tracking)
        overrides = list(OmegaConf.select(config, "hydra.overrides.task") or [])
        self.run_id = self.tracker.start_run(f"sweep:{' '.join(overrides)}"[:240], tags={
            "moenerf.sweep_dir": str(OmegaConf.select(config, "hydra.sweep.dir")), "moenerf.kind": "sweep"})
        self.tracker.log_params(self.run_id, {"sweep.overrides": " ".join(overrides)})
        os.environ[SWEEP_RUN_ENV] = self.run_id
        atexit.register(self._abandon)  # a job that raises skips on_multirun_end: never leave it RUNNING

    def on_multirun_end(self, config, **kwargs) -> None:
        from omegaconf import OmegaConf

        from pipelines.sweep_report import write_sweep_report

        os.environ.pop(SWEEP_RUN_ENV, None)
        sweep_dir = Path(str(OmegaConf.select(config, "hydra.sweep.dir")))
        jobs = [json.loads(p.read_text()) for p in sorted(sweep_dir.glob(f"*/{SUMMARY_NAME}"), key=lambda p: p.parent.name)]
        files = write_sweep_report(jobs, sweep_dir) if jobs else {}
        if files:
            print(f"sweep report: {files['sweep_report']}")
        if self.tracker is not None and self.run_id:
            for path in files.values():
                self.tracker.log_artifact(self.run_id, path, "report")
            self.tracker.end_run(self.run_id, "FINISHED")
            self._ended = True

    def _abandon(self) -> None:
        if self.tracker is not None and self.run_id and not self._ended:
            with contextlib.suppress(Exception):
                self.tracker.end_run(self.run_id, "FAILED", "the sweep stopped before all its jobs finished")
            self._ended = True


if __name__ == "__main__":
    from pipelines.config.compose import force_free_form

    sys.argv[1:] = force_free_form(sys.argv[1:])  # moe.gate.kind=linear without Hydra's '+', as compose_config takes it
    _hydra_main()()
