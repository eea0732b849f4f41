"""The embedded mode's executor: the stage graph run from the job database, one process per stage.

Why not Celery here: with a SQLite broker and result store, Celery joins chords by polling
(``chord_unlock`` every second, each a task and a fork), writers of three SQLite files
contend until a retry gives up with ``database is locked``, and a prefork pool forks a
process that may hold SQLite's mutex (a child hung at 0 % CPU).  The job database already
says everything a scheduler needs (which stages succeeded, which are running and under
whose lease), so this thread in the API process reads it and starts each ready stage in a
process of its own, forked by the stage server (:mod:`service.stage_process`): a process
this executor starts with :mod:`subprocess` (fork + exec, a fresh interpreter; nothing of
the API's state, SQLite connections included, reaches it), which imports torch and MLflow
once and holds no connection when it forks.  Stack mode keeps Celery
(:mod:`service.worker`), with the same stage execution (:mod:`service.execution`).

Rules of one pass (:meth:`LocalExecutor.tick`, run every ``poll_seconds`` and whenever a
stage process exits or a job is submitted):

- a job whose every stage succeeded is finalized (results, state) here, in the thread;
- an ended job whose MLflow runs are still open gets a ``close`` process;
- a ready stage (inputs succeeded; pending, or running with its process gone) is started,
  oldest job first, up to ``concurrency`` at once; a stage whose lease is held by a live
  process (a stage process of an API that died: it finishes on its own) is left alone; a
  lease of a dead process on this host is broken at once, so the stage resumes from its
  checkpoint without waiting for the lease to expire;
- a stage process that exits before it could even start its stage, again and again, fails
  the job (``stage_max_attempts`` times) instead of looping.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from service.execution import holder_alive, process_alive
from service.results import collect_results
from service.settings import Settings
from service.stage_process import EXIT_WAIT, close_server
from service.store import JobStore

log = logging.getLogger("service.executor")


class ServerGone(RuntimeError):
    """The stage server exited (the message gives its exit status)."""

    def __init__(self, status: int | None):
        super().__init__(f"the stage server exited with status {status}")


@dataclass
class Child:
    """A stage process (a child of the stage server, so its status comes from the server)."""

    pid: int
    job_id: str
    task: str  # a stage name, or "close"
    key: str | None
    server: StageServer
    started: float = field(default_factory=time.monotonic)
    returncode: int | None = None  # as subprocess gives it: exit code, or -signal

    def poll(self) -> int | None:
        if self.returncode is None and not self.server.alive() and not process_alive(self.pid):
            self.returncode = -signal.SIGKILL  # its server died first: the status is lost; treat it as killed
        return self.returncode


class StageServer:
    """``python -m service.stage_process serve`` and the pipe to it: :meth:`fork` asks it for a
    stage process; a reader thread records each one's exit status and calls ``on_exit``."""

    def __init__(self, env: dict[str, str], log_path: Path, on_exit: Callable[[], None]):
        self.on_exit = on_exit
        with open(log_path, "ab") as out:
            # fork + exec in C (no preexec_fn): no Python code, lock or connection of the API runs in the child
            self.proc = subprocess.Popen([sys.executable, "-m", "service.stage_process", "serve"], env=env,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=out,
                                         start_new_session=True, close_fds=True)
        self._lock = threading.Lock()
        self._next_id = 0
        self._forked: dict[int, int] = {}  # request id -> pid
        self._answered = threading.Condition(self._lock)
        self._status: dict[int, int] = {}  # pid -> status, until its Child collects it
        self.children: dict[int, Child] = {}
        threading.Thread(target=self._read, name="moenerf-stage-server", daemon=True).start()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def fork(self, args: list[str], timeout: float = 300.0) -> int:
        """The pid of a new stage process running ``args``.  The first request waits for the
        server's imports (a few seconds); raises :class:`ServerGone` if it exits meanwhile."""
        with self._lock:
            self._next_id += 1
            ident = self._next_id
        try:
            self.proc.stdin.write((json.dumps({"id": ident, "args": args}) + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            raise ServerGone(self.proc.poll()) from None
        deadline = time.monotonic() + timeout
        with self._answered:
            while ident not in self._forked:
                if not self.alive() or time.monotonic() > deadline:
                    raise ServerGone(self.proc.poll())
                self._answered.wait(0.5)
            return self._forked.pop(ident)

    def adopt(self, child: Child) -> None:
        with self._lock:
            self.children[child.pid] = child
            if child.pid in self._status:  # it ended before it was adopted
                child.returncode = self._status.pop(child.pid)

    def _read(self) -> None:
        for line in self.proc.stdout:
            message = json.loads(line)
            with self._answered:
                if "id" in message:
                    self._forked[message["id"]] = message["pid"]
                    self._answered.notify_all()
                    continue
                child = self.children.pop(message["pid"], None)
                if child is None:
                    self._status[message["pid"]] = message["status"]
                else:
                    child.returncode = message["status"]
            self.on_exit()
        self.proc.wait()
        with self._answered:
            self._answered.notify_all()
        self.on_exit()

    def close(self, timeout: float = 10.0) -> None:
        """Close the pipe (the server exits; stage processes still running go on)."""
        close_server(self.proc, timeout)


class LocalExecutor:
    """Runs queued jobs' stages in processes of the stage server; one instance per state folder."""

    def __init__(self, settings: Settings, store: JobStore, concurrency: int | None = None,
                 poll_seconds: float | None = None):
        self.settings, self.store = settings, store
        self.concurrency = concurrency or settings.stage_concurrency
        self.poll_seconds = poll_seconds or min(settings.dispatch_poll_seconds, 2.0)
        self.children: dict[tuple[str, str], Child] = {}
        self.early_exits: dict[tuple[str, str], int] = {}
        self.not_before: dict[tuple[str, str], float] = {}  # lease held elsewhere: back off
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._env = {**os.environ, **settings.to_env(), "PYTHONUNBUFFERED": "1"}
        self._log_path = settings.state_dir / "worker.log"
        self._server: StageServer | None = None

    # ---- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        self._server_for_spawn()  # its imports overlap with the first submissions
        self._thread = threading.Thread(target=self._run, name="moenerf-executor", daemon=True)
        self._thread.start()
        log.info("embedded executor started: %d stage process(es) at once, log %s", self.concurrency, self._log_path)

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wake(self) -> None:
        self._wake.set()

    def stop(self, grace: float = 30.0) -> None:
        """Stop starting stages; SIGTERM the running ones (their MLflow runs end KILLED, their
        checkpoints stay: the next API resumes them), SIGKILL what is left after ``grace``,
        then stop the stage server."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(30)
        for child in list(self.children.values()):
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.pid, signal.SIGTERM)
        self._wait_children(grace)
        for child in self.children.values():
            if child.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(child.pid, signal.SIGKILL)
        self._wait_children(10.0)
        self.children.clear()
        if self._server is not None:
            self._server.close()

    def _wait_children(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while any(c.poll() is None for c in self.children.values()) and time.monotonic() < deadline:
            time.sleep(0.1)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            try:
                self.tick()
            except Exception:  # noqa: BLE001 - keep scheduling through DB blips
                log.exception("executor pass failed; retrying in %.1f s", self.poll_seconds)
            self._wake.wait(self.poll_seconds)

    # ---- one pass -------------------------------------------------------------------------------

    def tick(self) -> None:
        self._reap()
        for job_id, round_ in self.store.finished_unfinalized():
            state = self.store.finalize(job_id, round_, collect_results(self.store.get_job(job_id)))
            log.info("job %s %s", job_id, state)
        if self.settings.tracking_enabled:
            for job_id in self.store.unclosed_runs():
                if (job_id, "close") not in self.children and not self._stop.is_set():
                    self._spawn(job_id, "close", None, ["close", job_id])
        running_keys = {c.key for c in self.children.values() if c.key}
        for job_id, name, key, _state, round_ in self.store.ready_stages():
            if self._stop.is_set() or self._stage_slots() <= 0:
                break
            if (job_id, name) in self.children or key in running_keys:
                continue  # running here, or the same stage of another job (it will be a cache hit)
            if self.not_before.get((job_id, name), 0.0) > time.monotonic():
                continue
            holder = self.store.lock_owner(key)
            if holder is not None:
                owner, _expires = holder
                alive = holder_alive(owner)
                if alive is False:
                    self.store.break_lock(key, owner)  # its process died: resume at once
                    log.info("stage %s of job %s: holder %s is gone, resuming", name, job_id, owner)
                elif alive:
                    continue  # a stage process of an earlier API: it finishes and records on its own
                # another host: start it anyway, the stage process waits for the lease (exit 75)
            self._spawn(job_id, name, key, ["stage", job_id, name, str(round_)])
            running_keys.add(key)

    def _stage_slots(self) -> int:
        return self.concurrency - sum(1 for c in self.children.values() if c.task != "close")

    def _server_for_spawn(self) -> StageServer:
        if self._server is None or not self._server.alive():
            if self._server is not None:
                log.warning("the stage server exited with status %s; starting another (see %s)",
                            self._server.proc.poll(), self._log_path)
            self._server = StageServer(self._env, self._log_path, self._wake.set)
        return self._server

    def _spawn(self, job_id: str, task: str, key: str | None, args: list[str]) -> None:
        server = self._server_for_spawn()
        try:
            pid = server.fork(args)
        except ServerGone as exc:  # counted like a stage process that could not start its stage
            log.warning("job %s: %s not started: %s", job_id, task, exc)
            if task != "close":
                self._early_exit((job_id, task), job_id, task, str(exc))
            return
        child = Child(pid, job_id, task, key, server)
        server.adopt(child)
        self.children[(job_id, task)] = child
        log.info("job %s: %s started (pid %d)", job_id, task, pid)

    def _reap(self) -> None:
        for ident, child in list(self.children.items()):
            rc = child.poll()
            if rc is None:
                continue
            del self.children[ident]
            if rc == 0 or child.task == "close":
                if rc != 0:
                    log.warning("job %s: closing its MLflow runs exited with %d (see %s)", child.job_id, rc, self._log_path)
                    self.store.mark_closed(child.job_id)  # do not retry forever; the job row is right
                self.early_exits.pop(ident, None)
                continue
            if rc == EXIT_WAIT:  # lease held by a process the executor cannot see: try again later
                self.not_before[ident] = time.monotonic() + self.settings.lock_retry_seconds
                continue
            if rc < 0:
                # killed (OOM killer, an operator): the stage row is still running; the next pass
                # breaks the dead holder's lease and resumes it (attempts count each start)
                log.warning("job %s: stage %s process killed by signal %d; resuming", child.job_id, child.task, -rc)
                continue
            self._early_exit(ident, child.job_id, child.task, f"the process of stage {child.task} exited with status {rc}")

    def _early_exit(self, ident: tuple[str, str], job_id: str, task: str, why: str) -> None:
        """A stage process that could not start its stage (or was never forked): after
        ``stage_max_attempts`` of them the stage fails the job with ``why``."""
        job = self.store.get_job(job_id)
        stage = next((st for st in job.stages if st.name == task), None)
        if job.state not in ("queued", "running") or stage is None or stage.state in ("failed", "succeeded"):
            return  # the stage failed the job itself (exit 2), or the job ended meanwhile
        count = self.early_exits[ident] = self.early_exits.get(ident, 0) + 1
        if count >= self.settings.stage_max_attempts:
            reason = f"{why} {count} times (see worker.log)"
            self.store.fail_stage(job_id, task, reason)
            log.error("job %s: %s", job_id, reason)
