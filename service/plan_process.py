"""Planning in a process of its own: the API's second core plans while the first stores.

    python -m service.plan_process        # the plan server (the API starts it; not by hand)

**Why.**  Planning a submission (the Hydra composition of a new config, its checks, the
stage graph and its 17 SHA-256 keys) is CPU-bound Python: about a quarter of the API's CPU
per submission under load (py-spy, docs/service.md "Load").  In the API process it shares
one GIL with the event loop and the store, so a 2-core machine ran submissions on one
core.  The plan server runs the same :class:`~service.planning.Planner` in a second
interpreter; the API sends it each request body as soon as the request arrives
(:meth:`RemotePlanner.prefetch`), and by the time the submission reaches the head of the
store's queue its plan is usually ready.

**How.**  ``subprocess`` (fork + exec in C: nothing of the API's state, no SQLite
connection or lock, reaches the server), the settings through the environment as for the
stage server (no API token: the server needs none).  The server opens no database: it
only plans.  Frames on its stdin and stdout: a 4-byte big-endian length, then a pickle of
``(id, method, body's pickle)`` one way and ``(id, "ok", jobs)`` (:func:`to_wire`) /
``(id, "invalid", (field, reason, loc))`` / ``(id, "error", text)`` the other.  The
server answers in order, one request at a time; its log goes to ``planner.log`` in the
state folder.

**When it fails.**  A submission never fails because of the plan server: if it died, hangs
past ``TIMEOUT`` seconds, or answers with an error of its own, the API plans that request
in its own process (the same code and settings: the same plan) and starts a new server
for the next ones.  ``MOENERF_PLAN_PROCESS=false`` plans in the API process always;
unset, the server runs when the API may use two cores or more.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import pickle
import struct
import subprocess
import sys
import threading
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Any, BinaryIO

from service.errors import RequestInvalid
from service.planning import Planner
from service.settings import ENV_PREFIX, Settings
from service.stage_process import close_server
from service.store.values import NewJob, NewStage

log = logging.getLogger("service.plan_process")

_LENGTH = struct.Struct(">I")
METHODS = ("plan_job", "plan_sweep")


def write_frame(out: BinaryIO, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(_LENGTH.pack(len(data)) + data)
    out.flush()


def read_frame(src: BinaryIO) -> Any:
    """The next frame's object; EOFError when the pipe closed (mid-frame too)."""
    head = src.read(_LENGTH.size)
    if len(head) < _LENGTH.size:
        raise EOFError
    size = _LENGTH.unpack(head)[0]
    data = src.read(size)
    if len(data) < size:
        raise EOFError
    return pickle.loads(data)


def to_wire(jobs: list[NewJob]) -> list[tuple]:
    """A plan as the server sends it: the config and specs as their JSON text only (what the
    store writes), the rest as plain values.  Unpickling the dicts as well cost the API
    ~0.2 ms a job, a twentieth of its CPU per submission; text is copied, not rebuilt."""
    out = []
    for job in jobs:
        config_json = job.config_json if job.config_json is not None else json.dumps(job.config)
        stages = [(st.name, st.kind, st.key, list(st.deps), st.spec_json if st.spec_json is not None else json.dumps(st.spec))
                  for st in job.stages]
        out.append((job.request, list(job.overrides), job.name, job.plan_meta, config_json, stages))
    return out


def from_wire(planned: list[tuple]) -> list[NewJob]:
    """:func:`to_wire`'s jobs back as ``NewJob`` values whose config and specs are text only
    (``NewJob.config_value`` / ``NewStage.spec_value`` decode them)."""
    return [NewJob(request=request, overrides=overrides, config=None, name=name, plan_meta=meta, config_json=config_json,
                   stages=[NewStage(name=n, kind=k, key=key, deps=deps, spec=None, spec_json=text)
                           for n, k, key, deps, text in stages])
            for request, overrides, name, meta, config_json, stages in planned]


class PlannerGone(RuntimeError):
    """The plan server exited (or was stopped) before it answered."""


# ---- the server ---------------------------------------------------------------------------------


def serve() -> int:
    """Plan requests from stdin until it closes.  The frames' pipe is a private copy of fd 1;
    fd 1 itself goes to stderr, so nothing a library prints can corrupt a frame."""
    from service.settings import load_settings

    logging.basicConfig(level=logging.INFO, stream=sys.stderr, force=True,
                        format="%(asctime)s %(levelname)s [plan-server %(process)d] %(name)s: %(message)s")
    frames_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    frames_in = sys.stdin.buffer
    planner = Planner(load_settings())
    # the presets composed while the first requests are read (as the in-process planner does)
    threading.Thread(target=planner.prewarm, name="moenerf-prewarm", daemon=True).start()
    log.info("plan server ready")
    while True:
        try:
            ident, method, data = read_frame(frames_in)
        except EOFError:
            return 0
        try:
            if method not in METHODS:
                raise ValueError(f"unknown method {method!r}")
            result = getattr(planner, method)(pickle.loads(data))
            answer = (ident, "ok", to_wire(result if method == "plan_sweep" else [result]))
        except RequestInvalid as exc:
            answer = (ident, "invalid", (exc.field, exc.reason, exc.loc))
        except Exception as exc:  # noqa: BLE001 - the API plans this one itself and logs why
            log.exception("planning failed")
            answer = (ident, "error", f"{type(exc).__name__}: {str(exc)[:500]}")
        try:
            write_frame(frames_out, answer)
        except (BrokenPipeError, OSError):
            return 0


# ---- the API's side -------------------------------------------------------------------------------


class PlanServer:
    """One running ``python -m service.plan_process`` and the pipe to it; a reader thread
    resolves each request's future (in order: the server answers one at a time)."""

    def __init__(self, env: dict[str, str], log_path: Path):
        with open(log_path, "ab") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "service.plan_process"], env=env,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, close_fds=True)
        self._lock = threading.Lock()
        self._next = 0
        self._pending: dict[int, Future] = {}
        self._gone = False
        threading.Thread(target=self._read, name="moenerf-plan-reader", daemon=True).start()

    @property
    def pending(self) -> int:
        return len(self._pending)

    def alive(self) -> bool:
        return not self._gone and self.proc.poll() is None

    def submit(self, method: str, body: dict[str, Any]) -> Future:
        fut: Future = Future()
        try:
            data = pickle.dumps(body, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001 - e.g. too deep to pickle: planned in the API, which refuses it
            fut.set_exception(PlannerGone(f"cannot send the request: {type(exc).__name__}"))
            return fut
        with self._lock:
            if self._gone:
                fut.set_exception(PlannerGone("the plan server is not running"))
                return fut
            self._next += 1
            self._pending[self._next] = fut
            try:
                write_frame(self.proc.stdin, (self._next, method, data))
            except (BrokenPipeError, OSError, ValueError):
                self._pending.pop(self._next, None)
                fut.set_exception(PlannerGone("the plan server's pipe closed"))
        return fut

    def _read(self) -> None:
        try:
            while True:
                ident, status, value = read_frame(self.proc.stdout)
                with self._lock:
                    fut = self._pending.pop(ident, None)
                if fut is not None:
                    fut.set_result((status, value))
        except (EOFError, OSError, ValueError, pickle.UnpicklingError):
            pass
        with self._lock:
            self._gone = True
            waiting, self._pending = list(self._pending.values()), {}
        for fut in waiting:
            fut.set_exception(PlannerGone(f"the plan server exited (status {self.proc.poll()})"))

    def close(self, timeout: float = 5.0) -> None:
        close_server(self.proc, timeout)


class RemotePlanner(Planner):
    """The :class:`Planner` whose ``plan_job`` / ``plan_sweep`` run in the plan server; every
    other method (scenes, datasets) runs here.  A request the server cannot answer is planned
    here instead (module docstring)."""

    # seconds: a new config takes ~2 ms, a cold composition ~1 s, a 64-point sweep over new
    # config groups up to a minute; past this the server is taken for hung
    TIMEOUT = 300.0
    MAX_PREFETCH = 256  # requests sent ahead at most; past it a request waits its turn unsent

    def __init__(self, settings: Settings):
        super().__init__(settings)
        env = {k: v for k, v in os.environ.items() if not k.startswith(ENV_PREFIX)}
        env.update(settings.to_env())
        env.pop(ENV_PREFIX + "API_TOKENS", None)
        self._env = {**env, "PYTHONUNBUFFERED": "1"}
        self._log_path = settings.state_dir / "planner.log"
        self._server: PlanServer | None = None
        self._start_lock = threading.Lock()
        self._closed = False
        self.fallbacks = 0  # requests planned in this process because the server could not

    def _live_server(self) -> PlanServer | None:
        server = self._server
        if server is not None and server.alive():
            return server
        with self._start_lock:
            if self._closed:
                return None
            if self._server is None or not self._server.alive():
                if self._server is not None:
                    log.warning("the plan server exited (status %s); starting another", self._server.proc.poll())
                    self._server.close(timeout=1.0)
                self.settings.state_dir.mkdir(parents=True, exist_ok=True)
                self._server = PlanServer(self._env, self._log_path)
            return self._server

    def prewarm(self) -> None:
        """Start the server (it composes the presets itself); nothing is composed here."""
        self._live_server()

    def prefetch(self, method: str, body: dict[str, Any]) -> Future | None:
        """Send ``body`` to the server now; the future's result is ``(status, value)``.  None
        when too many are in flight or no server can run (the request is planned on demand)."""
        server = self._live_server()
        if server is None or server.pending >= self.MAX_PREFETCH:
            return None
        return server.submit(method, body)

    def resolve(self, method: str, body: dict[str, Any], fut: Future | None) -> list:
        """The ``NewJob`` list of ``body``: from the server's answer to ``fut`` (sent now if
        None), or planned here when it has none to give."""
        if fut is None:
            server = self._live_server()
            fut = server.submit(method, body) if server is not None else None
        if fut is not None:
            try:
                status, value = fut.result(timeout=self.TIMEOUT)
            except FutureTimeout:
                log.warning("the plan server took over %.0f s; planning here and restarting it", self.TIMEOUT)
                self._kill()
            except PlannerGone as exc:
                log.warning("%s; planning here", exc)
            else:
                if status == "ok":
                    return from_wire(value)
                if status == "invalid":
                    field, reason, loc = value
                    raise RequestInvalid(field, reason, loc)
                log.warning("the plan server could not plan a request (%s); planning it here", value)
        self.fallbacks += 1
        result = getattr(super(), method)(body)
        return result if method == "plan_sweep" else [result]

    def plan_job(self, body: dict[str, Any]):
        return self.resolve("plan_job", body, None)[0]

    def plan_sweep(self, body: dict[str, Any]) -> list:
        return self.resolve("plan_sweep", body, None)

    def _kill(self) -> None:
        server = self._server
        if server is not None:
            with contextlib.suppress(OSError):
                server.proc.kill()

    def close(self) -> None:
        with self._start_lock:
            self._closed = True
            server, self._server = self._server, None
        if server is not None:
            server.close()


if __name__ == "__main__":
    sys.exit(serve())
