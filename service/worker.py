"""Celery app and tasks: a worker runs one pipeline stage per task.

Start a worker::

    celery -A service.worker worker -Q moenerf.stages,moenerf.control --concurrency=1 -O fair

Settings for hours-long stages (see docs/service.md): late acks with requeue when the pool
process dies, prefetch 1, a Redis visibility timeout above the longest stage, a fresh
process per task.  Redelivery is bounded by the stage row's attempt counter, not by the
broker (which has none).  Two copies of one stage never run at once: a stage takes a
lease on its key in the job database (renewed by a heartbeat) before starting; a second
copy retries later and then finds the first one's result (the pipelines' stage cache).

Fork safety: this module imports neither torch nor pipelines; a task imports the stage
runner when it runs, inside the pool process.
"""

from __future__ import annotations

import _thread
import contextlib
import importlib
import json
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from celery import Celery, signals
from celery.exceptions import Ignore
from kombu import Queue

from moenerf.text import exception_line

from service.jobs import JobStore, StartDecision
from service.orchestrate import BARRIER, FINALIZE, ON_ERROR, RUN_STAGE
from service.settings import CONTROL_QUEUE, STAGE_QUEUE, Settings, load_settings

log = logging.getLogger("service.worker")

StageRunner = Callable[[dict, dict, str, "dict | None"], dict]


class StageFailed(RuntimeError):
    """A stage raised; the job is failed with this message as the reason."""


def celery_config(settings: Settings) -> dict[str, Any]:
    """Celery settings for hours-long stages (docs/service.md explains each)."""
    transport: dict[str, Any] = {}
    if settings.celery_broker_url.startswith(("redis://", "rediss://", "redis+socket://")):
        transport = {
            # Must exceed the longest stage, or Redis hands a running stage to a second worker.
            "visibility_timeout": settings.visibility_timeout,
            # Sweep for messages of dead workers every interval (not interval x 10).
            "unacked_restore_interval": settings.unacked_restore_interval,
            "unacked_restore_throttle": 1,
        }
    return dict(
        broker_url=settings.celery_broker_url,
        result_backend=settings.celery_result_backend,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_max_tasks_per_child=settings.worker_max_tasks_per_child,
        worker_concurrency=settings.worker_concurrency,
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
    """Point this module at other settings (tests, embedded runs); returns the Celery app."""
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
    """``pipelines.stages.run_stage`` unless overridden (``set_stage_runner`` or MOENERF_STAGE_RUNNER)."""
    if _runner_override is not None:
        return _runner_override
    if settings.stage_runner:
        module, _, name = settings.stage_runner.partition(":")
        return getattr(importlib.import_module(module), name)
    from pipelines.stages import run_stage  # lazy: torch loads in the pool process only

    return run_stage


@signals.worker_process_init.connect
def _pool_child_started(**_: Any) -> None:
    global _in_pool_child, _store
    _in_pool_child = True
    _store = None  # never reuse a connection pool inherited through fork


# ---- secrets out of logs ----------------------------------------------------------------------


class RedactSecrets(logging.Filter):
    def __init__(self, secrets: list[str]):
        super().__init__()
        self.secrets = [s for s in secrets if s]

    def filter(self, record: logging.LogRecord) -> bool:
        if self.secrets:
            text = record.getMessage()
            redacted = text
            for secret in self.secrets:
                redacted = redacted.replace(secret, "***")
            if redacted != text:
                record.msg, record.args = redacted, ()
        return True


@signals.after_setup_logger.connect
@signals.after_setup_task_logger.connect
def _install_redaction(logger: logging.Logger, **_: Any) -> None:
    for handler in logger.handlers:
        handler.addFilter(RedactSecrets(settings.secrets()))


# ---- log capture into the job record ----------------------------------------------------------


class JobLogHandler(logging.Handler):
    """Buffers log records of one stage and writes them to the job's log table."""

    MAX_LINE = 2000

    def __init__(self, job_store: JobStore, job_id: str, stage: str, secrets: list[str]):
        super().__init__(level=logging.INFO)
        self.job_store, self.job_id, self.stage = job_store, job_id, stage
        self.addFilter(RedactSecrets(secrets))
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self._buffer: list[str] = []
        self._lock = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith(("sqlalchemy", "celery.worker", "kombu", "amqp", "urllib3", "alembic")):
            return
        try:
            lines = [ln for ln in self.format(record).splitlines() if ln.strip()]
        except Exception:  # noqa: BLE001 - a bad record must not kill the stage
            return
        with self._lock:
            self._buffer.extend(ln[: self.MAX_LINE] for ln in lines)

    def flush(self) -> None:
        with self._lock:
            lines, self._buffer = self._buffer, []
        if lines:
            try:
                self.job_store.append_logs(self.job_id, self.stage, lines)
            except Exception:  # noqa: BLE001 - logs are best effort
                pass


class Heartbeat:
    """Renews the stage lock, marks the job alive, flushes logs and notices cancellation."""

    def __init__(self, job_store: JobStore, job_id: str, key: str, owner: str, ttl: float, logs: JobLogHandler):
        self.job_store, self.job_id, self.key, self.owner, self.ttl = job_store, job_id, key, owner, ttl
        self.logs = logs
        self.interval = max(0.2, min(ttl / 3.0, 5.0))
        self.cancelled = threading.Event()
        self._stop = threading.Event()
        self._main = threading.get_ident() == threading.main_thread().ident
        self._thread = threading.Thread(target=self._run, name="moenerf-heartbeat", daemon=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(10)
        self.logs.flush()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                if not self.job_store.renew_lock(self.key, self.owner, self.ttl):
                    log.warning("stage lock %s was taken over (lease expired)", self.key[:12])
                self.job_store.touch(self.job_id)
                self.logs.flush()
                if self.job_store.job_state(self.job_id) == "cancelled" and not self.cancelled.is_set():
                    self.cancelled.set()
                    # Interrupt the stage only where it runs in a pool process's main thread;
                    # elsewhere (solo pool, tests) the stage finishes and the job stays cancelled.
                    if _in_pool_child and self._main and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                        _thread.interrupt_main()
            except Exception:  # noqa: BLE001 - a DB blip must not kill the heartbeat
                log.debug("heartbeat failed", exc_info=True)


# ---- the stage task ---------------------------------------------------------------------------


@contextlib.contextmanager
def _interruptible():
    """Let the heartbeat interrupt the stage (KeyboardInterrupt) when its job is cancelled.

    Only in a pool process's main thread, where the stage runs: pool processes ignore
    SIGINT (the worker's main process handles Ctrl-C), so the default handler is put back
    for the stage's duration."""
    if not (_in_pool_child and threading.current_thread() is threading.main_thread()):
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _json_safe(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def tracking_for(job_id: str) -> dict[str, Any] | None:
    """The tracking dict the stage runner receives: the service's store, with the job's
    MLflow parent run so every stage nests under one run per job."""
    if not settings.tracking_enabled:
        return None
    from service.tracking import tracking_dict

    return tracking_dict(settings, store(), job_id)


def _end_parent_quietly(js: JobStore, job: Any) -> None:
    if not settings.tracking_enabled:
        return
    from service.tracking import end_parent_run

    try:
        end_parent_run(settings, js, job)
    except Exception:  # noqa: BLE001 - tracking is secondary to the job row
        log.warning("could not end the MLflow run of job %s", job.id, exc_info=True)


def execute_stage(job_id: str, name: str, round_: int, owner: str) -> dict[str, Any]:
    """Run one stage of a job under its lock.  Returns a small summary; ``{"wait": True}``
    means another process holds the stage's lock (the caller retries later)."""
    js = store()
    try:
        job = js.get_job(job_id)
    except Exception:  # noqa: BLE001 - NotFound: a job deleted under us
        return {"stage": name, "action": "skip", "reason": "job not found"}
    stage_row = next((st for st in job.stages if st.name == name), None)
    if stage_row is None:
        raise StageFailed(f"job {job_id} has no stage {name!r}")
    if job.round != round_ or job.state in ("succeeded", "failed", "cancelled"):
        if job.state == "cancelled":
            _end_parent_quietly(js, job)
        return {"stage": name, "action": "skip", "reason": f"job is {job.state} (round {job.round})"}
    if stage_row.state == "succeeded":
        return {"stage": name, "action": "done"}

    key = stage_row.key
    if not js.acquire_lock(key, owner, settings.stage_lock_ttl):
        return {"stage": name, "action": "wait", "wait": True}
    try:
        decision: StartDecision = js.start_stage(job_id, name, round_, settings.stage_max_attempts)
        if decision.action == "give_up":
            raise StageFailed(decision.reason)
        if decision.action == "wait":
            return {"stage": name, "action": "wait", "wait": True, "reason": decision.reason}
        if decision.action != "run":
            return {"stage": name, "action": decision.action, "reason": decision.reason}
        handler = JobLogHandler(js, job_id, name, settings.secrets())
        root = logging.getLogger()
        root.addHandler(handler)
        started = time.monotonic()
        beat = Heartbeat(js, job_id, key, owner, settings.stage_lock_ttl, handler)
        try:
            with _interruptible(), beat:
                log.info("stage %s: attempt %d on %s", name, decision.attempt, owner.split(":")[0])
                try:
                    tracking = tracking_for(job_id)
                    outputs = get_stage_runner()(decision.spec, decision.inputs, str(settings.work_root), tracking)
                except Exception as exc:
                    reason = exception_line(exc)
                    log.error("stage %s failed: %s", name, reason)
                    js.fail_stage(job_id, name, reason)
                    raise StageFailed(f"stage {name} failed: {reason}") from None
                outputs = _json_safe(outputs or {})
                log.info("stage %s: finished in %.1f s", name, time.monotonic() - started)
        except KeyboardInterrupt:
            if not beat.cancelled.is_set():
                raise
            log.info("stage %s: stopped, the job was cancelled", name)
            handler.flush()
            _end_parent_quietly(js, js.get_job(job_id))
            return {"stage": name, "action": "cancelled"}
        finally:
            root.removeHandler(handler)
            handler.flush()
        js.finish_stage(job_id, name, outputs, outputs.get("run_id") if isinstance(outputs, dict) else None)
        return {"stage": name, "action": "ran", "attempt": decision.attempt}
    finally:
        js.release_lock(key, owner)


@celery_app.task(name=RUN_STAGE, bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None)
def run_stage_task(self, job_id: str, name: str, round_: int) -> dict[str, Any]:
    owner = f"{socket.gethostname()}:{os.getpid()}:{self.request.id}"
    if settings.torch_threads:
        import torch  # inside the pool process, after fork

        torch.set_num_threads(settings.torch_threads)
    result = execute_stage(job_id, name, round_, owner)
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
    from service.tracking import collect_results

    js = store()
    job = js.get_job(job_id)
    if job.round != round_:
        return {"state": job.state, "stale": True}
    results = collect_results(job)
    state = js.finalize(job_id, round_, results)
    _end_parent_quietly(js, js.get_job(job_id))
    return {"state": state}


@celery_app.task(name=ON_ERROR)
def on_job_error(request: Any, exc: Any, traceback: Any, job_id: str | None = None, round_: int | None = None) -> None:
    """Errback of every task of a job's canvas: the job is failed with the error as reason."""
    if job_id is None:
        return
    js = store()
    reason = exc if isinstance(exc, str) else exception_line(exc) if isinstance(exc, BaseException) else str(exc)
    if js.fail_job(job_id, reason):
        log.warning("job %s failed: %s", job_id, reason)
    _end_parent_quietly(js, js.get_job(job_id))
