"""MLflow from the service's side, on a local SQLite store: one run per job, nested under one
run per sweep; runs ended with the job's final state; UI links built from stored ids."""

from __future__ import annotations

import pytest

from service.jobs import JobStore
from service.settings import Settings
from service.testing import FakePlanner
from service.tracking import collect_results, end_parent_run, tracking_dict, ui_link

pytestmark = pytest.mark.slow  # MLflow import and SQLite store migrations: ~10 s


def test_sweep_jobs_nest_under_one_sweep_run_and_runs_end_with_the_job(tmp_path):
    from mlflow import MlflowClient

    settings = Settings(state_dir=tmp_path / "state", mlflow_ui_url="http://ui:5000/")
    settings.prepare_dirs()
    store = JobStore(settings.db_url)
    store.create_schema()
    planner = FakePlanner(settings)
    jobs = planner.plan_sweep({"grid": {"seed": [1, 2]}})
    sub = store.submit(owner_hash="o", owner_name="alice", jobs=jobs, sweep_request={"grid": {"seed": [1, 2]}})
    a, b = sub.job_ids

    t_a = tracking_dict(settings, store, a)
    assert tracking_dict(settings, store, a)["parent_run_id"] == t_a["parent_run_id"]  # created once
    t_b = tracking_dict(settings, store, b)
    assert t_a["uri"] == settings.tracking_uri and t_a["tags"] == {"moenerf.job_id": a}
    client = MlflowClient(tracking_uri=settings.tracking_uri)
    run_a, run_b = client.get_run(t_a["parent_run_id"]), client.get_run(t_b["parent_run_id"])
    sweep_run = run_a.data.tags["mlflow.parentRunId"]
    assert run_b.data.tags["mlflow.parentRunId"] == sweep_run
    assert store.sweep_run(sub.sweep_id)[0] == sweep_run
    assert run_a.data.params["fake.seed"] == "1"  # the job's config is logged on its run

    store.start_stage(a, "scene", 0, 3)
    store.fail_stage(a, "scene", "boom")
    end_parent_run(settings, store, store.get_job(a))
    assert client.get_run(t_a["parent_run_id"]).info.status == "FAILED"
    assert client.get_run(sweep_run).info.status == "RUNNING"  # b is still queued
    store.cancel(b, "o", "stop")
    end_parent_run(settings, store, store.get_job(b))
    assert client.get_run(t_b["parent_run_id"]).info.status == "KILLED"
    assert client.get_run(sweep_run).info.status == "FAILED"

    job = store.get_job(a)
    assert ui_link(settings, job.mlflow_experiment_id, job.mlflow_parent_run_id) == (
        f"http://ui:5000/#/experiments/{job.mlflow_experiment_id}/runs/{job.mlflow_parent_run_id}")
    assert ui_link(Settings(state_dir=tmp_path / "other"), "1", "r") is None  # a SQLite store has no UI


def test_results_table_prefers_the_report_rows(tmp_path):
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
