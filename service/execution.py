"""Running one stage of a job under its lease: what a Celery task and a stage process share.

``execute_stage`` takes the stage's lease, counts the attempt, runs the stage runner
(``pipelines.stages.run_stage``), records the outputs in the job database, and keeps the
lease alive from a heartbeat thread that also flushes the stage's log lines into the job
record and notices cancellation.  It never imports torch itself: the runner does, in the
process that runs the stage.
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
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from moenerf.text import exception_line
from service.settings import Settings
from service.store import JobStore, StartDecision

log = logging.getLogger("service.execution")

StageRunner = Callable[[dict, dict, str, "dict | None"], dict]


class StageFailed(RuntimeError):
    """A stage raised; the job is failed with this message as the reason."""


def load_runner(settings: Settings) -> StageRunner:
    """``pipelines.stages.run_stage`` unless ``MOENERF_STAGE_RUNNER`` names another (tests)."""
    if settings.stage_runner:
        module, _, name = settings.stage_runner.partition(":")
        return getattr(importlib.import_module(module), name)
    from pipelines.stages import run_stage  # lazy: torch loads in the stage's process only

    return run_stage


def _json_safe(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def process_alive(pid: int) -> bool:
    """True when ``pid`` is a live process that runs stages on this host (a stage process or a
    Celery worker; not a zombie, not a reused pid)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.rsplit(")", 1)[1].split()[0] == "Z":
            return False
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        return b"service.stage_process" in cmdline or b"celery" in cmdline
    except OSError:
        return True  # no /proc (not Linux): trust kill(0)


def owner_pid(owner: str) -> int | None:
    """The pid in a lease owner ``host:pid:rest`` when it runs on this host, else None (the
    rest may hold colons: a Celery task id)."""
    host, _, rest = owner.partition(":")
    pid = rest.partition(":")[0]
    return int(pid) if host == socket.gethostname() and pid.isdigit() else None


def holder_alive(owner: str) -> bool | None:
    """Whether the lease owner ``host:pid:nonce`` is alive; None when it runs on another host."""
    pid = owner_pid(owner)
    return None if pid is None else process_alive(pid)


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
        if record.name.startswith(("sqlalchemy", "celery.worker", "kombu", "amqp", "urllib3", "alembic",
                                   "service.store")):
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
    """Renews the stage lease, marks the job alive, flushes logs and notices cancellation.

    ``interrupt``: on cancellation, raise KeyboardInterrupt in the main thread (where the
    stage runs in its own process); otherwise the stage finishes and the job stays cancelled."""

    def __init__(self, job_store: JobStore, job_id: str, key: str, owner: str, ttl: float, logs: JobLogHandler,
                 interrupt: bool, stage: str | None = None, recorder: Any = None):
        self.job_store, self.job_id, self.key, self.owner, self.ttl = job_store, job_id, key, owner, ttl
        self.logs, self.interrupt = logs, interrupt
        self.stage, self.recorder = stage, recorder  # the job view's step/ETA of the running stage
        self.interval = max(0.2, min(ttl / 3.0, 5.0))
        self.cancelled = threading.Event()
        self._stop = threading.Event()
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
                figures = self.recorder.snapshot(only_new=True) if self.recorder is not None else None
                if figures:
                    self.job_store.record_progress(self.job_id, self.stage, figures)
                if self.job_store.job_state(self.job_id) == "cancelled" and not self.cancelled.is_set():
                    self.cancelled.set()
                    if self.interrupt and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                        _thread.interrupt_main()
            except Exception:  # noqa: BLE001 - a DB blip must not kill the heartbeat
                log.debug("heartbeat failed", exc_info=True)


@contextlib.contextmanager
def interruptible(enabled: bool) -> Iterator[None]:
    """Let the heartbeat interrupt the stage (KeyboardInterrupt) when its job is cancelled:
    the default SIGINT handler for the stage's duration, in the main thread of a process
    that runs nothing else (a Celery pool process ignores SIGINT otherwise)."""
    if not (enabled and threading.current_thread() is threading.main_thread()):
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def execute_stage(js: JobStore, settings: Settings, job_id: str, name: str, round_: int, owner: str, *,
                  runner: StageRunner, tracking: Callable[[], dict[str, Any] | None],
                  on_cancel: Callable[[], None] = lambda: None, interrupt: bool = False) -> dict[str, Any]:
    """Run one stage of a job under its lock.  Returns a small summary; ``{"wait": True}``
    means another process holds the stage's lock (the caller retries later).  A stage that
    raises fails the job and raises :class:`StageFailed`."""
    try:
        job = js.get_job(job_id)
    except Exception:  # noqa: BLE001 - NotFound: a job deleted under us
        return {"stage": name, "action": "skip", "reason": "job not found"}
    stage_row = next((st for st in job.stages if st.name == name), None)
    if stage_row is None:
        raise StageFailed(f"job {job_id} has no stage {name!r}")
    if job.round != round_ or job.state in ("succeeded", "failed", "cancelled"):
        if job.state == "cancelled":
            on_cancel()
        return {"stage": name, "action": "skip", "reason": f"job is {job.state} (round {job.round})"}
    if stage_row.state == "succeeded":
        return {"stage": name, "action": "done"}

    key = stage_row.key
    if not js.acquire_lock(key, owner, settings.stage_lock_ttl):
        held = js.lock_owner(key)
        # a holder on this host whose process is gone (SIGKILL, OOM): its lease is void now,
        # not when it expires -- the stage resumes from its checkpoint at once
        if not (held and holder_alive(held[0]) is False and js.break_lock(key, held[0])
                and js.acquire_lock(key, owner, settings.stage_lock_ttl)):
            return {"stage": name, "action": "wait", "wait": True}
        log.info("stage %s: the lease of %s (gone) was broken", name, held[0])
    try:
        decision: StartDecision = js.start_stage(job_id, name, round_, settings.stage_max_attempts)
        if decision.action == "give_up":
            raise StageFailed(decision.reason)
        if decision.action == "wait":
            return {"stage": name, "action": "wait", "wait": True, "reason": decision.reason}
        if decision.action != "run":
            return {"stage": name, "action": decision.action, "reason": decision.reason}
        from pipelines import progress  # torch-free

        handler = JobLogHandler(js, job_id, name, settings.secrets())
        root = logging.getLogger()
        root.addHandler(handler)
        started = time.monotonic()
        recorder = progress.Recorder()
        beat = Heartbeat(js, job_id, key, owner, settings.stage_lock_ttl, handler, interrupt, name, recorder)
        position = [st.name for st in job.stages].index(name) + 1
        try:
            with interruptible(interrupt), beat:
                log.info("stage %s: attempt %d on %s", name, decision.attempt, owner.split(":")[0])
                try:
                    with progress.stage(recorder, position, len(job.stages), decision.spec):
                        outputs = runner(decision.spec, decision.inputs, str(settings.work_root), tracking())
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
            on_cancel()
            return {"stage": name, "action": "cancelled"}
        finally:
            root.removeHandler(handler)
            handler.flush()
        js.finish_stage(job_id, name, outputs, outputs.get("run_id") if isinstance(outputs, dict) else None)
        return {"stage": name, "action": "ran", "attempt": decision.attempt}
    finally:
        js.release_lock(key, owner)
