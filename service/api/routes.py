"""Routes: jobs, sweeps, scenes.  Every route here needs a bearer token (see service.auth).

Reads are plain ``def`` (FastAPI's thread pool).  Submissions are planned and stored off
the event loop too, but in a queue of their own (:mod:`service.api.submit_queue`): first
come, first served, in batches, one batch at a time on SQLite.  Planning is CPU-bound
Python under one GIL, so forty pool threads planning at once only take turns (each answer
waits for all of them, and the GIL favours no one: the slowest waited several times the
mean) while their SQLite writes contend for the one write lock; in a queue each answer
waits for the submissions ahead of it only, and a batch of them is one transaction.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response, status
from fastapi.routing import APIRoute
from pydantic import ValidationError

from service.api.schemas import (
    ErrorOut,
    JobList,
    JobOut,
    JobRequest,
    JobStateName,
    LogOut,
    SceneList,
    SceneOut,
    SweepOut,
    SweepRequest,
    ValidationErrorOut,
)
from service.api.submit_queue import SubmitQueue
from service.api.views import job_out, job_summary, sweep_out
from service.auth import Principal, authenticate, require_principal
from service.limits import check_body
from service.planning import RequestInvalid, fingerprint
from service.store import Conflict, IdempotencyConflict, Job, NewSubmission, NotFound, Submission

router = APIRouter(dependencies=[Depends(require_principal)])
Caller = Annotated[Principal, Depends(require_principal)]
MAX_KEY_LENGTH = 255  # an Idempotency-Key's characters at most (FastAPI's header check and ours)
_IDEMPOTENCY_KEY = re.compile(rf"^[\x21-\x7e]{{1,{MAX_KEY_LENGTH}}}$")


def _error(description: str, example: Any, model: type = ErrorOut) -> dict[str, Any]:
    return {"model": model, "description": description,
            "content": {"application/json": {"example": {"detail": example}}}}


E401 = {401: _error("missing or invalid bearer token", "missing or invalid bearer token")}
E404_JOB = {404: _error("no such job for this token", "no such job")}
E404_SWEEP = {404: _error("no such sweep for this token", "no such sweep")}
E409 = {409: _error("it has already ended", "job is already succeeded")}
E413 = {413: _error("request body too large", "request body larger than 65536 bytes")}
E422 = {422: _error("invalid request: the field and the reason, before anything is queued",
                    [{"loc": ["body", "moe.num_experts"], "msg": "must be at most 64", "type": "config_error",
                      "field": "moe.num_experts"}], ValidationErrorOut)}
E422_QUERY = {422: _error("invalid query parameter", [{"loc": ["query", "limit"], "msg": "Input should be less than or "
                          "equal to 200", "type": "less_than_equal"}], ValidationErrorOut)}


def _printable(value):
    """A field or message as JSON can carry it: a lone surrogate the request put in a key is
    echoed as its escape (``\\ud800``), not a 500 while encoding the answer."""
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    return value


def _invalid(exc: RequestInvalid, where: str = "body") -> HTTPException:
    field = _printable(exc.field)
    item = {"loc": [where, *map(_printable, exc.loc)] if exc.loc else [where, field], "msg": _printable(exc.reason),
            "type": "config_error", "field": field}
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=[item])


def _idempotency_key(value: str | None) -> str | None:
    if value is None:
        return None
    if not _IDEMPOTENCY_KEY.match(value):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=[{
            "loc": ["header", "Idempotency-Key"], "msg": f"must be 1-{MAX_KEY_LENGTH} visible ASCII characters",
            "type": "value_error", "field": "Idempotency-Key"}])
    return value


@dataclass
class _Queued:
    """A submission in the queue: checked on the event loop, its plan sent ahead (``ticket``)."""

    request: Request
    caller: Principal
    kind: str  # "job" or "sweep"
    data: dict[str, Any]
    key: str | None
    ticket: Any


def submit_queue(db_url: str) -> SubmitQueue:
    """The submission queue: one writer on SQLite (one write lock anyway), a few on a server
    database, whose round trips overlap."""
    return SubmitQueue(_store_submissions, writers=1 if db_url.startswith("sqlite") else 4)


def _checked(request: Request, method: str, data: dict[str, Any]) -> Any:
    """On the event loop, as the request arrives: the body's depth and strings first
    (everything after may recurse or store them), then the plan is sent ahead to the plan
    server (``Planner.prefetch``; None in process), so it is ready, or nearly, when the
    submission's batch is stored.  An idempotent retry's plan is sent too (the server's
    cache answers it) and not used: only the queue's thread knows it is a retry."""
    try:
        check_body(data)
    except RequestInvalid as exc:
        raise _invalid(exc) from None
    return request.app.state.planner.prefetch(method, data)


def _store_submissions(batch: list[_Queued]) -> list[Any]:
    """One batch of the queue, in its worker thread, in order: each submission's answer (a
    Response) or the exception its request raises.  First every Idempotency-Key's earlier
    submission, in one read (a retry is never planned); then the plans of the new ones (a
    refused one is its own 422); then the new ones in one transaction
    (``JobStore.submit_many``: a refused one is rolled back alone); the runner is told about
    new work once."""
    ctx = batch[0].request.app.state
    prints = [fingerprint(q.kind, q.data) for q in batch]
    outcomes: list[Any] = ctx.store.replays([(q.caller.owner_hash, q.key, fp) if q.key else None
                                             for q, fp in zip(batch, prints)])
    new: list[tuple[int, NewSubmission]] = []
    for index, (q, fp) in enumerate(zip(batch, prints)):
        if outcomes[index] is not None:
            continue
        try:
            jobs = ctx.planner.resolve("plan_sweep" if q.kind == "sweep" else "plan_job", q.data, q.ticket)
        except Exception as exc:  # noqa: BLE001 - this request's 422 (RequestInvalid) or 500, no other's
            outcomes[index] = exc
            continue
        new.append((index, NewSubmission(owner_hash=q.caller.owner_hash, owner_name=q.caller.name, jobs=jobs,
                                         idempotency_key=q.key, fingerprint=fp,
                                         sweep_request=q.data if q.kind == "sweep" else None)))
    if new:
        for (index, _), outcome in zip(new, ctx.store.submit_many([sub for _, sub in new])):
            outcomes[index] = outcome
    if any(isinstance(outcome, Submission) and outcome.created for outcome in outcomes):
        ctx.runner.submitted()
    return [_answer(q, outcome) for q, outcome in zip(batch, outcomes)]


def _answer(q: _Queued, outcome: Any) -> Any:
    """A stored submission's answer: ``202 Accepted``, the job or sweep as JSON, serialised
    once by pydantic (in the queue's thread, not on the event loop: returned as a model,
    FastAPI would dump it, validate the dump against the response model and serialise it
    again, ~1 ms a job).  A refusal or error: the exception its request raises."""
    if isinstance(outcome, RequestInvalid):
        return _invalid(outcome)
    if isinstance(outcome, IdempotencyConflict):
        return _invalid(RequestInvalid("Idempotency-Key", "was used before with a different request"), "header")
    if isinstance(outcome, Exception):
        return outcome
    try:
        store = q.request.app.state.store
        headers = {} if outcome.created else {"Idempotent-Replayed": "true"}
        if q.kind == "sweep":
            headers["Location"] = f"/sweeps/{outcome.sweep_id}"
            model = sweep_out(store.get_sweep(outcome.sweep_id, q.caller.owner_hash))
        else:
            # a new job's records came back from the insert; a replayed one is read (as plain records too)
            job = outcome.jobs[0] if outcome.jobs else store.get_job_record(outcome.job_ids[0], q.caller.owner_hash)
            headers["Location"] = f"/jobs/{job.id}"
            model = job_out(q.request, job)
        return Response(model.model_dump_json(), status_code=status.HTTP_202_ACCEPTED, media_type="application/json",
                        headers=headers)
    except Exception as exc:  # noqa: BLE001 - this request's 500, no other's
        return exc


class _PlainSubmitRoute(APIRoute):
    """``POST /jobs``: a plain request -- a valid bearer token, at most one Idempotency-Key of
    at most 255 characters, a ``Content-Type: application/json`` body that the schema takes --
    goes straight to the endpoint; any other takes FastAPI's own handler, which answers it
    as before (the 401, the 422 naming the field).  The route, its parameters and so the
    OpenAPI document are FastAPI's.  FastAPI's dependency solving and parameter handling
    were about a third of the event loop's CPU per submission (cProfile, 2026-12-23); the
    shortcut does what they do for a plain request: the token's check, the header's, the
    body's JSON and its validation by the schema."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        framework = super().get_route_handler()
        endpoint = self.endpoint

        async def handler(request: Request) -> Response:
            plain = await _plain_submission(request)
            if plain is None:
                return await framework(request)
            return await endpoint(**plain)

        return handler


async def _plain_submission(request: Request) -> dict[str, Any] | None:
    """``submit_job``'s arguments from a plain request (:class:`_PlainSubmitRoute`), else None."""
    if request.app.dependency_overrides:
        return None
    caller = authenticate(request)
    keys = request.headers.getlist("idempotency-key")
    if caller is None or len(keys) > 1 or (keys and len(keys[0]) > MAX_KEY_LENGTH):
        return None
    if request.headers.get("content-type") != "application/json":
        return None
    try:
        body = JobRequest.model_validate(json.loads(await request.body()))
    except (ValueError, ValidationError):  # not JSON (JSONDecodeError, UnicodeDecodeError), or refused
        return None
    return {"body": body, "request": request, "caller": caller, "idempotency_key": keys[0] if keys else None}


# ---- jobs -----------------------------------------------------------------------------------------


async def submit_job(
    body: JobRequest,
    request: Request,
    caller: Caller,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=MAX_KEY_LENGTH)] = None,
) -> Response:
    """Validates the request by composing its Hydra config, stores the job and queues it.

    Answers ``202 Accepted`` with ``Location: /jobs/{id}``.  With an ``Idempotency-Key``
    header, a retry returns the job the first request created (same key, same body), and a
    different body under a used key is a 422."""
    key = _idempotency_key(idempotency_key)
    data = body.model_dump(exclude_none=True)
    ticket = _checked(request, "plan_job", data)
    return await request.app.state.submit_queue.put(_Queued(request, caller, "job", data, key, ticket))


router.add_api_route("/jobs", submit_job, methods=["POST"], status_code=status.HTTP_202_ACCEPTED, response_model=JobOut,
                     responses={**E401, **E413, **E422}, summary="Submit a pipeline job",
                     route_class_override=_PlainSubmitRoute)


@router.get("/jobs", response_model=JobList, responses={**E401, **E422_QUERY}, summary="List your jobs")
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


@router.get("/jobs/{job_id}", response_model=JobOut, responses={**E401, **E404_JOB}, summary="Get one job")
def get_job(job_id: str, request: Request, caller: Caller) -> JobOut:
    """State, stage-by-stage progress and timings, MLflow run ids and links, and the results
    table once the job succeeded."""
    return job_out(request, _get_job(request, caller, job_id))


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, responses={**E401, **E404_JOB, **E409},
             summary="Cancel a queued or running job")
def cancel_job(job_id: str, request: Request, caller: Caller) -> JobOut:
    """The job and its open stages end ``cancelled`` now; a running stage is interrupted
    within a few seconds and every MLflow run of the job ends KILLED."""
    ctx = request.app.state
    try:
        task_ids = ctx.store.cancel(job_id, caller.owner_hash, f"cancelled by {caller.name}")
    except NotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no such job") from None
    except Conflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    ctx.runner.cancelled(job_id, task_ids)
    return job_out(request, _get_job(request, caller, job_id))


@router.get("/jobs/{job_id}/log", response_model=LogOut, responses={**E401, **E404_JOB, **E422_QUERY},
            summary="The last lines of a job's log")
def job_log(job_id: str, request: Request, caller: Caller,
            lines: Annotated[int, Query(ge=1, le=2000)] = 100) -> LogOut:
    job = _get_job(request, caller, job_id)
    rows = request.app.state.store.tail_logs(job.id, lines)
    return LogOut(job_id=job.id, lines=[f"[{r.stage}] {r.line}" if r.stage else r.line for r in rows])


# ---- sweeps ---------------------------------------------------------------------------------------


@router.post("/sweeps", status_code=status.HTTP_202_ACCEPTED, response_model=SweepOut,
             responses={**E401, **E413, **E422}, summary="Submit a sweep (a grid of jobs)")
async def submit_sweep(
    body: SweepRequest,
    request: Request,
    caller: Caller,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=MAX_KEY_LENGTH)] = None,
) -> Response:
    """Its size is checked first (at most ``MOENERF_MAX_SWEEP_JOBS`` points), then every point
    is validated before anything is stored: one bad point rejects the sweep."""
    key = _idempotency_key(idempotency_key)
    data = body.model_dump(exclude_none=True)
    ticket = _checked(request, "plan_sweep", data)
    return await request.app.state.submit_queue.put(_Queued(request, caller, "sweep", data, key, ticket))


@router.get("/sweeps/{sweep_id}", response_model=SweepOut, responses={**E401, **E404_SWEEP},
            summary="Get a sweep and its jobs")
def get_sweep(sweep_id: str, request: Request, caller: Caller) -> SweepOut:
    try:
        return sweep_out(request.app.state.store.get_sweep(sweep_id, caller.owner_hash))
    except NotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no such sweep") from None


@router.post("/sweeps/{sweep_id}/cancel", response_model=SweepOut,
             responses={**E401, **E404_SWEEP, 409: _error("every job of the sweep has ended",
                                                          "every job of the sweep has already ended")},
             summary="Cancel every queued or running job of a sweep")
def cancel_sweep(sweep_id: str, request: Request, caller: Caller) -> SweepOut:
    ctx = request.app.state
    try:
        job_ids, task_ids = ctx.store.cancel_sweep(sweep_id, caller.owner_hash, f"sweep cancelled by {caller.name}")
    except NotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no such sweep") from None
    except Conflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    for index, job_id in enumerate(job_ids):
        ctx.runner.cancelled(job_id, task_ids if index == 0 else [])
    return sweep_out(ctx.store.get_sweep(sweep_id, caller.owner_hash))


# ---- scenes ---------------------------------------------------------------------------------------


@router.get("/scenes", response_model=SceneList, responses=E401, summary="Scenes this server can use")
def list_scenes(request: Request) -> SceneList:
    ctx = request.app.state
    items = [SceneOut(name=s["option"], kind="simulated", description=s.get("description"), use=f"scene={s['option']}")
             for s in ctx.planner.builtin_scenes()]
    items += [SceneOut(name=d["name"], kind="dataset", use=f"dataset={d['name']}") for d in ctx.planner.datasets()]
    return SceneList(items=items, data_root_configured=ctx.settings.data_root is not None)
