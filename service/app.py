"""The FastAPI app: ``uvicorn service.app:app`` (settings from ``MOENERF_*``, docs/service.md).

The API process stores jobs and has them run; it never trains and never imports torch or
mlflow.  Two ways to run them:

- embedded mode (no broker configured): the API's executor thread starts each ready stage
  as a process of its own (:mod:`service.executor`);
- stack mode (``MOENERF_BROKER_URL``): a dispatch loop publishes each stored job's stage
  graph to Celery (:mod:`service.orchestrate`), workers elsewhere run it.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError

from service.api.docs import install_docs
from service.api.routes import router, submit_queue
from service.api.schemas import HealthOut
from service.auth import TokenRegistry, local_token, parse_tokens
from service.middleware import BodySizeLimit, validation_error
from service.orchestrate import CeleryDispatcher, Dispatcher, DispatchLoop
from service.planning import Planner
from service.settings import Settings, load_settings
from service.store import JobStore

log = logging.getLogger("service.app")
API_VERSION = "1.1"


class Runner:
    """What the routes tell about new and cancelled jobs, whichever mode runs them."""

    def __init__(self, loop: DispatchLoop | None = None, dispatcher: Dispatcher | None = None, executor: Any = None):
        self.loop, self.dispatcher, self.executor = loop, dispatcher, executor

    def submitted(self) -> None:
        if self.loop is not None:
            self.loop.wake()
        if self.executor is not None:
            self.executor.wake()

    def cancelled(self, job_id: str, task_ids: list[str]) -> None:
        if self.dispatcher is not None:
            self.dispatcher.revoke(task_ids)
            close = getattr(self.dispatcher, "close", None)
            if close is not None:
                close(job_id)  # end the job's MLflow runs even when no stage of it runs
        if self.executor is not None:
            self.executor.wake()  # its next pass ends the job's MLflow runs


def make_planner(settings: Settings) -> Planner:
    """The plan server's client when settings ask for it (service.plan_process), else the
    planner in this process."""
    if settings.plans_in_own_process:
        from service.plan_process import RemotePlanner

        return RemotePlanner(settings)
    return Planner(settings)


def create_app(
    settings: Settings | None = None,
    *,
    dispatcher: Dispatcher | None = None,
    planner: Planner | None = None,
    embedded_worker: bool | None = None,
) -> FastAPI:
    """Build the app.  ``dispatcher``/``planner`` replace the Celery publisher and the Hydra
    planner (tests); ``embedded_worker=False`` starts no stage process in embedded mode."""
    settings = settings or load_settings()
    run_stages = settings.runs_embedded_worker if embedded_worker is None else embedded_worker and settings.is_embedded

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
        app.state.planner = planner or make_planner(settings)
        app.state.submit_queue = submit_queue(settings.db_url)
        threading.Thread(target=app.state.planner.prewarm, name="moenerf-prewarm", daemon=True).start()
        loop = executor = None
        chosen = dispatcher
        if chosen is None and not settings.is_embedded:
            from service.worker import make_celery  # the publishing side only: no task runs here

            chosen = CeleryDispatcher(make_celery(settings))
        if chosen is not None:
            loop = DispatchLoop(store, chosen, settings.dispatch_poll_seconds)
            loop.start()
        elif run_stages:
            from service.executor import LocalExecutor

            executor = LocalExecutor(settings, store)
            executor.start()
        app.state.dispatcher = chosen
        app.state.dispatch_loop = loop
        app.state.executor = executor
        app.state.runner = Runner(loop, chosen, executor)
        try:
            yield
        finally:
            if loop is not None:
                loop.stop()
            if executor is not None:
                executor.stop()
            app.state.planner.close()
            store.dispose()

    app = FastAPI(
        title="moenerf service",
        version=API_VERSION,
        description="Submit and follow MoE-NeRF pipeline jobs. Send `Authorization: Bearer <token>` "
                    "(tokens come from MOENERF_API_TOKENS; in the embedded mode without it, from "
                    "`.moenerf-service/api-token`): use **Authorize** above.",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.include_router(router)
    install_docs(app)

    @app.get("/health", response_model=HealthOut, tags=["health"])
    def health(request: Request) -> HealthOut:
        try:
            request.app.state.store.ping()
            database = "ok"
        except Exception as exc:  # noqa: BLE001 - report, do not raise
            database = f"error: {type(exc).__name__}"
        executor = request.app.state.executor
        worker_state = None if executor is None else ("alive" if executor.alive() else "dead")
        ok = database == "ok" and worker_state != "dead"
        return HealthOut(status="ok" if ok else "degraded", database=database, embedded_worker=worker_state)

    return app


app = create_app()  # what `uvicorn service.app:app` serves; nothing starts before its lifespan
