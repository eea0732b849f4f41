"""MLflow from the service's side: a REST job leaves the record a CLI run of the same config
leaves (one implementation: pipelines.run's start/finish_pipeline_run), sweeps nest their
jobs under one run, and every run of a cancelled or failed job ends."""

from __future__ import annotations

import pytest

from service.api.views import ui_link
from service.execution import execute_stage, load_runner
from service.mlflow_runs import SERVICE_TAGS, close_job_runs, stage_tracking
from service.planning import Planner
from service.results import collect_results
from service.settings import Settings
from service.store import JobStore

pytestmark = pytest.mark.slow  # the tiny pipeline in-process, MLflow store migrations: ~1 min


def run_job_like_the_service(settings: Settings, store: JobStore, job_id: str) -> None:
    """The service's code path in one process: each stage through execute_stage (what a stage
    process runs), then finalization and closing (what the executor does)."""
    job = store.get_job(job_id)
    for stage in job.stages:
        result = execute_stage(store, settings, job_id, stage.name, job.round, "test:1:x", runner=load_runner(settings),
                               tracking=lambda: stage_tracking(settings, store, job_id))
        assert result["action"] in ("ran", "done"), result
    store.finalize(job_id, job.round, collect_results(store.get_job(job_id)))
    assert close_job_runs(settings, store, job_id)


def shape(client, run_id: str) -> dict:
    run = client.get_run(run_id)
    artifacts = sorted(a.path for a in client.list_artifacts(run_id))
    return {"tags": {k for k in run.data.tags if not k.startswith("mlflow.")}, "params": set(run.data.params),
            "metrics": set(run.data.metrics), "artifacts": artifacts, "status": run.info.status}


def test_a_rest_job_leaves_the_mlflow_record_of_a_cli_run(tmp_path):
    from mlflow import MlflowClient

    from pipelines.config import compose_config
    from pipelines.run import run_pipeline

    work = tmp_path / "work"
    cli_cfg = compose_config(["experiment=tiny", f"workdir={work}", "cache=true"])
    summary = run_pipeline(cli_cfg)
    cli = shape(MlflowClient(tracking_uri=summary["tracking"]["uri"]), summary["run_id"])

    settings = Settings(state_dir=tmp_path / "state", workdir=work)
    settings.prepare_dirs()
    store = JobStore(settings.db_url)
    store.create_schema()
    new = Planner(settings).plan_job({"overrides": ["experiment=tiny"]})
    job_id = store.submit(owner_hash="o", owner_name="alice", jobs=[new]).job_ids[0]
    run_job_like_the_service(settings, store, job_id)
    job = store.get_job(job_id)
    assert job.state == "succeeded"
    client = MlflowClient(tracking_uri=settings.tracking_uri)
    rest = shape(client, job.mlflow_parent_run_id)

    assert rest["tags"] - set(SERVICE_TAGS) == cli["tags"]  # the service adds its own tags, nothing else
    assert rest["params"] == cli["params"]
    assert rest["metrics"] == cli["metrics"] and any(m.startswith("psnr/") for m in rest["metrics"])
    assert rest["artifacts"] == cli["artifacts"] and {"plan.json", "config.json"} <= set(rest["artifacts"])
    assert rest["status"] == cli["status"] == "FINISHED"
    assert client.get_run(job.mlflow_parent_run_id).data.tags["moenerf.job_id"] == job_id


def test_sweep_jobs_nest_under_one_sweep_run_and_every_run_ends_with_its_job(tmp_path):
    from mlflow import MlflowClient

    settings = Settings(state_dir=tmp_path / "state", mlflow_ui_url="http://ui:5000/")
    settings.prepare_dirs()
    store = JobStore(settings.db_url)
    store.create_schema()
    jobs = Planner(settings).plan_sweep({"overrides": ["experiment=tiny"], "grid": {"seed": [1, 2]}})
    sub = store.submit(owner_hash="o", owner_name="alice", jobs=jobs, sweep_request={"grid": {"seed": [1, 2]}})
    a, b = sub.job_ids

    t_a = stage_tracking(settings, store, a)
    assert stage_tracking(settings, store, a)["parent_run_id"] == t_a["parent_run_id"]  # opened once
    t_b = stage_tracking(settings, store, b)
    client = MlflowClient(tracking_uri=settings.tracking_uri)
    run_a, run_b = client.get_run(t_a["parent_run_id"]), client.get_run(t_b["parent_run_id"])
    sweep_run = run_a.data.tags["mlflow.parentRunId"]
    assert run_b.data.tags["mlflow.parentRunId"] == sweep_run and store.sweep_run(sub.sweep_id)[0] == sweep_run
    assert run_a.data.params["seed"] == "1" and run_a.data.tags["moenerf.kind"] == "pipeline"

    # a stage run left RUNNING (its process was killed) ends with the job
    orphan = client.create_run(run_a.info.experiment_id, tags={"mlflow.parentRunId": t_a["parent_run_id"]}).info.run_id
    store.start_stage(a, "scene", 0, 3)
    store.fail_stage(a, "scene", "boom")
    close_job_runs(settings, store, a)
    assert client.get_run(t_a["parent_run_id"]).info.status == "FAILED"
    assert client.get_run(orphan).info.status == "FAILED"
    assert client.get_run(sweep_run).info.status == "RUNNING"  # b is still queued
    store.cancel(b, "o", "stop")
    assert store.unclosed_runs() == [b]  # what the executor closes next
    close_job_runs(settings, store, b)
    assert client.get_run(t_b["parent_run_id"]).info.status == "KILLED"
    assert client.get_run(sweep_run).info.status == "FAILED"
    assert store.unclosed_runs() == []

    job = store.get_job(a)
    assert ui_link(settings.ui_url, job.mlflow_experiment_id, job.mlflow_parent_run_id) == (
        f"http://ui:5000/#/experiments/{job.mlflow_experiment_id}/runs/{job.mlflow_parent_run_id}")
    assert ui_link(Settings(state_dir=tmp_path / "other").ui_url, "1", "r") is None  # a SQLite store has no UI


def test_results_table_prefers_the_report_rows(tmp_path):
    from service.testing import FakePlanner

    settings = Settings(state_dir=tmp_path / "s")
    settings.prepare_dirs()
    store = JobStore(settings.db_url)
    store.create_schema()
    job_id = store.submit(owner_hash="o", owner_name="o", jobs=[FakePlanner(settings).plan_job({})]).job_ids[0]
    store.finish_stage(job_id, "evaluate/top1", {"model": "top1", "metrics": {"psnr": 31.5}}, None)
    assert collect_results(store.get_job(job_id))["table"] == [{"model": "top1", "psnr": 31.5}]
    report = {"models": [{"label": "top1", "psnr": 31.5, "expert_share": {"expert0": 1.0}}], "files": {"table": "r/t.md"}}
    store.finish_stage(job_id, "report", report, None)
    results = collect_results(store.get_job(job_id))
    assert results == {"table": [{"label": "top1", "psnr": 31.5}], "report_files": {"table": "r/t.md"}}
