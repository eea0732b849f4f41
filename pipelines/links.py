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

The comparison at first sight (``comparison`` link): the runs table's columns, its expanded rows
and the chart cards are browser state (``localStorage``), and a first visit shows one collapsed
parent row with the attribute columns only (Source, Models, Dataset).  What the UI reads from
the server instead is a *shared view*: ``?viewStateShareKey=<key>`` on the runs route loads the
experiment tag ``mlflow.sharedViewState.<key>`` (an envelope ``{name, createdAt, updatedAt,
state}`` whose ``state`` is the JSON of the search facets -- ``searchFilter``, ``orderByKey``,
``orderByAsc`` -- and of the UI state -- ``selectedColumns``, ``compareRunCharts``,
``compareRunSections``, ...; the UI's own "Share" writes the same).  The UI ignores the key when
the URL also carries a search facet, so the link carries nothing else but ``workflowType`` and
``compareRunsMode``.  Each pipeline run writes one such view (:func:`comparison_view`): its
evaluate runs listed flat, best test PSNR first, with PSNR, GFLOPs per image and the other
headline metrics as columns, and in the chart view a PSNR-against-GFLOPs scatter first (its
axes fitted to the data, so 1 dB shows; bar charts start at zero).
"""

from __future__ import annotations

import json
import re
import urllib.parse
from typing import Any

DEFAULT_UI_PORT = 5000  # `mlflow ui`'s default
ML_MODE = "machine_learning"
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
SHARED_VIEW_TAG = "mlflow.sharedViewState."  # + the share key: an experiment tag the UI reads
SHARE_KEY_PARAM = "viewStateShareKey"
MAX_EXPERIMENT_TAG_LEN = 20000  # mlflow.utils.validation.MAX_EXPERIMENT_TAG_VAL_LENGTH (3.18)
# the evaluate runs' metrics (pipelines.results.summarize_results) shown as columns, in this order
COMPARISON_COLUMNS = ("psnr", "gflops_per_image", "val_psnr", "ssim", "lpips", "nonzero_parameters",
                      "render_seconds_per_image")
COLUMN_WIDTH = 120  # pixels
COMPARISON_SECTION = "Comparison"  # sorts before the image sections (gate, view) and "Model metrics"
RENDERS_SECTION = "Comparison: renders"  # truth | prediction over error | scale, a column per model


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


def share_key(parent_run_id: str) -> str:
    """The shared view's key (URL parameter and tag suffix): one per pipeline run."""
    return "moenerf-" + re.sub(r"[^\w\-]", "_", parent_run_id)


def column_key(kind: str, name: str) -> str:
    """The UI's canonical column key (``makeCanonicalSortKey``): ``metrics.`psnr```."""
    return f"{kind}.`{name}`"


def runs_filter(run_ids: list[str]) -> str:
    """The runs-table filter for exactly these runs (a finished pipeline's evaluate runs, cached ones
    included: those belong to the pipeline run that computed them)."""
    return "attributes.run_id IN (" + ", ".join(f"'{r}'" for r in run_ids) + ")"


def _image_card(uuid: str, section: str, keys: list[str]) -> dict[str, Any]:
    # RunsChartsImageCardConfig; showRunParams off: the card would print every param of every run
    # (16 for an evaluate stage) above its image, pushing the image out of the card
    return {"uuid": uuid, "type": "IMAGE", "isGenerated": False, "deleted": False, "metricSectionId": section,
            "runsCountToCompare": 100, "imageKeys": list(keys), "step": 0, "showRunParams": False}


def comparison_state(search_filter: str, image_keys: list[str] = ()) -> dict[str, Any]:
    """The runs page's state for comparing a pipeline's models (see the module doc).  With the
    evaluate stages' ``log_image`` keys known (at the end), the chart view also gets one card of
    every ``view/*`` key, a row per view and a column per model, and the per-key cards the UI would
    generate, without the params caption."""
    section = f"{COMPARISON_SECTION.lower()}-section"
    columns = [column_key("metrics", m) for m in COMPARISON_COLUMNS]
    scatter = {"uuid": "moenerf-psnr-vs-gflops", "type": "SCATTER", "isGenerated": False, "deleted": False,
               "metricSectionId": section, "runsCountToCompare": 100,
               "xaxis": {"key": "gflops_per_image", "type": "METRIC"}, "yaxis": {"key": "psnr", "type": "METRIC"}}
    charts = [scatter]
    sections = [{"uuid": section, "name": COMPARISON_SECTION, "display": True, "isReordered": False}]
    views = [k for k in image_keys if k.startswith("view/")]
    if views:
        renders = f"{section}-renders"
        charts.append(_image_card("moenerf-renders", renders, views))
        # one card as wide as the page; each view a row of square thumbnails (at most 256 px)
        sections.append({"uuid": renders, "name": RENDERS_SECTION, "display": True, "isReordered": False,
                         "columns": 1, "cardHeight": min(1400, 120 + 280 * len(views))})
    prefixes = sorted({k.split("/", 1)[0] for k in image_keys if "/" in k})
    for prefix in prefixes:  # the sections the UI names after a key's prefix ("view", "gate")
        sections.append({"uuid": f"moenerf-{prefix}-section", "name": prefix, "display": True, "isReordered": False})
        charts += [_image_card(f"moenerf-image-{k}", f"moenerf-{prefix}-section", [k]) for k in image_keys
                   if k.split("/", 1)[0] == prefix and views != [k]]  # one view: the renders card is its card
    return {"searchFilter": search_filter, "orderByKey": column_key("metrics", "psnr"), "orderByAsc": False,
            "selectedColumns": columns,
            # ag-grid's column state: the metric columns first in this order (the table sorts them by name),
            # wide enough for a PSNR's digits
            "columnOrder": columns, "columnWidths": {c: COLUMN_WIDTH for c in columns},
            "compareRunCharts": charts, "compareRunSections": sections,
            "isAccordionReordered": False, "hideEmptyCharts": True}


def comparison_view(name: str, search_filter: str, now_ms: int, image_keys: list[str] = ()) -> str:
    """The shared-view tag's value: the envelope the UI's saved views use, around the state's JSON."""
    state = comparison_state(search_filter, image_keys)
    value = json.dumps({"name": name, "createdAt": now_ms, "updatedAt": now_ms,
                        "state": json.dumps(state, separators=(",", ":"))}, separators=(",", ":"))
    if len(value) > MAX_EXPERIMENT_TAG_LEN:  # the store would refuse it
        raise ValueError(f"comparison view of {len(value)} characters exceeds MLflow's {MAX_EXPERIMENT_TAG_LEN}")
    return value


def write_comparison_view(tracker: Any, parent_run_id: str, run_ids: list[str] | None = None, name: str | None = None,
                          image_keys: list[str] = ()) -> str:
    """Write (or rewrite) the pipeline run's shared view on the experiment and return its key:
    at the start its filter is the parent's evaluate children (:func:`evaluate_filter`), at the end
    exactly ``run_ids`` (cached evaluations are children of an earlier pipeline run)."""
    import time

    key = share_key(parent_run_id)
    filt = evaluate_filter(parent_run_id)
    if run_ids:
        candidate = runs_filter(run_ids)
        filt = candidate if len(candidate) < MAX_EXPERIMENT_TAG_LEN // 2 else filt
    value = comparison_view(name or f"moenerf comparison {parent_run_id[:8]}", filt, int(time.time() * 1000), image_keys)
    tracker._retry(tracker.client.set_experiment_tag, tracker.experiment_id, SHARED_VIEW_TAG + key, value)
    return key


def comparison_url(base: str, experiment_id: str, key: str, charts: bool = False) -> str:
    """The runs page opened on a shared view: the table (or the chart view) of the models."""
    query = {"workflowType": ML_MODE, SHARE_KEY_PARAM: key, "compareRunsMode": "CHART" if charts else "TABLE"}
    return f"{base}/#/experiments/{experiment_id}/runs?{_query(query)}"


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
    key = share_key(run_id)
    lines += [f"comparison:  {comparison_url(base, experiment_id, key)}",
              f"charts:      {comparison_url(base, experiment_id, key, charts=True)}",
              f"this run:    {run_url(base, experiment_id, run_id)}",
              f"experiment:  {experiment_url(base, experiment_id)}"]
    return lines


def evaluate_image_keys(outputs: dict[str, dict[str, Any]]) -> list[str]:
    """The ``log_image`` keys of this pipeline's evaluate stages, first seen first (each model logs
    the same view keys; only mixtures log gate maps)."""
    keys: dict[str, None] = {}
    for name, o in outputs.items():
        if name.startswith("evaluate/"):
            keys.update(dict.fromkeys(o.get("image_keys") or []))
    return list(keys)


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


def final_comparison_url(summary: dict[str, Any], port: int = DEFAULT_UI_PORT) -> str | None:
    """The ``comparison`` link of a finished pipeline (the one it printed at its start; its view now
    lists exactly the evaluate runs and their renders)."""
    from pipelines.tracking import Tracker

    base = ui_base(summary.get("tracking"), port)
    if not base or not summary.get("run_id"):
        return None
    return comparison_url(base, Tracker(summary["tracking"]).experiment_id, share_key(summary["run_id"]))
