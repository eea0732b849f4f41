"""MLflow from the service's side: one parent run per job, the runs' UI links, the results.

Workers create a job's parent run (through ``pipelines.tracking.Tracker``) when its first
stage starts and hand its id to every stage as ``tracking["parent_run_id"]``; the stage
runs nest under it.  The API only builds links from ids stored in the job row, so it never
imports mlflow.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from service.jobs import Job, JobStore
from service.settings import Settings

log = logging.getLogger(__name__)

JOB_TAG = "moenerf.job_id"
SWEEP_TAG = "moenerf.sweep_id"
RUN_STATUS = {"succeeded": "FINISHED", "failed": "FAILED", "cancelled": "KILLED"}


def base_tracking(settings: Settings, experiment: str | None = None) -> dict[str, Any]:
    from pipelines.tracking import resolve_tracking

    uri = settings.tracking_uri
    artifacts = None
    if not uri.startswith(("http://", "https://")):
        # A database store (no server) keeps artifacts in the state folder, not in the
        # worker's current folder; a server proxies them itself (--serve-artifacts).
        artifacts = (settings.state_dir / "mlartifacts").as_uri()
    conf = {"enabled": True, "uri": uri, "experiment": experiment or "moenerf",
            "artifact_location": artifacts, "log_checkpoints": True}
    tracking = resolve_tracking(conf, settings.work_root)
    assert tracking is not None
    return tracking


def tracking_dict(settings: Settings, store: JobStore, job_id: str) -> dict[str, Any]:
    """The tracking dict for a stage of ``job_id``, creating the job's parent run if needed."""
    from pipelines.config import flatten
    from pipelines.tracking import Tracker

    job = store.get_job(job_id)
    conf = (job.config or {}).get("tracking") or {}
    tracking = base_tracking(settings, conf.get("experiment"))
    tracking["log_checkpoints"] = bool(conf.get("log_checkpoints", True))
    parent = job.mlflow_parent_run_id
    if parent is None:
        tracker = Tracker(tracking)
        name = job.name or (job.config or {}).get("name") or f"job-{job.id[:8]}"
        sweep_run = _sweep_run(tracker, store, job) if job.sweep_id else None
        run_id = tracker.start_run(f"pipeline:{name}", parent_run_id=sweep_run,
                                   tags={JOB_TAG: job.id, "moenerf.owner": job.owner_name,
                                         **({SWEEP_TAG: job.sweep_id} if job.sweep_id else {})})
        parent = store.set_parent_run(job.id, run_id, tracker.experiment_id)
        if parent != run_id:  # another stage of this job created one first
            tracker.end_run(run_id, "KILLED", "duplicate parent run")
        else:
            tracker.log_params(run_id, flatten({k: v for k, v in (job.config or {}).items() if k != "tracking"}))
    tracking["parent_run_id"] = parent
    tracking["tags"] = {JOB_TAG: job.id}
    return tracking


def _sweep_run(tracker: Any, store: JobStore, job: Job) -> str:
    """The MLflow run of the job's sweep (one per sweep; its jobs' pipeline runs nest under it)."""
    run_id, _ = store.sweep_run(job.sweep_id)
    if run_id:
        return run_id
    mine = tracker.start_run(f"sweep:{job.sweep_id[:8]}", tags={SWEEP_TAG: job.sweep_id, "moenerf.owner": job.owner_name})
    winner = store.set_sweep_run(job.sweep_id, mine)
    if winner != mine:  # another job of the sweep created it first
        tracker.end_run(mine, "KILLED", "duplicate sweep run")
    return winner


def end_parent_run(settings: Settings, store: JobStore, job: Job) -> None:
    """End the job's parent run with the job's final state (no-op while it is active), and
    the sweep's run once every job of the sweep has ended."""
    status = RUN_STATUS.get(job.state)
    if status is None or not job.mlflow_parent_run_id:
        return
    from pipelines.tracking import Tracker

    conf = (job.config or {}).get("tracking") or {}
    tracker = Tracker(base_tracking(settings, conf.get("experiment")))
    tracker.end_run(job.mlflow_parent_run_id, status, job.reason if status != "FINISHED" else None)
    if job.sweep_id:
        sweep_run, states = store.sweep_run(job.sweep_id)
        if sweep_run and states and all(st in RUN_STATUS for st in states):
            tracker.end_run(sweep_run, "FINISHED" if all(st == "succeeded" for st in states) else "FAILED")


def ui_link(settings: Settings, experiment_id: str | None, run_id: str | None) -> str | None:
    base = settings.ui_url
    if not (base and experiment_id and run_id):
        return None
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}"


def collect_results(job: Job) -> dict[str, Any]:
    """The results table of a finished job: the report's rows, else each evaluation's metrics."""
    by_kind: dict[str, list] = {}
    for stage in job.stages:
        by_kind.setdefault(stage.kind, []).append(stage)
    report = next((st.outputs for st in by_kind.get("report", []) if st.outputs), None)
    rows: list[dict[str, Any]] = []
    if report and isinstance(report.get("models"), list):
        for model in report["models"]:
            if isinstance(model, dict):
                rows.append({k: v for k, v in model.items() if isinstance(v, (str, int, float, bool, type(None)))})
    else:
        for stage in by_kind.get("evaluate", []):
            out = stage.outputs or {}
            rows.append({"model": out.get("model", stage.name), **(out.get("metrics") or {})})
    files = {}
    if report:
        files = {k: v for k, v in (report.get("files") or {}).items() if isinstance(v, str)}
    return {"table": rows, "report_files": files}


def workdir_path(settings: Settings, relative: str) -> Path:
    p = Path(relative)
    return p if p.is_absolute() else settings.work_root / p
