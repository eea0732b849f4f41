"""Service configuration, read from ``MOENERF_*`` environment variables.

Every field below maps to one environment variable: ``MOENERF_`` + the field name in upper
case (``database_url`` -> ``MOENERF_DATABASE_URL``).  ``docs/service.md`` lists them; a test
checks that the list, ``docker-compose.yml`` and this class agree.

Left unset, everything lands in one local state folder (``MOENERF_STATE_DIR``, default
``.moenerf-service`` in the current directory): the SQLite job database, the SQLite MLflow
store and the stage working folder.  That is the embedded mode: ``uvicorn service.app:app``
on a laptop with no server, the API running the stage graph itself, one forked process
per stage (``service.executor``).  The compose stack points the same variables at
PostgreSQL, Redis and an MLflow server.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "MOENERF_"
REPO_ROOT = Path(__file__).resolve().parent.parent

# Queue names; a deployment may run separate workers per queue.
STAGE_QUEUE = "moenerf.stages"
CONTROL_QUEUE = "moenerf.control"


def usable_cores() -> int:
    """The cores this process may run on (its affinity: a container's cpuset, ``taskset``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity call (macOS)
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """All knobs of the API and the workers (one object, shared by both)."""

    # an empty variable is an unset one: compose passes `${MOENERF_X:-}` through when .env has none
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", env_ignore_empty=True)

    # --- where state lives -------------------------------------------------------------
    state_dir: Path = Field(Path(".moenerf-service"), description="local state folder (embedded defaults)")
    database_url: str | None = Field(None, description="job records (SQLAlchemy URL); default SQLite in state_dir")
    broker_url: str | None = Field(None, description="Celery broker (stack mode); unset: the embedded executor")
    result_backend: str | None = Field(None, description="Celery results (chords need one), with broker_url")
    workdir: Path | None = Field(None, description="stage working folder and cache, shared by all workers")
    data_root: Path | None = Field(None, description="folder whose sub-folders are the usable datasets")
    conf_dir: Path = Field(REPO_ROOT / "conf", description="Hydra config folder (built-in scenes: conf/scene)")

    # --- MLflow --------------------------------------------------------------------------
    mlflow_tracking_uri: str | None = Field(None, description="tracking store; default sqlite in state_dir")
    mlflow_ui_url: str | None = Field(None, description="base URL of the MLflow UI used for links")
    tracking_enabled: bool = Field(True, description="false: stages run without MLflow (tests)")

    # --- security ------------------------------------------------------------------------
    api_tokens: SecretStr = Field(SecretStr(""), description="comma list of name:token")
    max_body_bytes: int = Field(64 * 1024, ge=1024, description="largest accepted request body")

    # --- workers -------------------------------------------------------------------------
    embedded_worker: bool | None = Field(None, description="embedded mode: false = the API starts no stage process")
    worker_concurrency: int | None = Field(None, ge=1, le=256,
                                           description="stages at once (embedded executor, Celery pool); unset: the usable cores")
    worker_max_tasks_per_child: int = Field(1, ge=1, description="fresh process per stage frees its memory")
    visibility_timeout: int = Field(172800, ge=1, description="Redis redelivery delay (s); above the longest stage")
    unacked_restore_interval: int = Field(10, ge=1, description="Redis sweep period for unacked messages (s)")
    stage_max_attempts: int = Field(3, ge=1, description="starts of one stage before it fails (worker lost)")
    stage_lock_ttl: float = Field(120.0, gt=0, description="stage lock lease (s), renewed by a heartbeat")
    lock_retry_seconds: float = Field(5.0, gt=0, description="wait before retrying a stage whose lock is held")
    stage_runner: str | None = Field(None, description="module:function replacing pipelines.stages.run_stage (tests)")
    dispatch_poll_seconds: float = Field(5.0, gt=0, description="period of the API's undispatched-job sweep")
    max_sweep_jobs: int = Field(64, ge=1)
    plan_process: bool | None = Field(None, description="plan submissions in a process of their own "
                                      "(service.plan_process); unset: when the API may use 2 cores or more")
    torch_threads: int | None = Field(None, ge=1,
                                      description="torch.set_num_threads in each stage task; unset: the cores / the concurrency")

    @field_validator("state_dir", "workdir", "data_root", "conf_dir", mode="after")
    @classmethod
    def _absolute(cls, value: Path | None) -> Path | None:
        # Absolute so a worker started from another folder (the embedded one) sees the same files.
        return None if value is None else Path(os.path.abspath(os.path.expanduser(value)))

    # --- resolved values (embedded defaults filled in) -----------------------------------
    @property
    def stage_concurrency(self) -> int:
        """Stages at once: ``worker_concurrency``, or one per core this process may use (the
        pipelines' measured split on 2 cores: two stages of one thread beat one of two,
        conf/experiment/quick.yaml)."""
        return int(self.worker_concurrency or usable_cores())

    @property
    def stage_threads(self) -> int:
        """Torch threads of each stage: ``torch_threads``, or the cores shared among the stages."""
        return int(self.torch_threads or max(1, usable_cores() // self.stage_concurrency))

    @property
    def plans_in_own_process(self) -> bool:
        """``plan_process``, or (unset) whether a second core is there to plan on."""
        return self.plan_process if self.plan_process is not None else usable_cores() >= 2

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{self.state_dir / 'jobs.sqlite'}"

    @property
    def work_root(self) -> Path:
        return self.workdir or self.state_dir / "work"

    @property
    def datasets_root(self) -> Path:
        return self.data_root or self.state_dir / "datasets"

    @property
    def tracking_uri(self) -> str:
        return self.mlflow_tracking_uri or f"sqlite:///{self.state_dir / 'mlflow.db'}"

    @property
    def ui_url(self) -> str | None:
        if self.mlflow_ui_url:
            return self.mlflow_ui_url.rstrip("/")
        if self.tracking_uri.startswith(("http://", "https://")):
            return self.tracking_uri.rstrip("/")
        return None  # a SQLite store has no UI until someone runs `mlflow ui` on it

    @property
    def is_embedded(self) -> bool:
        """No broker configured: the API runs the stage graph itself (service.executor)."""
        return not self.broker_url

    @property
    def runs_embedded_worker(self) -> bool:
        """The API starts stage processes (embedded mode, unless MOENERF_EMBEDDED_WORKER=false)."""
        return self.is_embedded and self.embedded_worker is not False

    def prepare_dirs(self) -> None:
        for path in (self.state_dir, self.work_root, self.datasets_root):
            path.mkdir(parents=True, exist_ok=True)

    def to_env(self) -> dict[str, str]:
        """The environment that reproduces these settings in another process (a worker)."""
        env: dict[str, str] = {}
        for name, value in self.model_dump().items():
            if value is None:
                continue
            if isinstance(value, SecretStr):
                value = value.get_secret_value()
            elif isinstance(value, bool):
                value = "true" if value else "false"
            env[ENV_PREFIX + name.upper()] = str(value)
        env[ENV_PREFIX + "API_TOKENS"] = self.api_tokens.get_secret_value()
        return env

    def secrets(self) -> list[str]:
        """Strings that must never reach a log line or a job record."""
        from service.auth import parse_tokens  # local: auth imports settings

        out = [token for _, token in parse_tokens(self.api_tokens.get_secret_value())]
        for url in (self.database_url, self.broker_url, self.result_backend, self.mlflow_tracking_uri):
            password = _url_password(url)
            if password:
                out.append(password)
        return out


def _url_password(url: str | None) -> str | None:
    if not url or "://" not in url:
        return None
    netloc = url.split("://", 1)[1].split("/", 1)[0]
    if "@" not in netloc:
        return None
    userinfo = netloc.rsplit("@", 1)[0]
    return userinfo.split(":", 1)[1] if ":" in userinfo else None


def env_names() -> list[str]:
    """Every environment variable the settings read (documented in docs/service.md)."""
    return sorted(ENV_PREFIX + name.upper() for name in Settings.model_fields)


def load_settings(**overrides: Any) -> Settings:
    return Settings(**overrides)
