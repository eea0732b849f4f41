"""Tracking against a real MLflow server backed by the PostgreSQL on 127.0.0.1 (a throwaway
database), as a deployment runs it: nested runs, params, stepped metrics, artifacts through
the server's proxy, a failure recorded as FAILED."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import pytest
from pipeline_support import fake_stages  # noqa: F401  (fixture)

from pipelines.config import compose_config
from pipelines.run import run_pipeline
from pipelines.stages import StageFailed, override_stages

pytestmark = [pytest.mark.services, pytest.mark.slow]
PG = ["-h", "127.0.0.1", "-p", "5432", "-U", "postgres"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    if shutil.which("createdb") is None:
        pytest.skip("PostgreSQL client tools are not installed")
    db = f"mlflow_test_{uuid.uuid4().hex[:10]}"
    subprocess.run(["createdb", *PG, db], check=True, capture_output=True, timeout=60)
    root = tmp_path_factory.mktemp("mlflow-server")
    port = _free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    env.pop("MLFLOW_TRACKING_URI", None)
    log = open(root / "server.log", "w")
    server = subprocess.Popen(
        [str(Path(sys.executable).with_name("mlflow")), "server", "--backend-store-uri", f"postgresql://postgres@127.0.0.1:5432/{db}",
         "--artifacts-destination", str(root / "artifacts"), "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
        cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("mlflow server did not start:\n" + (root / "server.log").read_text()[-3000:])
            time.sleep(0.5)
        yield {"url": url, "artifacts": root / "artifacts"}
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(10)
        log.close()
        subprocess.run(["dropdb", *PG, "--if-exists", db], capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def tiny():
    return compose_config(["experiment=tiny", "moe.top_k=[1,2]"])


def _cfg(base, workdir, url, experiment):
    cfg = {**base, "workdir": str(workdir)}
    cfg["tracking"] = {"enabled": True, "uri": url, "experiment": experiment, "artifact_location": None, "log_checkpoints": True}
    return cfg


def test_a_pipeline_tracks_to_the_server(tiny, tmp_path, mlflow_server, fake_stages):
    from mlflow import MlflowClient

    out = run_pipeline(_cfg(tiny, tmp_path, mlflow_server["url"], "server-ok"))
    client = MlflowClient(mlflow_server["url"])
    exp = client.get_experiment_by_name("server-ok").experiment_id
    parent = client.get_run(out["run_id"])
    assert parent.info.status == "FINISHED" and parent.data.params["moe.lambda_aux"] == "0.001"
    children = client.search_runs([exp], filter_string=f"tags.`mlflow.parentRunId` = '{out['run_id']}'")
    assert {r.info.run_name for r in children} == set(out["stages"])
    pre = next(r for r in children if r.info.run_name == "pretrain/expert0")
    assert len(client.get_metric_history(pre.info.run_id, "loss")) == 4
    ev = next(r for r in children if r.info.run_name == "evaluate/top2")
    assert ev.data.metrics["psnr"] == pytest.approx(next(m["psnr"] for m in out["models"] if m["label"] == "top2"))
    # artifacts went through the server's proxy into its destination folder
    assert {a.path for a in client.list_artifacts(out["run_id"], "report")} >= {"report/report.md"}
    assert list(mlflow_server["artifacts"].rglob("report.md")) and list(mlflow_server["artifacts"].rglob("results.json"))
    assert out["tracking"]["uri"] == mlflow_server["url"]


def test_a_failure_is_recorded_on_the_server(tiny, tmp_path, mlflow_server, fake_stages):
    from mlflow import MlflowClient

    def boom(ctx):
        raise ValueError("no room for this expert")

    with override_stages({"finetune": boom}), pytest.raises(StageFailed):
        run_pipeline(_cfg(tiny, tmp_path, mlflow_server["url"], "server-fail"))
    client = MlflowClient(mlflow_server["url"])
    exp = client.get_experiment_by_name("server-fail").experiment_id
    failed = {r.info.run_name: r for r in client.search_runs([exp], filter_string="attributes.status = 'FAILED'")}
    assert failed["finetune/top1"].data.tags["failure_reason"] == "ValueError: no room for this expert"
    assert any(name.startswith("pipeline:") for name in failed)
    assert client.search_runs([exp], filter_string="attributes.status = 'RUNNING'") == []
