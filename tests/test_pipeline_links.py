"""The links a pipeline prints name the runs they claim to, as a real MLflow UI server answers."""

from __future__ import annotations

import copy
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request

import pytest
from pipeline_support import fake_stages, mlflow_template, sqlite_tracking  # noqa: F401  (fixtures)

from pipelines.config import compose_config
from pipelines.links import (COMPARISON_COLUMNS, SHARE_KEY_PARAM, SHARED_VIEW_TAG, comparison_state, comparison_url, compare_url, evaluate_filter,
                             experiment_url, final_comparison_url, run_url, share_key, start_lines)
from pipelines.results import summarize_results
from pipelines.run import run_pipeline


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(base: str, path: str, **params) -> dict:
    with urllib.request.urlopen(f"{base}{path}?{urllib.parse.urlencode(params)}", timeout=30) as r:
        return json.load(r)


def _post(base: str, path: str, body: dict) -> dict:
    req = urllib.request.Request(f"{base}{path}", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.load(r)


def _fragment_query(url: str) -> tuple[str, dict[str, str]]:
    """A hash-router URL's route and query: http://h/#/route?q -> ('/route', {q})."""
    frag = urllib.parse.urlsplit(url).fragment
    route, _, query = frag.partition("?")
    return route, dict(urllib.parse.parse_qsl(query))


def test_url_formats():
    assert run_url("http://h:1", "7", "abc") == "http://h:1/#/experiments/7/runs/abc?workflowType=machine_learning"
    route, q = _fragment_query(experiment_url("http://h:1", "7"))
    assert route == "/experiments/7" and q == {"workflowType": "machine_learning"}
    route, q = _fragment_query(compare_url("http://h:1", "7", ["a", "b"]))
    assert route == "/compare-runs" and json.loads(q["runs"]) == ["a", "b"] and json.loads(q["experiments"]) == ["7"]
    assert q["workflowType"] == "machine_learning"
    route, q = _fragment_query(comparison_url("http://h:1", "7", share_key("p1"), charts=True))
    assert route == "/experiments/7/runs" and q["compareRunsMode"] == "CHART" and q[SHARE_KEY_PARAM] == "moenerf-p1"
    # the UI drops a shared view whose URL also carries a search facet (its useSharedViewState)
    assert not {"searchFilter", "orderByKey", "orderByAsc", "startTime", "lifecycleFilter"} & set(q)
    assert start_lines(None, "7", "p1") == []


def test_comparison_columns_are_what_an_evaluate_stage_logs():
    results = {"metrics": {"psnr": {"mean": 30.0}, "ssim": {"mean": 0.9}, "lpips": {"mean": 0.1}, "gflops_per_image": 1.0,
                           "nonzero_parameters": 10}, "timings": {"render_seconds_per_image": 0.1},
               "validation": {"psnr": {"mean": 29.0}}}
    assert set(COMPARISON_COLUMNS) <= set(summarize_results(results))
    state = comparison_state("f")
    assert state["selectedColumns"][:2] == ["metrics.`psnr`", "metrics.`gflops_per_image`"]
    (chart,) = state["compareRunCharts"]
    assert chart["type"] == "SCATTER" and chart["metricSectionId"] == state["compareRunSections"][0]["uuid"]
    assert {chart["xaxis"]["key"], chart["yaxis"]["key"]} <= set(COMPARISON_COLUMNS)
    # with the image keys: one card of every view (a row each, a column per model), and a card per
    # key in the section the UI names after its prefix, none with the params caption
    state = comparison_state("f", ["view/a", "view/b", "gate/a"])
    cards = {tuple(c.get("imageKeys", ())): c for c in state["compareRunCharts"] if c["type"] == "IMAGE"}
    assert set(cards) == {("view/a", "view/b"), ("view/a",), ("view/b",), ("gate/a",)}
    sections = {s["uuid"]: s for s in state["compareRunSections"]}
    assert all(c["metricSectionId"] in sections and c["showRunParams"] is False for c in cards.values())
    assert sections[cards[("view/a", "view/b")]["metricSectionId"]]["columns"] == 1
    assert [sections[cards[(k,)]["metricSectionId"]]["name"] for k in ("view/a", "gate/a")] == ["view", "gate"]
    assert len({c["uuid"] for c in state["compareRunCharts"]}) == len(state["compareRunCharts"])


@pytest.mark.slow
def test_printed_links_resolve_through_the_mlflow_ui(tmp_path, fake_stages, mlflow_template):  # noqa: F811
    tracking = sqlite_tracking(mlflow_template, tmp_path)
    cfg = copy.deepcopy(compose_config(["experiment=tiny", "tracking=off", "moe.top_k=[1,2]"]))
    cfg["workdir"], cfg["tracking"] = str(tmp_path), tracking
    cfg["expert"]["capacity_factors"] = [1.0, 2.0]
    said: list[str] = []
    out = run_pipeline(cfg, echo=said.append)
    again: list[str] = []
    out2 = run_pipeline(copy.deepcopy(cfg), echo=again.append)  # every stage cached: its evaluations belong to the first run
    assert all(s["cached"] for s in out2["stages"].values())
    labels = r"^(MLflow UI|comparison|charts|this run|experiment):"
    lines = {ln.split(":", 1)[0]: ln.split(":", 1)[1].strip() for ln in said if re.match(labels, ln)}
    assert set(lines) == {"MLflow UI", "comparison", "charts", "this run", "experiment"}, said
    lines2 = {ln.split(":", 1)[0]: ln.split(":", 1)[1].strip() for ln in again if re.match(labels, ln)}
    assert final_comparison_url(out) == lines["comparison"] and final_comparison_url(out2) == lines2["comparison"]
    assert lines["MLflow UI"] == f"mlflow ui --backend-store-uri {tracking['uri']}"

    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", tracking["uri"],
                               "--host", "127.0.0.1", "--port", str(port), "--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)  # its own group: uvicorn workers end with it
    base = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 240  # start-up took ~100 s on a loaded 2-core machine (with its default 4 workers)
        while True:
            try:
                urllib.request.urlopen(f"{base}/health", timeout=2)
                break
            except OSError:
                assert time.monotonic() < end and server.poll() is None, "mlflow ui did not come up"
                time.sleep(0.5)
        # the experiment link names the experiment, which opens in machine-learning mode
        route, q = _fragment_query(lines["experiment"])
        exp_id = route.split("/")[2]
        exp = _get(base, "/api/2.0/mlflow/experiments/get", experiment_id=exp_id)["experiment"]
        assert exp["name"] == "test" and q["workflowType"] == "machine_learning"
        assert {"key": "mlflow.experimentKind", "value": "custom_model_development"} in exp["tags"]
        # the run link names this pipeline's parent run, in that experiment
        route, _ = _fragment_query(lines["this run"])
        _, _, e, _, run_id = route.split("/")
        run = _get(base, "/api/2.0/mlflow/runs/get", run_id=run_id)["run"]
        assert run_id == out["run_id"] and e == exp_id and run["info"]["experiment_id"] == exp_id
        assert run["info"]["run_name"].startswith("pipeline:")
        tags = {t["key"]: t["value"] for t in run["data"]["tags"]}
        assert "| Metric |" in tags["mlflow.note.content"]
        # the comparison links open the shared view the pipeline wrote on the experiment: its filter selects
        # exactly this pipeline's evaluate runs (the cached run's too), its columns are metrics they logged
        evaluate = {n: s["run_id"] for n, s in out["stages"].items() if n.startswith("evaluate/")}
        assert evaluate and {n: s["run_id"] for n, s in out2["stages"].items() if n.startswith("evaluate/")} == evaluate
        exp_tags = {t["key"]: t["value"] for t in exp["tags"]}
        for printed, pipeline in ((lines, out), (lines2, out2)):
            for which in ("comparison", "charts"):
                route, q = _fragment_query(printed[which])
                assert route == f"/experiments/{exp_id}/runs" and q["workflowType"] == "machine_learning"
                assert q["compareRunsMode"] == ("CHART" if which == "charts" else "TABLE")
            key = q[SHARE_KEY_PARAM]
            envelope = json.loads(exp_tags[SHARED_VIEW_TAG + key])  # the envelope the UI's saved views parse
            assert isinstance(envelope["name"], str) and isinstance(envelope["createdAt"], int) and pipeline["run_id"][:8] in envelope["name"]
            state = json.loads(envelope["state"])
            found = _post(base, "/api/2.0/mlflow/runs/search", {"experiment_ids": [exp_id], "filter": state["searchFilter"],
                                                                 "order_by": ["metrics.psnr DESC"]})["runs"]
            assert {r["info"]["run_id"] for r in found} == set(evaluate.values())
            for r in found:
                logged = {m["key"] for m in r["data"]["metrics"]}
                # every column but LPIPS, which is null (not logged) without its weights, as in these fakes
                assert {c.split("`")[1] for c in state["selectedColumns"]} - {"lpips"} <= logged, (r["info"]["run_name"], logged)
            assert state["orderByKey"] == "metrics.`psnr`" and state["orderByAsc"] is False
        # the first run's view at its start (before the run ids are known): its own evaluate children
        children = _post(base, "/api/2.0/mlflow/runs/search", {"experiment_ids": [exp_id], "filter": evaluate_filter(run_id)})["runs"]
        assert {r["info"]["run_id"] for r in children} == set(evaluate.values())
        # the compare link of the finished run names the same evaluate runs
        _, q = _fragment_query(tags["moenerf.compare_url"])
        for rid in json.loads(q["runs"]):
            got = _get(base, "/api/2.0/mlflow/runs/get", run_id=rid)["run"]
            assert got["info"]["run_name"].startswith("evaluate/")
        assert sorted(json.loads(q["runs"])) == sorted(evaluate.values()) and json.loads(q["experiments"]) == [exp_id]
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=10)  # its job consumers may linger; the store is a temp copy
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=30)
