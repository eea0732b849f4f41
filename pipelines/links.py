"""Where to look: the MLflow UI command and direct links to a pipeline's runs.

The URL formats are MLflow 3.18's UI routes (a hash router; ``mlflow/server/js`` of the installed
package: ``getExperimentPageRoute``, ``getRunPageRoute``, ``getCompareRunPageRoute``):

- experiment: ``#/experiments/<id>``; ``workflowType=machine_learning`` opens it in the
  machine-learning mode instead of 3.x's GenAI default, ``compareRunsMode=CHART`` opens the chart
  view (``TABLE`` is the default; the UI's ``compareRunsMode`` query key), ``searchFilter`` filters
  the runs table;
- run: ``#/experiments/<id>/runs/<run id>``;
- compare: ``#/compare-runs?runs=[ids as JSON]&experiments=[ids as JSON]``.

The UI reads ``workflowType`` from the query of any route (it then shows a run's description and
the "Model training" sidebar instead of the GenAI one), so every link carries it.

The experiment is also tagged ``mlflow.experimentKind=custom_model_development`` (what the UI's
"experiment type" setting writes), so it opens in that mode without the query parameter too.
"""

from __future__ import annotations

import json
import urllib.parse
from typing import Any

DEFAULT_UI_PORT = 5000  # `mlflow ui`'s default
ML_MODE = "machine_learning"
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"


def ui_command(tracking: dict[str, Any] | None, port: int = DEFAULT_UI_PORT) -> str | None:
    """The command that serves this store in the MLflow UI (None for a tracking server: it is the UI)."""
    if not tracking or tracking["uri"].startswith(("http://", "https://")):
        return None
    port_arg = "" if port == DEFAULT_UI_PORT else f" --port {port}"
    return f"mlflow ui --backend-store-uri {tracking['uri']}{port_arg}"


def ui_base(tracking: dict[str, Any] | None, port: int = DEFAULT_UI_PORT) -> str | None:
    """The UI's address: the tracking server itself, or where :func:`ui_command` serves it."""
    if not tracking:
        return None
    uri = tracking["uri"]
    if uri.startswith(("http://", "https://")):
        return uri.rstrip("/")
    return f"http://127.0.0.1:{port}"


def _query(params: dict[str, str]) -> str:
    return urllib.parse.urlencode(params, quote_via=urllib.parse.quote)


def experiment_url(base: str, experiment_id: str, **params: str) -> str:
    return f"{base}/#/experiments/{experiment_id}?{_query({'workflowType': ML_MODE, **params})}"


def run_url(base: str, experiment_id: str, run_id: str) -> str:
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}?{_query({'workflowType': ML_MODE})}"


def compare_url(base: str, experiment_id: str, run_ids: list[str]) -> str:
    ids = json.dumps(list(run_ids), separators=(",", ":"))
    return f"{base}/#/compare-runs?{_query({'runs': ids, 'experiments': json.dumps([experiment_id]), 'workflowType': ML_MODE})}"


def evaluate_filter(parent_run_id: str) -> str:
    """The runs-table filter for the evaluate stages a pipeline run ran itself."""
    return f"tags.`mlflow.parentRunId` = '{parent_run_id}' and tags.`moenerf.kind` = 'evaluate'"


def evaluations_url(base: str, experiment_id: str, parent_run_id: str) -> str:
    """Known before any stage ran: the chart view of this pipeline's evaluate runs."""
    # the runs tab's own route: /experiments/<id> redirects there and drops searchFilter on the way
    query = _query({"workflowType": ML_MODE, "searchFilter": evaluate_filter(parent_run_id), "compareRunsMode": "CHART"})
    return f"{base}/#/experiments/{experiment_id}/runs?{query}"


def start_lines(tracking: dict[str, Any] | None, experiment_id: str | None, run_id: str | None,
                port: int = DEFAULT_UI_PORT) -> list[str]:
    """What a pipeline prints when it starts: how to open the UI and where its runs will be."""
    base = ui_base(tracking, port)
    if not base or not experiment_id or not run_id:
        return []
    lines = []
    cmd = ui_command(tracking, port)
    if cmd:
        lines.append(f"MLflow UI:   {cmd}")
    lines += [f"experiment:  {experiment_url(base, experiment_id)}",
              f"this run:    {run_url(base, experiment_id, run_id)}",
              f"evaluations: {evaluations_url(base, experiment_id, run_id)}"]
    return lines


def evaluate_run_ids(outputs: dict[str, dict[str, Any]]) -> list[str]:
    """The runs of this pipeline's evaluate stages, cached ones included (they point at the run
    that computed them), in plan order."""
    return [o["run_id"] for name, o in outputs.items() if name.startswith("evaluate/") and o.get("run_id")]


def final_compare_url(summary: dict[str, Any], port: int = DEFAULT_UI_PORT) -> str | None:
    """The compare page of a finished pipeline's evaluate runs (from :func:`pipelines.run.pipeline_summary`)."""
    from pipelines.tracking import Tracker

    base = ui_base(summary.get("tracking"), port)
    ids = [s["run_id"] for name, s in summary["stages"].items() if name.startswith("evaluate/") and s.get("run_id")]
    if not base or not ids:
        return None
    return compare_url(base, Tracker(summary["tracking"]).experiment_id, ids)
