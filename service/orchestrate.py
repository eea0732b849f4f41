"""The stage graph on Celery, and the API side of dispatching it.

A plan's stages fall into waves (``Plan.levels``: each wave depends only on earlier ones):
the scene, then the M expert pretrainings (parallel), then the finetunes and the
extended baseline (fan-in: each needs every expert), then the evaluations, then the report.
Each wave of several stages becomes a chord (a group of stage tasks whose body is a cheap
barrier task); the waves are chained::

    scene | chord([pretrain/expert0, pretrain/expert1, ...], barrier) | chord([finetune/top1, ...], barrier)
          | ... | report | finalize

Every task is immutable (``.si``): a stage reads its inputs' outputs from the stage rows
in the job database, not from Celery results, so a stage that depends on two waves back
needs nothing special, and a redelivered or re-dispatched task sees the latest state.
Every task carries ``on_job_error`` as its errback, which marks the job failed (a chord
whose header fails never runs its body, and the errback is what tells the job row).

Task ids are deterministic (``moenerf:<job>:<round>:<stage>``) and stored on the stage rows,
so cancelling can revoke them.  ``round`` is bumped when a job is re-dispatched (the
embedded broker loses messages a dead worker held): tasks of older rounds are dropped.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import Any, Protocol

log = logging.getLogger(__name__)

RUN_STAGE = "moenerf.run_stage"
BARRIER = "moenerf.barrier"
FINALIZE = "moenerf.finalize"
ON_ERROR = "moenerf.on_job_error"
CLOSE = "moenerf.close_job"


def waves(stages: Sequence[tuple[str, Sequence[str]]]) -> list[list[str]]:
    """Group ``(name, deps)`` pairs (in dependency order) into waves of independent stages."""
    depth: dict[str, int] = {}
    for name, deps in stages:
        unknown = [d for d in deps if d not in depth]
        if unknown:
            raise ValueError(f"stage {name!r} depends on {unknown[0]!r}, which is not an earlier stage")
        depth[name] = 1 + max((depth[d] for d in deps), default=-1)
    out: list[list[str]] = [[] for _ in range(max(depth.values(), default=-1) + 1)]
    for name, _ in stages:
        out[depth[name]].append(name)
    return out


def task_id(job_id: str, round_: int, part: str) -> str:
    return f"moenerf:{job_id}:{round_}:{part}"


def build_canvas(app: Any, job_id: str, round_: int, stages: Sequence[tuple[str, Sequence[str]]]):
    """The Celery canvas running one job's stages; returns ``(signature, {stage: task_id})``."""
    from celery import chain, chord

    from service.settings import CONTROL_QUEUE, STAGE_QUEUE

    errback = app.signature(ON_ERROR, kwargs={"job_id": job_id, "round_": round_}, queue=CONTROL_QUEUE)
    ids: dict[str, str] = {}

    def stage_sig(name: str):
        ids[name] = task_id(job_id, round_, name)
        sig = app.signature(RUN_STAGE, args=(job_id, name, round_), immutable=True, queue=STAGE_QUEUE, task_id=ids[name])
        sig.link_error(errback)
        return sig

    parts = []
    for index, wave in enumerate(waves(stages)):
        if len(wave) == 1:
            parts.append(stage_sig(wave[0]))
            continue
        barrier = app.signature(BARRIER, args=(job_id, round_, index, list(wave)), immutable=True, queue=CONTROL_QUEUE,
                                task_id=task_id(job_id, round_, f"barrier{index}"))
        barrier.link_error(errback)
        parts.append(chord([stage_sig(name) for name in wave], barrier))
    final = app.signature(FINALIZE, args=(job_id, round_), immutable=True, queue=CONTROL_QUEUE,
                          task_id=task_id(job_id, round_, "finalize"))
    final.link_error(errback)
    parts.append(final)
    return chain(*parts), ids


class Dispatcher(Protocol):
    def dispatch(self, job_id: str, round_: int, stages: Sequence[tuple[str, Sequence[str]]]) -> dict[str, str]: ...

    def revoke(self, task_ids: Sequence[str]) -> None: ...

    def close(self, job_id: str) -> None: ...


class CeleryDispatcher:
    """Publishes a job's canvas to the broker."""

    def __init__(self, app: Any):
        self.app = app

    def dispatch(self, job_id: str, round_: int, stages: Sequence[tuple[str, Sequence[str]]]) -> dict[str, str]:
        canvas, ids = build_canvas(self.app, job_id, round_, stages)
        canvas.apply_async()
        return ids

    def revoke(self, task_ids: Sequence[str]) -> None:
        # Best effort: drops queued messages on live workers.  A running stage stops through
        # its own heartbeat, which sees the job cancelled (works on every broker; the
        # broker).
        if not task_ids:
            return
        try:
            self.app.control.revoke(list(task_ids))
        except Exception as exc:  # noqa: BLE001 - the broker may not support broadcast
            log.info("revoke not delivered (%s); running stages stop through their heartbeat", type(exc).__name__)

    def close(self, job_id: str) -> None:
        """Have a worker end the MLflow runs of a job that ended without a stage running
        (a job cancelled while queued, or between stages)."""
        from service.settings import CONTROL_QUEUE

        try:
            self.app.send_task(CLOSE, args=(job_id,), queue=CONTROL_QUEUE)
        except Exception as exc:  # noqa: BLE001 - the job row is right; its runs stay open
            log.warning("could not ask a worker to end the MLflow runs of job %s (%s)", job_id, type(exc).__name__)


class DispatchLoop:
    """The API's outbox worker: publishes committed-but-undispatched jobs.

    A submission commits its job row first and returns 202; this thread then publishes it.
    A broker outage therefore delays jobs instead of losing them (they stay queued and are
    retried every ``poll_seconds``), and a job committed by an API that crashed before
    publishing is published by the next one.  Claims are leases in the job row, so several
    API replicas can run this loop at once.
    """

    def __init__(self, store: Any, dispatcher: Dispatcher, poll_seconds: float = 5.0):
        self.store = store
        self.dispatcher = dispatcher
        self.poll_seconds = poll_seconds
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.passes = 0  # completed sweeps (tests wait on it instead of sleeping)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="moenerf-dispatch", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def wake(self) -> None:
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            try:
                self.run_once()
            except Exception:  # noqa: BLE001 - keep the loop alive through DB/broker outages
                log.exception("dispatch sweep failed; retrying in %.0f s", self.poll_seconds)
            self.passes += 1
            self._wake.wait(self.poll_seconds)

    def run_once(self) -> int:
        published = 0
        for job_id, round_ in self.store.claim_undispatched():
            if self._stop.is_set():
                break
            job = self.store.get_job(job_id)
            stages = [(st.name, list(st.deps)) for st in job.stages]
            try:
                ids = self.dispatcher.dispatch(job_id, round_, stages)
            except Exception as exc:  # noqa: BLE001 - broker down: leave it queued, retry later
                log.warning("could not publish job %s (%s: %s); will retry", job_id, type(exc).__name__, exc)
                self.store.release_claim(job_id)
                break
            self.store.mark_dispatched(job_id, round_, ids)
            published += 1
        return published
