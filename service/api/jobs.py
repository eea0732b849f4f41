"""Routes: jobs, sweeps, scenes.  Every route here needs a bearer token (see service.auth)."""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response, status

from service.api.schemas import (
    ErrorOut,
    JobList,
    JobOut,
    JobRequest,
    JobStateName,
    JobSummary,
    LogOut,
    MlflowOut,
    SceneList,
    SceneOut,
    StageOut,
    SweepOut,
    SweepRequest,
)
from service.auth import Principal, require_principal
from service.jobs import Conflict, IdempotencyConflict, Job, NotFound
from service.planning import RequestInvalid, fingerprint
from service.tracking import ui_link

router = APIRouter(dependencies=[Depends(require_principal)])
Caller = Annotated[Principal, Depends(require_principal)]
_IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,255}$")
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "missing or invalid bearer token"},
    404: {"model": ErrorOut, "description": "no such job for this token"},
    413: {"model": ErrorOut, "description": "request body too large"},
    422: {"model": ErrorOut, "description": "invalid request: the field and the reason"},
}


def _invalid(exc: RequestInvalid, where: str = "body") -> HTTPException:
    item = {"loc": [where, *exc.loc] if exc.loc else [where, exc.field], "msg": exc.reason,
            "type": "config_error", "field": exc.field}
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=[item])


def _idempotency_key(value: str | None) -> str | None:
    if value is None:
        return None
    if not _IDEMPOTENCY_KEY.match(value):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=[{
            "loc": ["header", "Idempotency-Key"], "msg": "must be 1-255 visible ASCII characters",
            "type": "value_error", "field": "Idempotency-Key"}])
    return value


# ---- rendering ------------------------------------------------------------------------------------


def _seconds(start, end) -> float | None:
    return (end - start).total_seconds() if start and end else None


def _progress(job: Job) -> dict[str, int]:
    counts = {"total": len(job.stages)}
    for stage in job.stages:
        counts[stage.state] = counts.get(stage.state, 0) + 1
    return counts


def _links(job: Job) -> dict[str, str]:
    return {"self": f"/jobs/{job.id}", "log": f"/jobs/{job.id}/log", "cancel": f"/jobs/{job.id}/cancel"}


def _redact_uri(uri: str) -> str:
    return re.sub(r"//[^/@]*@", "//***@", uri)


def job_out(request: Request, job: Job) -> JobOut:
    settings = request.app.state.settings
    exp = job.mlflow_experiment_id
    stages = []
    for st in job.stages:
        out = st.outputs or {}
        stages.append(StageOut(
            name=st.name, kind=st.kind, key=st.key, state=st.state, attempts=st.attempts, deps=list(st.deps),
            started_at=st.started_at, finished_at=st.finished_at, seconds=_seconds(st.started_at, st.finished_at),
            mlflow_run_id=st.mlflow_run_id, mlflow_url=ui_link(settings, exp, st.mlflow_run_id),
            cached=out.get("cached"), training=out.get("training") if isinstance(out.get("training"), dict) else None,
            error=st.error,
        ))
    uri = settings.tracking_uri
    hint = None if settings.ui_url else (f"mlflow ui --backend-store-uri {uri}" if uri.startswith("sqlite:") else None)
    mlflow = MlflowOut(tracking_uri=_redact_uri(uri), experiment_id=exp, parent_run_id=job.mlflow_parent_run_id,
                       parent_url=ui_link(settings, exp, job.mlflow_parent_run_id), ui_hint=hint)
    links = _links(job)
    if mlflow.parent_url:
        links["mlflow"] = mlflow.parent_url
    return JobOut(
        id=job.id, name=job.name, owner=job.owner_name, state=job.state, reason=job.reason, sweep_id=job.sweep_id,
        overrides=list(job.overrides), created_at=job.created_at, started_at=job.started_at,
        finished_at=job.finished_at, seconds=_seconds(job.started_at, job.finished_at), progress=_progress(job),
        stages=stages, mlflow=mlflow, results=job.results if job.state == "succeeded" else None, links=links,
    )


def job_summary(job: Job) -> JobSummary:
    return JobSummary(id=job.id, name=job.name, state=job.state, reason=job.reason, created_at=job.created_at,
                      progress=_progress(job), overrides=list(job.overrides), links=_links(job))


def _sweep_state(jobs: list[Job]) -> str:
    states = {j.state for j in jobs}
    for active in ("running", "queued"):
        if active in states:
            return active
    for final in ("failed", "cancelled"):
        if final in states:
            return final
    return "succeeded"


# ---- jobs -----------------------------------------------------------------------------------------


@router.post("/jobs", status_code=status.HTTP_202_ACCEPTED, response_model=JobOut, responses=ERRORS,
             summary="Submit a pipeline job")
def submit_job(
    body: JobRequest,
    request: Request,
    response: Response,
    caller: Caller,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=255)] = None,
) -> JobOut:
    """Validates the request by composing its Hydra config, stores the job and queues it.

    Answers ``202 Accepted`` with ``Location: /jobs/{id}``.  With an ``Idempotency-Key``
    header, a retry returns the job the first request created (same key, same body), and a
    different body under a used key is a 422."""
    ctx = request.app.state
    key = _idempotency_key(idempotency_key)
    data = body.model_dump(exclude_none=True)
    fp = fingerprint("job", data)
    try:
        replay = ctx.store.replay(caller.owner_hash, key, fp) if key else None
        if replay is None:
            try:
                new = ctx.planner.plan_job(data)
            except RequestInvalid as exc:
                raise _invalid(exc) from None
            replay = ctx.store.submit(owner_hash=caller.owner_hash, owner_name=caller.name, jobs=[new],
                                      idempotency_key=key, fingerprint=fp)
    except IdempotencyConflict:
        raise _invalid(RequestInvalid("Idempotency-Key", "was used before with a different request"), "header") from None
    if replay.created:
        ctx.dispatch_loop.wake()
    else:
        response.headers["Idempotent-Replayed"] = "true"
    job = ctx.store.get_job(replay.job_ids[0], caller.owner_hash)
    response.headers["Location"] = f"/jobs/{job.id}"
    return job_out(request, job)


@router.get("/jobs", response_model=JobList, responses=ERRORS, summary="List your jobs")
def list_jobs(
    request: Request,
    caller: Caller,
    state: JobStateName | None = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> JobList:
    rows, total = request.app.state.store.list_jobs(caller.owner_hash, state, limit, offset)
    return JobList(items=[job_summary(j) for j in rows], total=total, limit=limit, offset=offset)


def _get_job(request: Request, caller: Principal, job_id: str) -> Job:
    try:
        return request.app.state.store.get_job(job_id, caller.owner_hash)
    except NotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no such job") from None


@router.get("/jobs/{job_id}", response_model=JobOut, responses=ERRORS, summary="Get one job")
def get_job(job_id: str, request: Request, caller: Caller) -> JobOut:
    """State, stage-by-stage progress and timings, MLflow run ids and links, and the results
    table once the job succeeded."""
    return job_out(request, _get_job(request, caller, job_id))


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, responses={**ERRORS, 409: {"model": ErrorOut}},
             summary="Cancel a queued or running job")
def cancel_job(job_id: str, request: Request, caller: Caller) -> JobOut:
    ctx = request.app.state
    try:
        task_ids = ctx.store.cancel(job_id, caller.owner_hash, f"cancelled by {caller.name}")
    except NotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no such job") from None
    except Conflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    ctx.dispatcher.revoke(task_ids)
    return job_out(request, _get_job(request, caller, job_id))


@router.get("/jobs/{job_id}/log", response_model=LogOut, responses=ERRORS, summary="The last lines of a job's log")
def job_log(job_id: str, request: Request, caller: Caller,
            lines: Annotated[int, Query(ge=1, le=2000)] = 100) -> LogOut:
    job = _get_job(request, caller, job_id)
    rows = request.app.state.store.tail_logs(job.id, lines)
    return LogOut(job_id=job.id, lines=[f"[{r.stage}] {r.line}" if r.stage else r.line for r in rows])


# ---- sweeps ---------------------------------------------------------------------------------------


def sweep_out(sweep) -> SweepOut:
    jobs = list(sweep.jobs)
    return SweepOut(id=sweep.id, created_at=sweep.created_at, state=_sweep_state(jobs),
                    jobs=[job_summary(j) for j in jobs], links={"self": f"/sweeps/{sweep.id}"})


@router.post("/sweeps", status_code=status.HTTP_202_ACCEPTED, response_model=SweepOut, responses=ERRORS,
             summary="Submit a sweep (a grid of jobs)")
def submit_sweep(
    body: SweepRequest,
    request: Request,
    response: Response,
    caller: Caller,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=255)] = None,
) -> SweepOut:
    """Every point is validated before anything is stored: one bad point rejects the sweep."""
    ctx = request.app.state
    key = _idempotency_key(idempotency_key)
    data = body.model_dump(exclude_none=True)
    fp = fingerprint("sweep", data)
    try:
        replay = ctx.store.replay(caller.owner_hash, key, fp) if key else None
        if replay is None:
            try:
                jobs = ctx.planner.plan_sweep(data)
            except RequestInvalid as exc:
                raise _invalid(exc) from None
            replay = ctx.store.submit(owner_hash=caller.owner_hash, owner_name=caller.name, jobs=jobs,
                                      idempotency_key=key, fingerprint=fp, sweep_request=data)
    except IdempotencyConflict:
        raise _invalid(RequestInvalid("Idempotency-Key", "was used before with a different request"), "header") from None
    if replay.created:
        ctx.dispatch_loop.wake()
    else:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/sweeps/{replay.sweep_id}"
    return sweep_out(ctx.store.get_sweep(replay.sweep_id, caller.owner_hash))


@router.get("/sweeps/{sweep_id}", response_model=SweepOut, responses=ERRORS, summary="Get a sweep and its jobs")
def get_sweep(sweep_id: str, request: Request, caller: Caller) -> SweepOut:
    try:
        return sweep_out(request.app.state.store.get_sweep(sweep_id, caller.owner_hash))
    except NotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no such sweep") from None


# ---- scenes ---------------------------------------------------------------------------------------


@router.get("/scenes", response_model=SceneList, responses=ERRORS, summary="Scenes this server can use")
def list_scenes(request: Request) -> SceneList:
    ctx = request.app.state
    items = [SceneOut(name=s["option"], kind="simulated", description=s.get("description"), use=f"scene={s['option']}")
             for s in ctx.planner.builtin_scenes()]
    items += [SceneOut(name=d["name"], kind="dataset", use=f"dataset={d['name']}") for d in ctx.planner.datasets()]
    return SceneList(items=items, data_root_configured=ctx.settings.data_root is not None)
