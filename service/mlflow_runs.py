"""A job's MLflow record: the same one the CLI leaves, made by the same code.

The pipeline run of a job is opened by ``pipelines.run.start_pipeline_run`` (tags, the
flattened config as params, ``plan.json`` and ``config.json``) when its first stage starts,
and closed by ``pipelines.run.finish_pipeline_run`` (``psnr/<model>``-style metrics, the
report's files; FAILED or KILLED with the reason) when the job ends, with the stage tags of
``pipelines.run.record_stage``.  The service adds only its own tags (job id, owner, sweep
id) and nests a sweep's jobs under one run per sweep.  Runs in processes that may import
mlflow (stage processes, Celery workers); the API never does.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

from service.settings import Settings
from service.store import Job, JobStore

log = logging.getLogger(__name__)

JOB_TAG = "moenerf.job_id"
OWNER_TAG = "moenerf.owner"
SWEEP_TAG = "moenerf.sweep_id"
SERVICE_TAGS = (JOB_TAG, OWNER_TAG, SWEEP_TAG)  # what a REST job's run has on top of a CLI run's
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


def job_tracking(settings: Settings, job: Job) -> dict[str, Any]:
    conf = (job.config or {}).get("tracking") or {}
    tracking = base_tracking(settings, conf.get("experiment"))
    tracking["log_checkpoints"] = bool(conf.get("log_checkpoints", True))
    return tracking


def job_plan(job: Job):
    """The plan the job was submitted with (its stage specs and the plan's meta)."""
    from pipelines.graph import Plan

    return Plan.from_dict({"stages": [dict(st.spec) for st in job.stages], "meta": dict(job.plan_meta or {})})


def stage_tracking(settings: Settings, store: JobStore, job_id: str) -> dict[str, Any]:
    """The tracking dict for a stage of ``job_id``, opening the job's pipeline run if needed."""
    job = store.get_job(job_id)
    tracking = job_tracking(settings, job)
    parent = job.mlflow_parent_run_id or open_pipeline_run(settings, store, job, tracking)
    return {**tracking, "parent_run_id": parent, "tags": {JOB_TAG: job.id}}


def open_pipeline_run(settings: Settings, store: JobStore, job: Job, tracking: dict[str, Any]) -> str:
    from pipelines.run import start_pipeline_run
    from pipelines.tracking import Tracker

    tracker = Tracker(tracking)
    plan = job_plan(job)
    name = job.name or plan.meta.get("name") or f"job-{job.id[:8]}"
    sweep_run = _sweep_run(tracker, store, job) if job.sweep_id else None
    run_id = start_pipeline_run(dict(job.config), plan, tracking, parent_run_id=sweep_run, run_name=f"pipeline:{name}")
    assert run_id is not None
    tracker.set_tags(run_id, {JOB_TAG: job.id, OWNER_TAG: job.owner_name, **({SWEEP_TAG: job.sweep_id} if job.sweep_id else {})})
    winner = store.set_parent_run(job.id, run_id, tracker.experiment_id)
    if winner != run_id:  # another stage of this job opened one first
        tracker.end_run(run_id, "KILLED", "duplicate pipeline run")
    return winner


def _sweep_run(tracker: Any, store: JobStore, job: Job) -> str:
    """The MLflow run of the job's sweep (one per sweep; its jobs' pipeline runs nest under it)."""
    run_id, _ = store.sweep_run(job.sweep_id)
    if run_id:
        return run_id
    mine = tracker.start_run(f"sweep:{job.sweep_id[:8]}", tags={SWEEP_TAG: job.sweep_id, OWNER_TAG: job.owner_name})
    winner = store.set_sweep_run(job.sweep_id, mine)
    if winner != mine:  # another job of the sweep created it first
        tracker.end_run(mine, "KILLED", "duplicate sweep run")
    return winner


class JobCancelled(KeyboardInterrupt):
    """What ``finish_pipeline_run`` is told for a cancelled job: it ends the run KILLED."""


def close_job_runs(settings: Settings, store: JobStore, job_id: str) -> bool:
    """End the runs of an ended job: its pipeline run with the job's final state (metrics and
    report on success), every stage run of it still RUNNING (KILLED), and the sweep's run once
    every job of the sweep has ended.  No-op (False) while the job is active."""
    job = store.get_job(job_id)
    status = RUN_STATUS.get(job.state)
    if status is None:
        return False
    if job.mlflow_parent_run_id:
        from pipelines.run import finish_pipeline_run, record_stage
        from pipelines.tracking import Tracker

        tracking = job_tracking(settings, job)
        tracker = Tracker(tracking)
        run_id = job.mlflow_parent_run_id
        outputs = {st.name: dict(st.outputs or {}) for st in job.stages if st.state == "succeeded"}
        for name, out in outputs.items():
            with contextlib.suppress(Exception):
                record_stage(tracking, run_id, name, out)
        for child in tracker.children(run_id):
            if child.info.status == "RUNNING":  # a stage process killed before it could end its run
                tracker.end_run(child.info.run_id, status if status != "FINISHED" else "FAILED",
                                job.reason or "the job ended while this stage was running")
        seconds = (job.finished_at - job.started_at).total_seconds() if job.started_at and job.finished_at else None
        if status == "FINISHED":
            finish_pipeline_run(tracking, run_id, settings.work_root, outputs, seconds=seconds)
        elif status == "KILLED":
            finish_pipeline_run(tracking, run_id, settings.work_root, outputs, error=JobCancelled(job.reason or "cancelled"))
        else:
            finish_pipeline_run(tracking, run_id, settings.work_root, outputs, error=job.reason or "failed")
        if job.sweep_id:
            sweep_run, states = store.sweep_run(job.sweep_id)
            if sweep_run and states and all(st in RUN_STATUS for st in states):
                tracker.end_run(sweep_run, "FINISHED" if all(st == "succeeded" for st in states) else "FAILED")
    store.mark_closed(job_id)
    return True


def close_quietly(settings: Settings, store: JobStore, job_id: str) -> None:
    if not settings.tracking_enabled:
        return
    try:
        close_job_runs(settings, store, job_id)
    except Exception:  # noqa: BLE001 - tracking is secondary to the job row
        log.warning("could not end the MLflow runs of job %s", job_id, exc_info=True)
