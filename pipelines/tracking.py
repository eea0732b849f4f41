"""MLflow tracking for pipelines and stages, through ``MlflowClient`` only.

Why the client and not ``mlflow.start_run``: the fluent API keeps an active-run stack in
the process, which leaks between the jobs of a multirun that share a process and cannot
express "child of a run created in another process".  Here every run is created with an
explicit experiment and ``mlflow.parentRunId`` tag, and ended explicitly -- nothing is
global, so a sweep's parent, its jobs and their stages nest across processes (joblib,
submitit, Celery workers) by passing run ids around.

Where runs go (:func:`resolve_tracking`): ``tracking.uri`` from the config, else
``$MLFLOW_TRACKING_URI``, else a SQLite store ``<workdir>/mlflow.db`` with artifacts
under ``<workdir>/mlartifacts`` (never MLflow's deprecated file store).
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any, Callable

from moenerf.text import exception_line

PARENT_TAG = "mlflow.parentRunId"
RUN_NAME_TAG = "mlflow.runName"
FAILURE_TAG = "failure_reason"
STAGE_KEY_TAG = "moenerf.stage_key"
MAX_PARAM_LEN = 6000  # mlflow.utils.validation.MAX_PARAM_VAL_LENGTH
MAX_KEY_LEN = 250
BATCH = 100


def resolve_tracking(conf: dict[str, Any] | None, workdir: str | Path) -> dict[str, Any] | None:
    """The tracking dict every stage receives (serialisable), or None when tracking is off."""
    if not conf or not conf.get("enabled", True):
        return None
    workdir = Path(workdir).resolve()
    uri = conf.get("uri") or os.environ.get("MLFLOW_TRACKING_URI")
    artifact_location = conf.get("artifact_location")
    if not uri:
        workdir.mkdir(parents=True, exist_ok=True)
        uri = f"sqlite:///{workdir / 'mlflow.db'}"
        artifact_location = artifact_location or (workdir / "mlartifacts").as_uri()
    return {"uri": uri, "experiment": conf.get("experiment") or "moenerf", "artifact_location": artifact_location,
            "log_checkpoints": bool(conf.get("log_checkpoints", True))}


def _sanitize_key(key: str) -> str:
    key = re.sub(r"[^\w\-./ :]", "_", str(key))
    return key[:MAX_KEY_LEN]


def _param_value(v: Any) -> str:
    s = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= MAX_PARAM_LEN else s[: MAX_PARAM_LEN - 3] + "..."


class Tracker:
    """One store + one experiment.  Thread- and process-safe as far as the store is."""

    def __init__(self, tracking: dict[str, Any]) -> None:
        from mlflow import MlflowClient

        self.tracking = dict(tracking)
        self.client = MlflowClient(tracking_uri=tracking["uri"])
        self._experiment_id: str | None = None

    # ---- experiment -------------------------------------------------------------------------------
    @property
    def experiment_id(self) -> str:
        if self._experiment_id is None:
            name = self.tracking["experiment"]
            exp = self._retry(self.client.get_experiment_by_name, name)
            if exp is None:
                try:
                    location = self.tracking.get("artifact_location")
                    if location:
                        location = location.rstrip("/") + "/" + re.sub(r"[^\w\-.]", "_", name)
                    self._experiment_id = self._retry(self.client.create_experiment, name, artifact_location=location)
                except Exception:  # created by a concurrent process in the meantime
                    exp = self._retry(self.client.get_experiment_by_name, name)
                    if exp is None:
                        raise
                    self._experiment_id = exp.experiment_id
            else:
                self._experiment_id = exp.experiment_id
        return self._experiment_id

    # ---- runs ----------------------------------------------------------------------------------------
    def start_run(self, name: str, parent_run_id: str | None = None, tags: dict[str, Any] | None = None) -> str:
        all_tags = {RUN_NAME_TAG: name, **{k: str(v) for k, v in (tags or {}).items()}}
        if parent_run_id:
            all_tags[PARENT_TAG] = parent_run_id
        run = self._retry(self.client.create_run, self.experiment_id, tags=all_tags, run_name=name)
        return run.info.run_id

    def end_run(self, run_id: str, status: str = "FINISHED", reason: str | BaseException | None = None) -> None:
        if reason is not None:
            text = exception_line(reason) if isinstance(reason, BaseException) else str(reason)
            self.set_tags(run_id, {FAILURE_TAG: text})
        self._retry(self.client.set_terminated, run_id, status)

    def fail_stale(self, stage_key: str, reason: str) -> list[str]:
        """Runs of this stage key still RUNNING: their process died without ending them (SIGKILL,
        power loss).  The caller holds the stage lock, so no live process owns them."""
        runs = self._retry(self.client.search_runs, [self.experiment_id],
                           filter_string=f"tags.`{STAGE_KEY_TAG}` = '{stage_key}' and attributes.status = 'RUNNING'")
        for run in runs:
            self.end_run(run.info.run_id, "FAILED", reason)
        return [r.info.run_id for r in runs]

    # ---- data ------------------------------------------------------------------------------------------
    def log_params(self, run_id: str, params: dict[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(_sanitize_key(k), _param_value(v)) for k, v in params.items()]
        for i in range(0, len(items), BATCH):
            self._retry(self.client.log_batch, run_id, params=items[i : i + BATCH])

    def set_tags(self, run_id: str, tags: dict[str, Any]) -> None:
        from mlflow.entities import RunTag

        items = [RunTag(_sanitize_key(k), str(v)[:8000]) for k, v in tags.items()]
        for i in range(0, len(items), BATCH):
            self._retry(self.client.log_batch, run_id, tags=items[i : i + BATCH])

    def log_metrics(self, run_id: str, metrics: dict[str, float], step: int = 0) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(_sanitize_key(k), float(v), now, int(step)) for k, v in metrics.items()
                 if isinstance(v, (int, float)) and not isinstance(v, bool) and v == v]
        for i in range(0, len(items), 1000):
            self._retry(self.client.log_batch, run_id, metrics=items[i : i + 1000])

    def log_metric_records(self, run_id: str, records: list[tuple[int, dict[str, float]]]) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(_sanitize_key(k), float(v), now, int(step)) for step, rec in records for k, v in rec.items()
                 if isinstance(v, (int, float)) and not isinstance(v, bool) and v == v]
        for i in range(0, len(items), 1000):
            self._retry(self.client.log_batch, run_id, metrics=items[i : i + 1000])

    def log_artifact(self, run_id: str, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            self._retry(self.client.log_artifacts, run_id, str(path), artifact_path)
        elif path.is_file():
            self._retry(self.client.log_artifact, run_id, str(path), artifact_path)

    def log_dict(self, run_id: str, obj: Any, artifact_file: str) -> None:
        self._retry(self.client.log_dict, run_id, obj, artifact_file)

    def children(self, run_id: str) -> list[Any]:
        return list(self._retry(self.client.search_runs, [self.experiment_id], filter_string=f"tags.`{PARENT_TAG}` = '{run_id}'"))

    def ui_link(self, run_id: str) -> str | None:
        uri = self.tracking["uri"]
        if uri.startswith(("http://", "https://")):
            return f"{uri.rstrip('/')}/#/experiments/{self.experiment_id}/runs/{run_id}"
        return None

    @staticmethod
    def _retry(fn: Callable, *args, **kwargs):
        # SQLite stores answer "database is locked" when parallel jobs write at the same moment
        delay = 0.2
        for attempt in range(8):
            try:
                return fn(*args, **kwargs)
            except Exception as exc:  # MlflowException wraps the driver's OperationalError
                if "locked" not in str(exc).lower() or attempt == 7:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, 5.0)


class MetricBuffer:
    """``on_log(step, metrics)`` callback that batches stepped metrics to one run (a call per
    training log line would cost a store round trip each)."""

    def __init__(self, tracker: Tracker | None, run_id: str | None, prefix: str = "", flush_every_s: float = 10.0) -> None:
        self.tracker, self.run_id, self.prefix = tracker, run_id, prefix
        self.flush_every_s = flush_every_s
        self._pending: list[tuple[int, dict[str, float]]] = []
        self._last = time.monotonic()

    def __call__(self, step: int, metrics: dict[str, Any]) -> None:
        if self.tracker is None:
            return
        self._pending.append((int(step), {f"{self.prefix}{k}": v for k, v in metrics.items() if k != "step"}))
        if time.monotonic() - self._last >= self.flush_every_s:
            self.flush()

    def flush(self) -> None:
        if self.tracker is not None and self._pending:
            pending, self._pending = self._pending, []
            self.tracker.log_metric_records(self.run_id, pending)
        self._last = time.monotonic()


def local_ui_hint(tracking: dict[str, Any] | None) -> str | None:
    """The command that opens a local store in the MLflow UI."""
    if not tracking:
        return None
    uri = tracking["uri"]
    if uri.startswith("sqlite:"):
        # runs of a local store carry file: artifact URIs, which the UI reads directly
        return f"mlflow ui --backend-store-uri {uri}"
    return uri
