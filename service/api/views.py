"""Job and sweep records as the API shows them (no absolute server path in them)."""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

from fastapi import Request

from service.api.schemas import JobOut, JobSummary, MlflowOut, StageOut, StageProgress, SweepOut
from service.settings import Settings
from service.store import Job, Sweep


def _seconds(start, end) -> float | None:
    return (end - start).total_seconds() if start and end else None


def progress(job: Job) -> dict[str, int]:
    counts = {"total": len(job.stages)}
    for stage in job.stages:
        counts[stage.state] = counts.get(stage.state, 0) + 1
    return counts


def _stage_progress(live: dict | None) -> StageProgress | None:
    if not live:
        return None
    try:
        return StageProgress(**{k: live.get(k) for k in StageProgress.model_fields})
    except ValueError:  # written by another version of the worker
        return None


def _links(job: Job) -> dict[str, str]:
    return {"self": f"/jobs/{job.id}", "log": f"/jobs/{job.id}/log", "cancel": f"/jobs/{job.id}/cancel"}


def ui_link(base: str | None, experiment_id: str | None, run_id: str | None) -> str | None:
    """The MLflow UI's page of a run; ``base``: ``Settings.ui_url`` (None: the store has no UI)."""
    if not (base and experiment_id and run_id):
        return None
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}"


def redact_uri(uri: str) -> str:
    return re.sub(r"//[^/@]*@", "//***@", uri)


def shown_uri(settings: Settings, uri: str) -> str:
    """A SQLite store's URI relative to the server's current folder when it lies inside it
    (what ``mlflow ui`` run there takes); credentials masked."""
    return _shown_uri(uri, os.getcwd(), settings.state_dir)


@functools.lru_cache(maxsize=64)  # every answer shows it: the path arithmetic once per uri and folder
def _shown_uri(uri: str, cwd: str, state_dir: Path) -> str:
    if uri.startswith("sqlite:///"):
        path = Path(uri[len("sqlite:///"):])
        try:
            return f"sqlite:///{path.relative_to(Path(cwd))}"
        except ValueError:
            return f"sqlite:///<state>/{path.name}" if path.parent == state_dir else "sqlite:///<server path>"
    return redact_uri(uri)


def job_out(request: Request, job: Job) -> JobOut:
    settings = request.app.state.settings
    base = settings.ui_url  # once: a property that builds the tracking URI's path, and a link per stage
    exp = job.mlflow_experiment_id
    stages = []
    for st in job.stages:
        out = st.outputs or {}
        live = out.get("progress") if st.state == "running" and isinstance(out.get("progress"), dict) else None
        stages.append(StageOut(
            name=st.name, kind=st.kind, key=st.key, state=st.state, attempts=st.attempts, deps=list(st.deps),
            started_at=st.started_at, finished_at=st.finished_at, seconds=_seconds(st.started_at, st.finished_at),
            mlflow_run_id=st.mlflow_run_id, mlflow_url=ui_link(base, exp, st.mlflow_run_id),
            cached=out.get("cached"), training=out.get("training") if isinstance(out.get("training"), dict) else None,
            progress=_stage_progress(live), error=st.error,
        ))
    uri = shown_uri(settings, settings.tracking_uri)
    hint = None if base else (f"mlflow ui --backend-store-uri {uri}" if uri.startswith("sqlite:") else None)
    mlflow = MlflowOut(tracking_uri=uri, experiment_id=exp, parent_run_id=job.mlflow_parent_run_id,
                       parent_url=ui_link(base, exp, job.mlflow_parent_run_id), ui_hint=hint)
    links = _links(job)
    if mlflow.parent_url:
        links["mlflow"] = mlflow.parent_url
    return JobOut(
        id=job.id, name=job.name, owner=job.owner_name, state=job.state, reason=job.reason, sweep_id=job.sweep_id,
        overrides=list(job.overrides), created_at=job.created_at, started_at=job.started_at,
        finished_at=job.finished_at, seconds=_seconds(job.started_at, job.finished_at), progress=progress(job),
        stages=stages, mlflow=mlflow, results=job.results if job.state == "succeeded" else None, links=links,
    )


def job_summary(job: Job) -> JobSummary:
    return JobSummary(id=job.id, name=job.name, state=job.state, reason=job.reason, created_at=job.created_at,
                      progress=progress(job), overrides=list(job.overrides), links=_links(job))


def sweep_state(jobs: list[Job]) -> str:
    states = {j.state for j in jobs}
    for active in ("running", "queued"):
        if active in states:
            return active
    for final in ("failed", "cancelled"):
        if final in states:
            return final
    return "succeeded"


def sweep_out(sweep: Sweep) -> SweepOut:
    jobs = list(sweep.jobs)
    return SweepOut(id=sweep.id, created_at=sweep.created_at, state=sweep_state(jobs),
                    jobs=[job_summary(j) for j in jobs],
                    links={"self": f"/sweeps/{sweep.id}", "cancel": f"/sweeps/{sweep.id}/cancel"})
