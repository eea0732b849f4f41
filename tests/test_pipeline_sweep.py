"""Acceptance: a 2x2 sweep (lambda x M) through the Hydra CLI on a tiny scene -- experts
pretrained once each, four finetunes per k, one sweep run with four job runs, the report."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pipeline_support import mlflow_template  # noqa: F401  (fixture)

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_two_by_two_sweep_through_the_cli(tmp_path, mlflow_template):
    from mlflow import MlflowClient

    from pipelines.run import SUMMARY_NAME, steps_executed

    workdir = tmp_path / "work"
    workdir.mkdir()
    shutil.copyfile(mlflow_template, workdir / "mlflow.db")  # the default store, already migrated
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "MOENERF_SWEEP_RUN_ID")}
    cmd = [sys.executable, "-m", "pipelines.run", "-m", "experiment=tiny", "moe.lambda_aux=1e-3,1e-2",
           "moe.num_experts=2,3", f"workdir={workdir}"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "sweep report:" in proc.stdout

    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    exp = client.get_experiment_by_name("moenerf").experiment_id
    (sweep,) = client.search_runs([exp], filter_string="tags.`moenerf.kind` = 'sweep'")
    assert sweep.info.status == "FINISHED"
    jobs = client.search_runs([exp], filter_string=f"tags.`mlflow.parentRunId` = '{sweep.info.run_id}'")
    assert len(jobs) == 4 and all(j.info.status == "FINISHED" for j in jobs)
    grid = sorted((j.data.params["moe.lambda_aux"], j.data.params["moe.num_experts"]) for j in jobs)
    assert grid == [("0.001", "2"), ("0.001", "3"), ("0.01", "2"), ("0.01", "3")]
    assert all("psnr/top1" in j.data.metrics for j in jobs)

    def stage_runs(name):
        return client.search_runs([exp], filter_string=f"attributes.run_name = '{name}'")

    # each expert once (expert0/1 serve M=2 and M=3 and both lambdas), four top-1 finetunes,
    # one ensemble and one baseline per M (neither depends on lambda)
    assert [len(stage_runs(f"pretrain/expert{i}")) for i in range(3)] == [1, 1, 1]
    assert len(stage_runs("finetune/top1")) == 4
    assert len(stage_runs("finetune/ensemble")) == 2 and len(stage_runs("baseline/extended")) == 2
    # the restart control does not depend on lambda either; the equal-time control matches each job's mixtures
    assert len(stage_runs("control/restart")) == 2 and len(stage_runs("control/equal_time")) == 4
    assert client.search_runs([exp], filter_string="attributes.status = 'RUNNING'") == []

    sweep_dir = Path(sweep.data.tags["moenerf.sweep_dir"])
    summaries = [json.loads(p.read_text()) for p in sweep_dir.glob(f"*/{SUMMARY_NAME}")]
    assert len(summaries) == 4
    pre = summaries[0]["plan"]["stages"][1]["config"]["train"]["steps"]
    ft = [s for s in summaries[0]["plan"]["stages"] if s["name"] == "finetune/top1"][0]["config"]["train"]["steps"]
    # optimisation steps actually executed over the whole sweep: the equal-time runs' steps follow the
    # CPU seconds the mixtures took, so they are read, not predicted
    # (the lead run serves both lambdas of one M: cached in the second job)
    equal_time = sum(int(st["steps_run"] or 0) for s in summaries for name, st in s["stages"].items()
                     if name in ("control/equal_time", "control/equal_time_lead") and not st["cached"])
    assert equal_time > 0
    assert sum(steps_executed(s) for s in summaries) == 3 * pre + 4 * ft + 2 * ft + 2 * ft + 2 * ft + equal_time

    assert (sweep_dir / "sweep_report.md").is_file() and (sweep_dir / "psnr_lambda_M.png").is_file()
    artifacts = {a.path for a in client.list_artifacts(sweep.info.run_id, "report")}
    assert {"report/sweep_report.md", "report/psnr_lambda_M.png"} <= artifacts
    for j in jobs:
        assert {"report/report.md", "report/psnr_vs_gflops.png"} <= {a.path for a in client.list_artifacts(j.info.run_id, "report")}


@pytest.mark.slow
def test_jobs_sharing_a_process_do_not_leak_state(tmp_path, mlflow_template):
    """What Hydra's basic launcher does: jobs one after another in one process.  No active MLflow
    run, RNG state or thread count carries over; a job gives the same numbers wherever it runs."""
    import mlflow
    import torch

    from pipeline_support import sqlite_tracking
    from pipelines.config import compose_config
    from pipelines.run import run_pipeline

    tracking = [f"tracking.uri={sqlite_tracking(mlflow_template, tmp_path)['uri']}", "tracking.experiment=leaks"]
    job_a = compose_config(["experiment=tiny", "cache=false", f"workdir={tmp_path}", *tracking])
    job_b = compose_config(["experiment=tiny", "cache=false", f"workdir={tmp_path}", "moe.lambda_aux=1e-2", "threads=2", *tracking])
    threads = torch.get_num_threads()
    first = run_pipeline(job_a)
    torch.rand(7)  # disturb the global generator between jobs
    run_pipeline(job_b)
    assert torch.get_num_threads() == threads
    again = run_pipeline(job_a)
    assert mlflow.active_run() is None
    # the equal-time control trains for as long as the mixtures took in CPU seconds, a measurement:
    # it is the one model that is not a function of the config alone
    same = lambda s: [(m["label"], m["psnr"]) for m in s["models"] if m["label"] != "equal_time"]  # noqa: E731
    assert same(again) == same(first)
    assert again["run_id"] != first["run_id"]
