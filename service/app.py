"""The FastAPI app: ``uvicorn service.app:app`` (settings from ``MOENERF_*``, docs/service.md).

The API process stores jobs and publishes them; it never trains and never imports torch
(workers do, in their pool processes).  In the embedded mode (no broker configured) it
starts one local Celery worker process next to itself and stops it on shutdown.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from service.api.jobs import router
from service.api.schemas import HealthOut
from service.auth import TokenRegistry, local_token, parse_tokens
from service.jobs import JobStore
from service.orchestrate import CeleryDispatcher, Dispatcher, DispatchLoop
from service.planning import Planner
from service.settings import CONTROL_QUEUE, STAGE_QUEUE, Settings, load_settings

log = logging.getLogger("service.app")
API_VERSION = "1.0"


class BodySizeLimit:
    """ASGI middleware: 413 for a body over ``max_bytes``, declared or streamed.

    The body is read here first (it is small by definition) and replayed to the app, so
    the app never sees a partial body and the 413 is sent before any route runs."""

    def __init__(self, app: Any, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._reject(scope, send)
            return
        messages, size = [], 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                await self._reject(scope, send)
                return
            if not message.get("more_body", False):
                break
        replay = iter(messages)

        async def replay_receive() -> dict:
            try:
                return next(replay)
            except StopIteration:
                return await receive()

        await self.app(scope, replay_receive, send)

    async def _reject(self, scope: dict, send: Any) -> None:
        response = JSONResponse({"detail": f"request body larger than {self.max_bytes} bytes"}, status_code=413)
        await response(scope, _no_receive, send)


async def _no_receive() -> dict:
    return {"type": "http.disconnect"}


class EmbeddedWorker:
    """One Celery worker process started and stopped with the API (embedded mode only)."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = {**os.environ, **self.settings.to_env()}
        cmd = [sys.executable, "-m", "celery", "-A", "service.worker", "worker", "--loglevel=INFO",
               "-Q", f"{STAGE_QUEUE},{CONTROL_QUEUE}", "--concurrency", str(self.settings.worker_concurrency),
               "-O", "fair", "-n", f"embedded-{os.getpid()}@%h"]
        log_path = self.settings.state_dir / "worker.log"
        with open(log_path, "ab") as out:
            self.proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                         preexec_fn=_die_with_parent)
        log.info("embedded worker started (pid %d, log %s)", self.proc.pid, log_path)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace: float = 10.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)  # warm shutdown: a short stage may finish
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and self.proc.poll() is None:
            time.sleep(0.1)
        if self.proc.poll() is None:
            # A long stage is killed; it resumes from its checkpoint when the API starts again.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)


def _die_with_parent() -> None:
    """Linux: the worker gets SIGTERM (warm shutdown) if the API dies without stopping it."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def create_app(
    settings: Settings | None = None,
    *,
    dispatcher: Dispatcher | None = None,
    planner: Planner | None = None,
    embedded_worker: bool | None = None,
) -> FastAPI:
    """Build the app.  ``dispatcher``/``planner`` replace the Celery publisher and the
    Hydra planner (tests); ``embedded_worker`` overrides the settings' choice."""
    settings = settings or load_settings()
    run_worker = settings.runs_embedded_worker if embedded_worker is None else embedded_worker

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not logging.getLogger().handlers:  # uvicorn configures only its own loggers
            logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        settings.prepare_dirs()
        pairs = parse_tokens(settings.api_tokens.get_secret_value())
        store = JobStore(settings.db_url)
        store.create_schema()
        app.state.settings = settings
        app.state.store = store
        app.state.tokens = TokenRegistry(pairs or [local_token(settings.state_dir)])
        app.state.planner = planner or Planner(settings)
        if dispatcher is None:
            from service.worker import make_celery  # the publishing side only: no task runs here

            app.state.dispatcher = CeleryDispatcher(make_celery(settings))
        else:
            app.state.dispatcher = dispatcher
        worker = EmbeddedWorker(settings) if run_worker else None
        if worker is not None:
            # The embedded broker forgets messages a dead worker had taken: re-dispatch every
            # active job (old rounds are dropped, finished stages skipped, others resume).
            redone = store.redispatch_active()
            if redone:
                log.info("re-dispatching %d active job(s) after a restart", len(redone))
            worker.start()
        app.state.embedded_worker = worker
        loop = DispatchLoop(store, app.state.dispatcher, settings.dispatch_poll_seconds)
        app.state.dispatch_loop = loop
        loop.start()
        try:
            yield
        finally:
            loop.stop()
            if worker is not None:
                worker.stop()
            store.dispose()

    app = FastAPI(
        title="moenerf service",
        version=API_VERSION,
        description="Submit and follow MoE-NeRF pipeline jobs. Send `Authorization: Bearer <token>` "
                    "(tokens come from MOENERF_API_TOKENS).",
        lifespan=lifespan,
    )
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.include_router(router)

    @app.get("/health", response_model=HealthOut, tags=["health"])
    def health(request: Request) -> HealthOut:
        try:
            request.app.state.store.ping()
            database = "ok"
        except Exception as exc:  # noqa: BLE001 - report, do not raise
            database = f"error: {type(exc).__name__}"
        worker = request.app.state.embedded_worker
        worker_state = None if worker is None else ("alive" if worker.alive() else "dead")
        ok = database == "ok" and worker_state != "dead"
        return HealthOut(status="ok" if ok else "degraded", database=database, embedded_worker=worker_state)

    return app


app = create_app()  # what `uvicorn service.app:app` serves; nothing starts before its lifespan
