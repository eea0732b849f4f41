"""Resume: a stage killed mid-way (an exception, or SIGKILL) restarts from its last checkpoint
when it is run again, and its first MLflow run ends FAILED with the reason, never RUNNING."""

import copy
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from pipeline_support import mlflow_template, sqlite_tracking, wait_for  # noqa: F401  (fixture)

from pipelines.config import compose_config
from pipelines.graph import build_plan
from pipelines.stages import StageFailed, override_stages, pretrain_stage, run_stage

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny():
    return compose_config(["experiment=tiny", "tracking=off"])


def _plan(cfg, workdir, **pretrain):
    cfg = copy.deepcopy(cfg)
    cfg["workdir"] = str(workdir)
    cfg["train"]["pretrain"].update(pretrain)
    return build_plan(cfg)


def _runs(tracking, name):
    from mlflow import MlflowClient

    client = MlflowClient(tracking["uri"])
    exp = client.get_experiment_by_name("test").experiment_id
    return sorted(client.search_runs([exp], filter_string=f"attributes.run_name = '{name}'"), key=lambda r: r.info.start_time)


def _interrupted_at(step):
    def stage(ctx):
        original = ctx.log_metrics

        def log(s, metrics):
            original(s, metrics)
            if s >= step:
                raise RuntimeError(f"interrupted at step {s}")

        ctx.log_metrics = log
        return pretrain_stage(ctx)

    return stage


def test_a_stage_that_raised_resumes_from_its_checkpoint(tiny, tmp_path, mlflow_template):
    tracking = sqlite_tracking(mlflow_template, tmp_path)
    plan = _plan(tiny, tmp_path, steps=20, checkpoint_every=10, log_every=5)
    scene = run_stage(plan.stage("scene"), {}, tmp_path, tracking)
    spec = plan.stage("pretrain/expert0")
    with override_stages({"pretrain": _interrupted_at(15)}):
        with pytest.raises(StageFailed, match="interrupted at step 15"):
            run_stage(spec, {"scene": scene}, tmp_path, tracking)
    state = torch.load(tmp_path / "stages" / "pretrain" / spec.key[:16] / "checkpoint.pt", weights_only=False)
    assert state["step"] == 14  # the last periodic checkpoint before the failure (every 10 steps and every 10% of 20)

    out = run_stage(spec, {"scene": scene}, tmp_path, tracking)
    assert out["training"]["start_step"] == 14 and out["training"]["steps_run"] == 6 and out["training"]["final_step"] == 20
    first, second = _runs(tracking, "pretrain/expert0")
    assert first.info.status == "FAILED" and first.data.tags["failure_reason"] == "RuntimeError: interrupted at step 15"
    assert second.info.status == "FINISHED" and second.data.tags["moenerf.resumed"] == "true"


_CHILD = """
import json, sys, torch
torch.set_num_threads(1)
from pipelines.stages import run_stage
args = json.load(open(sys.argv[1]))
run_stage(args["spec"], args["inputs"], args["workdir"], args["tracking"])
"""


def test_a_stage_killed_with_sigkill_resumes_from_its_last_checkpoint(tiny, tmp_path, mlflow_template):
    tracking = sqlite_tracking(mlflow_template, tmp_path)
    plan = _plan(tiny, tmp_path, steps=4000, checkpoint_every=25, log_every=25)
    scene = run_stage(plan.stage("scene"), {}, tmp_path, tracking)
    spec = plan.stage("pretrain/expert0")
    args = tmp_path / "args.json"
    args.write_text(json.dumps({"spec": spec.to_dict(), "inputs": {"scene": scene}, "workdir": str(tmp_path), "tracking": tracking}))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(args)], cwd=REPO, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = tmp_path / "stages" / "pretrain" / spec.key[:16] / "checkpoint.pt"
    try:
        wait_for(lambda: ckpt.is_file() or child.poll() is not None, 240, "the first checkpoint")
        assert child.poll() is None, child.stderr.read().decode()[-2000:]
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(30)
    saved = torch.load(ckpt, weights_only=False)["step"]
    assert 0 < saved < 4000
    (killed,) = _runs(tracking, "pretrain/expert0")
    assert killed.info.status == "RUNNING"  # nobody could end it

    # the rerun finishes the remaining steps only; a small run keeps the test short
    spec.config["train"]["steps"] = saved + 25
    out = run_stage(spec, {"scene": scene}, tmp_path, tracking)
    assert out["training"]["start_step"] == saved and out["training"]["steps_run"] == 25
    killed, resumed = _runs(tracking, "pretrain/expert0")
    assert killed.info.status == "FAILED" and "died" in killed.data.tags["failure_reason"]
    assert resumed.info.status == "FINISHED"


_TERM_CHILD = """
import json, sys, time
from pipelines.stages import override_stages, run_stage

def slow(ctx):
    (ctx.workdir / "started").write_text("yes")
    time.sleep(120)

args = json.load(open(sys.argv[1]))
with override_stages({"scene": slow}):
    run_stage(args["spec"], {}, args["workdir"], args["tracking"])
"""


def test_a_terminated_stage_ends_killed_with_the_reason(tiny, tmp_path, mlflow_template):
    tracking = sqlite_tracking(mlflow_template, tmp_path)
    spec = _plan(tiny, tmp_path).stage("scene")
    args = tmp_path / "args.json"
    args.write_text(json.dumps({"spec": spec.to_dict(), "workdir": str(tmp_path), "tracking": tracking}))
    child = subprocess.Popen([sys.executable, "-c", _TERM_CHILD, str(args)], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: (tmp_path / "started").is_file() or child.poll() is not None, 120, "the stage to start")
        child.send_signal(signal.SIGTERM)
        child.wait(60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode != 0
    (run,) = _runs(tracking, "scene")
    assert run.info.status == "KILLED" and run.data.tags["failure_reason"] == "SystemExit: terminated by signal 15"
