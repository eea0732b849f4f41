"""Celery app and tasks (the stack mode): a worker runs one pipeline stage per task.

Start a worker::

    celery -A service.worker worker -Q moenerf.stages,moenerf.control --concurrency=1 -O fair

Settings for hours-long stages (see docs/service.md): late acks with requeue when the pool
process dies, prefetch 1, a Redis visibility timeout above the longest stage, a fresh
process per task.  Redelivery is bounded by the stage row's attempt counter, not by the
broker (which has none).  Two copies of one stage never run at once: a stage takes a
lease on its key in the job database (renewed by a heartbeat) before starting; a second
copy retries later and then finds the first one's result (the pipelines' stage cache).
The stage itself runs in :func:`service.execution.execute_stage`, shared with the
embedded mode's stage processes.

Fork safety: this module imports neither torch nor pipelines, and opens no database
connection before the pool forks; each pool process opens its own connections.  When the
worker starts (``worker_init``, in its main process, before the pool forks) it imports
what every stage imports (:func:`service.stage_process.preload`: torch, MLflow, the
pipelines; no torch op, no connection), so that a fresh pool process -- one per stage,
``worker_max_tasks_per_child=1`` -- does not pay 6-7 CPU s of imports before it trains.
"""

from __future__ import annotations

import logging
import os
import socket
from typing import Any

from celery import Celery, signals
from celery.exceptions import Ignore
from kombu import Queue

from moenerf.text import exception_line
from service.execution import RedactSecrets, StageRunner, execute_stage, load_runner
from service.orchestrate import BARRIER, CLOSE, FINALIZE, ON_ERROR, RUN_STAGE
from service.results import collect_results
from service.settings import CONTROL_QUEUE, STAGE_QUEUE, Settings, load_settings
from service.store import JobStore

log = logging.getLogger("service.worker")


def celery_config(settings: Settings) -> dict[str, Any]:
    """Celery settings for hours-long stages (docs/service.md explains each)."""
    transport: dict[str, Any] = {}
    broker = settings.broker_url or ""
    if broker.startswith(("redis://", "rediss://", "redis+socket://")):
        transport = {
            # Must exceed the longest stage, or Redis hands a running stage to a second worker.
            "visibility_timeout": settings.visibility_timeout,
            # Sweep for messages of dead workers every interval (not interval x 10).
            "unacked_restore_interval": settings.unacked_restore_interval,
            "unacked_restore_throttle": 1,
        }
    return dict(
        broker_url=settings.broker_url,
        result_backend=settings.result_backend,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_max_tasks_per_child=settings.worker_max_tasks_per_child,
        worker_concurrency=settings.stage_concurrency,  # a `--concurrency` on the command line wins
        task_track_started=True,
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        result_expires=7 * 24 * 3600,
        broker_transport_options=transport,
        broker_connection_retry_on_startup=True,
        task_default_queue=CONTROL_QUEUE,
        task_queues=(Queue(STAGE_QUEUE), Queue(CONTROL_QUEUE)),
        task_routes={RUN_STAGE: {"queue": STAGE_QUEUE}},
        worker_hijack_root_logger=True,
        worker_send_task_events=False,
    )


def make_celery(settings: Settings) -> Celery:
    app = Celery("moenerf", set_as_current=False)
    app.conf.update(celery_config(settings))
    return app


settings = load_settings()
celery_app = Celery("moenerf")
celery_app.conf.update(celery_config(settings))
app = celery_app  # `celery -A service.worker` finds either name

# ---- per-process state (created after fork) ---------------------------------------------------

_store: JobStore | None = None
_store_pid: int | None = None
_runner_override: StageRunner | None = None
_in_pool_child = False


def store() -> JobStore:
    global _store, _store_pid
    if _store is None or _store_pid != os.getpid():
        _store = JobStore(settings.db_url)
        _store.create_schema()
        _store_pid = os.getpid()
    return _store


def configure(new_settings: Settings) -> Celery:
    """Point this module at other settings (tests); returns the Celery app."""
    global settings, _store
    settings = new_settings
    celery_app.conf.update(celery_config(new_settings))
    _store = None
    return celery_app


def set_stage_runner(runner: StageRunner | None) -> None:
    """Replace the stage runner (tests inject a fake; None restores the default)."""
    global _runner_override
    _runner_override = runner


def get_stage_runner() -> StageRunner:
    return _runner_override if _runner_override is not None else load_runner(settings)


@signals.worker_init.connect
def _preload_stage_modules(**_: Any) -> None:
    from service.stage_process import preload

    preload()  # (Celery sets up logging after this signal: nothing to log to yet)


@signals.worker_process_init.connect
def _pool_child_started(**_: Any) -> None:
    global _in_pool_child, _store
    _in_pool_child = True
    _store = None  # never reuse a connection pool inherited through fork


@signals.after_setup_logger.connect
@signals.after_setup_task_logger.connect
def _install_redaction(logger: logging.Logger, **_: Any) -> None:
    for handler in logger.handlers:
        handler.addFilter(RedactSecrets(settings.secrets()))


def _close_quietly(job_id: str) -> None:
    from service.mlflow_runs import close_quietly

    close_quietly(settings, store(), job_id)


def _tracking(job_id: str):
    def make() -> dict[str, Any] | None:
        if not settings.tracking_enabled:
            return None
        from service.mlflow_runs import stage_tracking

        return stage_tracking(settings, store(), job_id)

    return make


# ---- tasks ----------------------------------------------------------------------------------------


@celery_app.task(name=RUN_STAGE, bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None)
def run_stage_task(self, job_id: str, name: str, round_: int) -> dict[str, Any]:
    owner = f"{socket.gethostname()}:{os.getpid()}:{self.request.id}"
    import torch  # preloaded by the main process (worker_init); threads are set in the pool process

    torch.set_num_threads(settings.stage_threads)
    result = execute_stage(store(), settings, job_id, name, round_, owner, runner=get_stage_runner(),
                           tracking=_tracking(job_id), on_cancel=lambda: _close_quietly(job_id),
                           interrupt=_in_pool_child)
    if result.get("wait"):
        # Back off up to a minute: the holder may be a stage of another job with the same key.
        delay = min(60.0, settings.lock_retry_seconds * (1.5 ** min(self.request.retries, 10)))
        raise self.retry(countdown=delay, max_retries=None)
    return result


@celery_app.task(name=BARRIER, bind=True, acks_late=True, max_retries=None)
def barrier_task(self, job_id: str, round_: int, wave: int, names: list[str] | None = None) -> dict[str, Any]:
    """The fan-in point after a wave.  Stops the chain when the job is no longer active, and
    proceeds only when the job database says every stage of the wave succeeded (a chord
    counting a redelivered duplicate could fire early)."""
    js = store()
    job = js.get_job(job_id)
    if job.round != round_ or job.state not in ("queued", "running"):
        raise Ignore()  # the callbacks (the next waves) are not called
    if names and not js.stages_done(job_id, names):
        raise self.retry(countdown=settings.lock_retry_seconds, max_retries=None)
    return {"wave": wave}


@celery_app.task(name=FINALIZE, acks_late=True)
def finalize_task(job_id: str, round_: int) -> dict[str, Any]:
    js = store()
    job = js.get_job(job_id)
    if job.round != round_:
        return {"state": job.state, "stale": True}
    state = js.finalize(job_id, round_, collect_results(job))
    _close_quietly(job_id)
    return {"state": state}


@celery_app.task(name=CLOSE, acks_late=True)
def close_task(job_id: str) -> None:
    """End the MLflow runs of an ended job (the API sends this when it cancels one)."""
    _close_quietly(job_id)


@celery_app.task(name=ON_ERROR)
def on_job_error(request: Any, exc: Any, traceback: Any, job_id: str | None = None, round_: int | None = None) -> None:
    """Errback of every task of a job's canvas: the job is failed with the error as reason."""
    if job_id is None:
        return
    js = store()
    reason = exc if isinstance(exc, str) else exception_line(exc) if isinstance(exc, BaseException) else str(exc)
    if js.fail_job(job_id, reason):
        log.warning("job %s failed: %s", job_id, reason)
    _close_quietly(job_id)
