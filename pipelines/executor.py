"""Running a plan's stages on worker processes (``jobs > 1``): each stage as soon as its inputs
are done, on a pool of fresh interpreters, the highest-priority ready stage first; a stage's
failure crosses the process boundary with the stage's name and reason.  With a ``board``
(:class:`pipelines.progress.Board`) the workers' training steps reach the parent's terminal
through a queue, read between the waits for finished stages."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Any

from pipelines.graph import Plan

# the start method of the stage workers: a fresh interpreter each (forking a process whose torch
# already started OpenMP threads can deadlock); tests that inject fake stages use "fork"
MP_START_METHOD = "spawn"
# which ready stage a free worker takes first: the long trainings that others wait for, the
# highest expert (the slowest pretraining) first, the evaluations when nothing else is ready;
# the baseline and the equal-time control (the critical path: expert M-1 -> baseline -> equal-time
# lead -> [finetunes] -> equal-time) before the finetunes; the costliest finetune and evaluation (the
# ensemble's, the last in plan order) first, so that no long evaluation is left alone at the end
POLL_S = 0.25  # how often the parent shows the workers' progress while it waits for a stage
_PRIORITY = {"scene": 0, "pretrain": 1, "baseline": 1, "equal_time": 1, "finetune": 2, "restart": 3, "evaluate": 4, "report": 5}
_REVERSED = ("pretrain", "finetune", "evaluate")  # kinds taken in reverse plan order (the costliest last in the plan)


class _WorkerStageError(RuntimeError):
    """A stage's failure as it crosses the process boundary (StageFailed does not pickle)."""

    def __init__(self, stage: str, text: str) -> None:
        super().__init__(text)
        self.stage, self.text = stage, text

    def __reduce__(self):
        return (_WorkerStageError, (self.stage, self.text))


_QUEUE = None  # the worker's end of the progress queue (set by _init_worker)
_ENDS_NOW = False  # a worker: _end_now is its last exit handler (set by _init_worker)


def _init_worker(queue, warm: bool, parent_pid: int) -> None:
    global _QUEUE, _ENDS_NOW
    import atexit

    _QUEUE = queue
    _exit_with_parent(parent_pid)
    atexit.register(_end_now)  # registered first, so it runs after every other exit handler
    _ENDS_NOW = True
    if queue is not None:  # the parent draws live lines: what a worker prints goes above them
        import sys

        from pipelines.progress import QueueStream

        sys.stdout = sys.stderr = QueueStream(queue)
    if warm:
        _warm_worker()


PARENT_POLL_S = 1.0


def _end_now() -> None:
    """A worker's last exit handler: its streams flushed, the process ends without tearing down the
    interpreter.  With torch and MLflow loaded the teardown took 2.1-2.5 s, which the pipeline spent
    waiting in the pool's shutdown after its last stage; nothing a stage wrote depends on it (runs
    ended, files closed, the progress queue's feeder joined by multiprocessing before the exit
    handlers run).  The status is 0 whatever the exit was: no one reads a pool worker's."""
    import sys

    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        try:
            stream.flush()
        except Exception:  # a closed or detached stream: nothing left to flush
            pass
    os._exit(0)


def _exit_with_parent(parent: int) -> None:
    """End this worker when the pipeline process ``parent`` that started it is gone (killed with
    SIGKILL or SIGTERM, which skip the pool's shutdown): without it, its stage trains on, an orphan
    using a core, for up to the stage's length.  The stage's checkpoint lets a rerun resume it.
    ``parent`` comes from the parent itself: a worker re-parented before it got here would
    otherwise take its new parent for the pipeline."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _warm_worker() -> None:
    """Import what every stage needs before the first stage starts its CPU clock, so no stage's
    CPU seconds hold a worker's start-up (the equal-time control compares CPU seconds)."""
    import torch  # noqa: F401

    import moenerf.evaluate  # noqa: F401
    import moenerf.moe  # noqa: F401
    import moenerf.train  # noqa: F401
    import pipelines.stages  # noqa: F401
    import pipelines.tracking  # noqa: F401

    # the first Adam imports torch._dynamo (about 2 CPU s): not inside the first training stage's clock
    torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])
    from moenerf.fields import native

    native.load()  # built (about a second) or loaded here, not in a stage's clock
    # MLflow's client and SQL store (about 1.6 s of imports): the store itself is opened by
    # _warm_tracking, once the parent has made it
    import mlflow  # noqa: F401
    import mlflow.store.tracking.sqlalchemy_store  # noqa: F401


def _warm_tracking(tracking: dict[str, Any]) -> None:
    """Open the tracking store in this worker: a process's first MLflow client builds its store
    (the SQLAlchemy engine and the schema check: 0.2 s against a SQLite file once
    :func:`_warm_worker` has imported MLflow, 2.7 s with the imports), which would otherwise
    delay the worker's first stage.  Run once the parent has made the store and the
    experiment (a worker must not create the database the parent is creating)."""
    from pipelines.tracking import Tracker

    Tracker(tracking).experiment_id


def _stage_in_worker(spec: dict[str, Any], inputs: dict[str, dict[str, Any]], workdir: str, tracking, cache: bool,
                     index: int = 0, count: int = 0) -> dict[str, Any]:
    from pipelines import progress
    from pipelines.stages import StageFailed, run_stage

    try:
        with progress.stage(progress.QueueReporter(_QUEUE) if _QUEUE is not None else None, index, count, spec):
            return run_stage(spec, inputs, workdir, tracking, cache=cache)
    except StageFailed as exc:
        cause = exc.__cause__ or exc
        raise _WorkerStageError(exc.stage, f"{type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}") from None


def _ready() -> None:
    """The task that starts a worker (its initializer warms it up)."""


class StagePool:
    """The ``jobs`` worker processes of one pipeline, started when this is made: they import
    and warm up (:func:`_warm_worker`, ~8 s on two cores) while the parent does its own
    start-up (the MLflow run: ~5-9 s on a new tracking database), not after it.  ``queue``:
    the workers' progress queue (``with_queue``: a board shows it), else None.  A context
    manager: leaving it waits for the workers to end."""

    def __init__(self, jobs: int, with_queue: bool) -> None:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context(MP_START_METHOD)
        self.jobs = jobs
        self.queue = ctx.Queue() if with_queue else None
        self.pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker,
                                           initargs=(self.queue, MP_START_METHOD != "fork", os.getpid()))
        # the pool starts a worker for each task no idle worker takes: a no-op each starts them all now
        for _ in range(jobs):
            self.pool.submit(_ready)

    def warm_tracking(self, tracking: dict[str, Any] | None) -> list:
        """Have the workers open the tracking store now (:func:`_warm_tracking`), one task each,
        queued before the first stage, so a worker takes it before any stage; returns the tasks'
        futures (none without tracking).  A warm-up that fails is left to the stages, whose own
        tracking calls then fail with the reason."""
        if not tracking:
            return []
        return [self.pool.submit(_warm_tracking, tracking) for _ in range(self.jobs)]

    def __enter__(self) -> "StagePool":
        return self

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(wait=True)
        if self.queue is not None:
            self.queue.close()


def _run_parallel(plan: Plan, outputs: dict[str, dict[str, Any]], workdir: Path, tracking, cache: bool, workers: StagePool,
                  threads: int, on_done, board=None) -> None:
    """Run the plan's stages on the ``workers``, each stage as soon as its inputs are done.
    Each stage gets ``threads`` torch threads (0: the cores this process may use, divided
    among the workers), the same for every stage, so the stages' CPU seconds stay comparable.
    ``board``: where the workers' progress is shown (``on_done`` prints above it); it needs a
    pool made ``with_queue``."""
    import concurrent.futures as cf

    from pipelines.stages import StageFailed

    jobs, pool, queue = workers.jobs, workers.pool, workers.queue
    if board is not None and queue is None:
        raise ValueError("a progress board needs a StagePool made with_queue=True")
    per_stage = threads or max(1, len(os.sched_getaffinity(0)) // jobs)
    pending = list(plan.stages)
    order = {s.name: i for i, s in enumerate(plan.stages)}
    running: dict[Any, tuple[Any, float]] = {}

    def submit_ready() -> None:
        ready = sorted((s for s in pending if all(d in outputs for d in s.deps)),
                       key=lambda s: (_PRIORITY.get(s.kind, 9), -order[s.name] if s.kind in _REVERSED else order[s.name]))
        for spec in ready[: jobs - len(running)]:
            pending.remove(spec)
            d = spec.to_dict()
            d["runtime"] = {**d.get("runtime", {}), "threads": per_stage}
            fut = pool.submit(_stage_in_worker, d, {n: outputs[n] for n in spec.deps}, str(workdir), tracking, cache,
                              order[spec.name] + 1, len(plan.stages))
            running[fut] = (spec, time.perf_counter())

    try:
        submit_ready()
        while running:
            done, _ = cf.wait(running, timeout=POLL_S if board is not None else None, return_when=cf.FIRST_COMPLETED)
            if board is not None:
                board.drain(queue)
            finished = []
            for fut in done:
                spec, t0 = running.pop(fut)
                try:
                    out = fut.result()
                except _WorkerStageError as exc:
                    raise StageFailed(exc.stage, RuntimeError(exc.text)) from None
                outputs[spec.name] = out
                finished.append((spec.name, out, time.perf_counter() - t0))
            # the freed workers get their next stages before the parent's bookkeeping: on_done tags
            # the pipeline's MLflow run (4-14 ms a stage against a local SQLite store, a round trip
            # to a tracking server in the compose stack), which no worker needs to wait for
            submit_ready()
            for name, out, seconds in finished:
                if board is not None:
                    board.finish(queue, name)  # its start shown; later events of it dropped
                with board.above() if board is not None else contextlib.nullcontext():
                    on_done(name, out, seconds)
        if pending:
            raise RuntimeError(f"stages {[s.name for s in pending]} wait for inputs that no stage produces")
    except BaseException:
        for fut in running:
            fut.cancel()
        raise
    finally:
        if board is not None:
            board.close()
