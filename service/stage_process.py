"""One stage (or one job's MLflow closing) in a process of its own: the embedded mode's worker.

    python -m service.stage_process serve                        # the stage server (the executor starts it)
    python -m service.stage_process stage JOB_ID STAGE_NAME ROUND  # one stage, in this process
    python -m service.stage_process close JOB_ID

**The stage server.**  A stage process used to be a fresh interpreter per stage, and every
one paid 6-7 CPU s importing torch and MLflow before it trained (most of a tiny job's
time).  The embedded executor (:mod:`service.executor`) now starts one server per API
(``subprocess``: fork + exec, so nothing of the API's state reaches it).  The server
imports the heavy modules once, opens no database and runs no torch op, and stays
single-threaded in Python; for each request it forks a stage process, which calls
:func:`run` exactly as the command line would.  So the only state that crosses a
``fork`` is imported code: no SQLite connection or lock (the hazard that hung Celery's
forked children), no torch thread pool (it starts on a stage's first parallel op).

The protocol, one JSON object a line: the executor writes ``{"id": N, "args": [...]}``
on the server's stdin; the server answers ``{"id": N, "pid": P}`` once it forked, and
``{"pid": P, "status": S}`` when that process ended (``S`` as ``subprocess`` gives it: the
exit code, or minus the signal that killed it).  Stage processes write their logs where
the server's stderr goes (``worker.log``).  When its stdin closes (the API stopped or
was killed) the server exits and leaves its stage processes running: each is in a
session of its own and finishes its stage; the next API carries on.

A stage runs in its process's main thread, so a cancelled job interrupts it
(KeyboardInterrupt from the heartbeat) and SIGTERM ends it with its MLflow run KILLED.

Exit status of a stage process: 0 done (ran, cached, skipped, cancelled); 2 the stage failed
(the job is failed with the reason); 75 the stage's lease is held by another live process
(try later).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import select
import socket
import subprocess
import sys
import threading
import uuid

EXIT_FAILED = 2
EXIT_WAIT = 75  # EX_TEMPFAIL
EXIT_SOFTWARE = 70  # EX_SOFTWARE: the stage server cannot fork safely

# What stage processes import anyway, loaded once by the server: measured with py-spy over a
# tiny job's 16 stages, imports were two thirds of each stage process's CPU even with torch
# and MLflow loaded (MLflow's SQL store module alone, with its ORM set-up: ~1 CPU s a stage).
# torch._dynamo: fused Adam's first step imports it (~2 CPU s).
PRELOAD = ("torch", "torch._dynamo", "mlflow", "mlflow.store.tracking.sqlalchemy_store", "matplotlib.pyplot",
           "moenerf.evaluate", "moenerf.moe", "moenerf.data.blender", "pipelines.stages",
           "pipelines.train_stages", "pipelines.eval_stages", "pipelines.images", "service.execution",
           "service.mlflow_runs", "service.store")

log = logging.getLogger("service.stage_process")


def close_server(proc, timeout: float) -> None:
    """End a server child that serves its stdin (the stage server, the plan server): close
    the pipe, wait ``timeout`` s for it to exit, then kill it."""
    with contextlib.suppress(OSError, ValueError):
        proc.stdin.close()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)


def owner_id() -> str:
    """The lease owner string: ``host:pid:nonce`` (the executor checks the pid on its host)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:12]}"


def _configure_logging(role: str) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, force=True,
                        format=f"%(asctime)s %(levelname)s [{role} %(process)d] %(name)s: %(message)s")


def run(argv: list[str]) -> int:
    """``stage JOB_ID NAME ROUND`` or ``close JOB_ID`` in this process; the exit status."""
    from service.execution import StageFailed, execute_stage, load_runner
    from service.mlflow_runs import close_job_runs, close_quietly, stage_tracking
    from service.settings import load_settings
    from service.store import JobStore

    _configure_logging("stage-process")
    settings = load_settings()
    store = JobStore(settings.db_url)
    try:
        if argv[:1] == ["close"] and len(argv) == 2:
            if settings.tracking_enabled:
                close_job_runs(settings, store, argv[1])
            else:
                store.mark_closed(argv[1])
            return 0
        if argv[:1] != ["stage"] or len(argv) != 4:
            print(__doc__, file=sys.stderr)
            return 64
        job_id, name, round_ = argv[1], argv[2], int(argv[3])
        import torch

        torch.set_num_threads(settings.stage_threads)

        def tracking():
            return stage_tracking(settings, store, job_id) if settings.tracking_enabled else None

        try:
            result = execute_stage(store, settings, job_id, name, round_, owner_id(), runner=load_runner(settings),
                                   tracking=tracking, on_cancel=lambda: close_quietly(settings, store, job_id),
                                   interrupt=True)
        except StageFailed as exc:
            log.error("%s", exc)
            return EXIT_FAILED
        return EXIT_WAIT if result.get("wait") else 0
    finally:
        store.dispose()


def preload() -> None:
    """Import what every stage imports, once (the stage server; a Celery worker before its pool forks)."""
    import matplotlib

    matplotlib.use("Agg")  # what the stages' plots use; pyplot must not probe for a display
    for name in PRELOAD:
        importlib.import_module(name)
    from skimage.metrics import structural_similarity  # noqa: F401 - attached lazily: load it now

    from pipelines.code_version import code_version

    code_version()  # hashed once, over the sources of the very code every stage process runs


def _status(wait_status: int) -> int:
    """A ``waitpid`` status as ``subprocess`` reports it: exit code, or -signal."""
    return -os.WTERMSIG(wait_status) if os.WIFSIGNALED(wait_status) else os.WEXITSTATUS(wait_status)


def serve() -> list[str] | int:
    """The server's loop.  Returns the server's exit status when its stdin closes (0), and
    the request's argv in each forked stage process (the caller then runs it)."""
    requests_fd, answers_fd = os.dup(0), os.dup(1)
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(2, 1)  # stray prints of the imports (and of stage processes) go to the log
    os.close(devnull)
    _configure_logging("stage-server")
    preload()
    if threading.active_count() != 1:  # a Python thread could hold a lock that each fork would copy
        log.error("stage server: an import started a thread (%s); refusing to fork",
                  ", ".join(t.name for t in threading.enumerate()))
        return EXIT_SOFTWARE
    log.info("stage server ready (%d modules preloaded)", len(PRELOAD))

    def answer(message: dict) -> None:
        data = (json.dumps(message) + "\n").encode()
        while data:
            data = data[os.write(answers_fd, data):]

    children: set[int] = set()
    pending = b""
    while True:
        readable, _, _ = select.select([requests_fd], [], [], 0.2)
        for pid in list(children):  # reap: report every stage process that ended
            done, wait_status = os.waitpid(pid, os.WNOHANG)
            if done:
                children.discard(pid)
                try:
                    answer({"pid": pid, "status": _status(wait_status)})
                except BrokenPipeError:  # the executor is gone (see below)
                    return 0
        if not readable:
            continue
        chunk = os.read(requests_fd, 65536)
        if not chunk:  # the executor is gone: leave the stage processes running, exit
            log.info("stage server: the executor closed the pipe; %d stage process(es) go on", len(children))
            return 0
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            request = json.loads(line)
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:  # the stage process: its own session, none of the server's pipes
                os.setsid()
                os.close(requests_fd)
                os.close(answers_fd)
                return [str(a) for a in request["args"]]
            children.add(pid)
            answer({"id": request["id"], "pid": pid})


def _exit_forked(argv: list[str]) -> None:
    """Run a forked stage process's request and end it without the interpreter's finalization.

    A normal exit of a fork of the server took 4.3 s here: finalization visits every object
    the server imported, and each visit copies a page it shared with the server.  So, as
    :mod:`multiprocessing` ends its forked children: the ``atexit`` handlers (MLflow's, the
    stage's own), non-daemon threads joined, logs and stdio flushed, then ``os._exit``
    (0.24 s).  Everything a stage writes is closed or committed before :func:`run` returns."""
    import atexit
    import signal
    import traceback

    status, interrupted = 1, False
    try:
        status = run(argv)
    except SystemExit as exc:
        status = exc.code if isinstance(exc.code, int) else 1
    except KeyboardInterrupt:  # SIGINT, not a cancellation (that returns): end as Python would
        interrupted = True
    except BaseException:  # noqa: BLE001 - reported, then the process ends with status 1
        traceback.print_exc()
    finally:
        for thread in threading.enumerate():
            if thread is not threading.main_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()  # noqa: SLF001 - what interpreter shutdown would call
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        if interrupted:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        os._exit(status)


def main(argv: list[str]) -> int:
    if argv == ["serve"]:
        request = serve()
        if isinstance(request, int):
            return request
        sys.argv[1:] = request
        _exit_forked(request)  # never returns
    return run(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
