"""End to end with the real pipelines (``experiment=tiny``): the API and Celery workers as
processes, Redis (DBs 13/14) and PostgreSQL (throwaway databases for the jobs and for the
MLflow store) on 127.0.0.1.

One job is submitted over HTTP; the worker running it is killed with SIGKILL in the middle of
an expert's pretraining; a second worker finishes the job.  The job must succeed, the killed
stage must have resumed from its checkpoint (its TrainResult start_step > 0), and every stage
must link to its MLflow run, nested under the job's run.  The same API also answers the
request-level acceptance checks with the real Hydra composition: 401 without a token, 422
naming the field for a bad override, path traversal refused, idempotent resubmission.
"""

from __future__ import annotations

import time

import httpx
import pytest

from service.testing import (
    REDIS_URL,
    flush_redis_db,
    free_port,
    pg_database,
    service_env,
    services_available,
    start_api,
    start_worker,
)

pytestmark = [pytest.mark.services, pytest.mark.slow, pytest.mark.timeout(600)]
TOKEN = "e2e-token-0123456789ab"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}
UI = "http://mlflow.example:5000"
PRETRAIN_STEPS = 200
TINY = ["experiment=tiny", f"train.pretrain.steps={PRETRAIN_STEPS}", "train.pretrain.checkpoint_every=25", "seed=3"]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    missing = services_available()
    if missing:
        pytest.skip(missing)
    tmp = tmp_path_factory.mktemp("e2e")
    data = tmp / "data"
    (data / "lego").mkdir(parents=True)
    (data / "lego" / "transforms_train.json").write_text("{}")
    broker, backend = f"{REDIS_URL}/13", f"{REDIS_URL}/14"
    for url in (broker, backend):
        flush_redis_db(url)
    procs = []
    with pg_database("moenerf_e2e") as jobs_db, pg_database("moenerf_e2e_mlflow") as mlflow_db:
        env = service_env({
            "MOENERF_STATE_DIR": str(tmp / "state"),
            "MOENERF_DATA_ROOT": str(data),
            "MOENERF_DATABASE_URL": jobs_db,
            "MOENERF_BROKER_URL": broker,
            "MOENERF_RESULT_BACKEND": backend,
            "MOENERF_MLFLOW_TRACKING_URI": mlflow_db,
            "MOENERF_MLFLOW_UI_URL": UI,
            "MOENERF_API_TOKENS": f"tester:{TOKEN}",
            "MOENERF_EMBEDDED_WORKER": "false",
            "MOENERF_VISIBILITY_TIMEOUT": "15",
            "MOENERF_UNACKED_RESTORE_INTERVAL": "1",
            "MOENERF_STAGE_LOCK_TTL": "5",
            "MOENERF_LOCK_RETRY_SECONDS": "1",
            "MOENERF_WORKER_MAX_TASKS_PER_CHILD": "1000",  # one torch import per worker, not per stage
            "MOENERF_DISPATCH_POLL_SECONDS": "0.5",
        })
        port = free_port()
        procs.append(start_api(env, port, tmp))
        try:
            yield {"base": f"http://127.0.0.1:{port}", "env": env, "tmp": tmp, "procs": procs,
                   "work": tmp / "state" / "work", "mlflow_db": mlflow_db}
        finally:
            for proc in procs:
                proc.stop()
            for url in (broker, backend):
                flush_redis_db(url)


def post(stack, path, body, headers=HEADERS):
    return httpx.post(stack["base"] + path, json=body, headers=headers, timeout=60)


def get_job(stack, job_id):
    return httpx.get(f"{stack['base']}/jobs/{job_id}", headers=HEADERS, timeout=30).json()


def test_requests_are_authenticated_and_validated_by_composition(stack):
    assert post(stack, "/jobs", {"overrides": ["experiment=tiny"]}, headers={}).status_code == 401
    for override, field, words in [("moe.num_expert=2", "moe.num_expert", "not in"),
                                   ("moe.num_experts=two", "moe.num_experts", "could not be converted"),
                                   ("scene=nosuch", "scene", "unknown scene"),
                                   ("moe.top_k=5", "moe.top_k", "outside")]:
        r = post(stack, "/jobs", {"overrides": ["experiment=tiny", override]})
        assert r.status_code == 422, override
        item = r.json()["detail"][0]
        assert item["field"] == field and words in item["msg"], item
    for body in ({"dataset": "../../etc"}, {"dataset": "/etc"}, {"overrides": ["scene=../../etc"]},
                 {"overrides": ["scene.path=/etc"]}):
        r = post(stack, "/jobs", body)
        assert r.status_code == 422, body
    scenes = httpx.get(stack["base"] + "/scenes", headers=HEADERS, timeout=30).json()["items"]
    assert {"diffuse", "lego"} <= {s["name"] for s in scenes}
    assert httpx.get(stack["base"] + "/jobs", headers=HEADERS, timeout=30).json()["total"] == 0  # nothing queued


def test_a_tiny_pipeline_survives_a_killed_worker_and_links_to_mlflow(stack):
    r = post(stack, "/jobs", {"overrides": TINY, "name": "e2e"}, headers={**HEADERS, "Idempotency-Key": "e2e-1"})
    assert r.status_code == 202, r.text
    job = r.json()
    again = post(stack, "/jobs", {"overrides": TINY, "name": "e2e"}, headers={**HEADERS, "Idempotency-Key": "e2e-1"})
    assert again.json()["id"] == job["id"]
    assert httpx.get(stack["base"] + "/jobs", headers=HEADERS, timeout=30).json()["total"] == 1

    target = next(s for s in job["stages"] if s["name"] == "pretrain/expert0")
    checkpoint = stack["work"] / "stages" / "pretrain" / target["key"][:16] / "checkpoint.pt"
    first = start_worker(stack["env"], "w1", stack["tmp"])
    stack["procs"].append(first)
    deadline = time.monotonic() + 240
    while not checkpoint.is_file():
        assert time.monotonic() < deadline and first.alive(), first.log_text()[-4000:]
        time.sleep(0.05)
    first.kill()  # SIGKILL, whole worker, mid-pretraining
    killed = next(s for s in get_job(stack, job["id"])["stages"] if s["name"] == "pretrain/expert0")
    assert killed["state"] == "running" and killed["attempts"] == 1
    second = start_worker(stack["env"], "w2", stack["tmp"])
    stack["procs"].append(second)

    deadline = time.monotonic() + 420
    while (done := get_job(stack, job["id"]))["state"] in ("queued", "running"):
        assert time.monotonic() < deadline, (done["progress"], second.log_text()[-4000:])
        time.sleep(1.0)
    assert done["state"] == "succeeded", (done["reason"], second.log_text()[-4000:])

    resumed = next(s for s in done["stages"] if s["name"] == "pretrain/expert0")
    assert resumed["attempts"] == 2
    assert resumed["training"]["start_step"] > 0, resumed["training"]  # a resume, not a restart
    assert resumed["training"]["steps_run"] == PRETRAIN_STEPS - resumed["training"]["start_step"]
    assert all(s["state"] == "succeeded" for s in done["stages"])

    # MLflow: links for the job and every stage, runs nested under the job's run
    from mlflow import MlflowClient

    mlflow = done["mlflow"]
    assert mlflow["parent_url"] == f"{UI}/#/experiments/{mlflow['experiment_id']}/runs/{mlflow['parent_run_id']}"
    assert done["links"]["mlflow"] == mlflow["parent_url"]
    client = MlflowClient(tracking_uri=stack["mlflow_db"])
    deadline = time.monotonic() + 60  # the worker closes the run right after it marks the job succeeded
    while client.get_run(mlflow["parent_run_id"]).info.status == "RUNNING" and time.monotonic() < deadline:
        time.sleep(0.5)
    parent = client.get_run(mlflow["parent_run_id"])
    assert parent.info.status == "FINISHED"
    assert any(k.startswith("psnr/") for k in parent.data.metrics)  # the CLI's record: the report's metrics
    for s in done["stages"]:
        assert s["mlflow_url"] == f"{UI}/#/experiments/{mlflow['experiment_id']}/runs/{s['mlflow_run_id']}", s
        run = client.get_run(s["mlflow_run_id"])
        assert run.info.status == "FINISHED"
        assert run.data.tags["mlflow.parentRunId"] == mlflow["parent_run_id"]
        assert run.data.tags["moenerf.job_id"] == job["id"]
    assert client.get_run(resumed["mlflow_run_id"]).data.tags["moenerf.resumed"] == "true"

    table = done["results"]["table"]
    assert {row["label"] for row in table} >= {"baseline", "top1", "expert0", "expert1"}
    assert all(row["psnr"] > 0 for row in table)
    log = httpx.get(f"{stack['base']}/jobs/{job['id']}/log?lines=2000", headers=HEADERS, timeout=30).json()["lines"]
    assert any("pretrain/expert0: attempt 2" in line for line in log)
    assert TOKEN not in "\n".join(log)
