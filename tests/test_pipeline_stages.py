"""Stage orchestration with injected fake stage functions: caching by key, idempotence,
serialisable outputs, failures recorded as FAILED runs, one copy of a stage at a time."""

import copy
import json
import multiprocessing as mp
import time

import pytest
from pipeline_support import CALLS, FAKES, fake_stages, mlflow_template, sqlite_tracking  # noqa: F401  (fixtures)

from pipelines.cache import StageCache
from pipelines.config import compose_config
from pipelines.graph import build_plan
from pipelines.run import run_pipeline, steps_executed
from pipelines.stages import StageFailed, override_stages, run_stage


@pytest.fixture(scope="module")
def base_cfg():
    return compose_config(["experiment=tiny", "tracking=off", "moe.top_k=[1,2]"])


def _cfg(base, workdir, tracking=None, **moe):
    cfg = copy.deepcopy(base)
    cfg["workdir"] = str(workdir)
    cfg["moe"].update(moe)
    M = cfg["moe"]["num_experts"]
    cfg["expert"]["capacity_factors"] = [2.0**i for i in range(M)]
    if tracking:
        cfg["tracking"] = tracking
    return cfg


def test_a_finished_pipeline_is_served_from_the_cache(base_cfg, tmp_path, fake_stages):
    first = run_pipeline(_cfg(base_cfg, tmp_path))
    ran = list(fake_stages)
    assert set(ran) == {n for n in first["stages"] if n != "report"}
    assert not any(s["cached"] for s in first["stages"].values())
    fake_stages.clear()
    second = run_pipeline(_cfg(base_cfg, tmp_path))
    assert fake_stages == [] and all(s["cached"] for s in second["stages"].values())
    assert steps_executed(second) == 0
    assert second["models"] == first["models"]


def test_a_sweep_trains_each_expert_once(base_cfg, tmp_path, fake_stages):
    total_steps = 0
    for lam in (1e-4, 1e-3):
        for M in (2, 3):
            total_steps += steps_executed(run_pipeline(_cfg(base_cfg, tmp_path, lambda_aux=lam, num_experts=M)))
    pretrains = [c for c in fake_stages if c.startswith("pretrain/")]
    assert sorted(pretrains) == ["pretrain/expert0", "pretrain/expert1", "pretrain/expert2"]
    assert fake_stages.count("finetune/top1") == 4 and fake_stages.count("finetune/ensemble") == 2
    assert fake_stages.count("baseline/extended") == 2 and fake_stages.count("control/restart") == 2
    # the equal-time control matches its job's mixtures' cost, which moves with lambda: one per job
    assert fake_stages.count("control/equal_time") == 4
    # its lead run needs only the baseline and the experts: one per M
    assert fake_stages.count("control/equal_time_lead") == 2
    pre, ft = base_cfg["train"]["pretrain"]["steps"], base_cfg["train"]["finetune"]["steps"]
    # 3 experts + (2 k-values x 4 jobs) finetunes + 2 ensembles + 2 baselines + 2 restarts, and the
    # fake equal-time stage "trains" its config's (pretrain) steps in each of the 4 jobs, its lead in 2
    assert total_steps == 3 * pre + 8 * ft + 2 * ft + 2 * ft + 2 * ft + 4 * pre + 2 * pre


def test_run_stage_is_idempotent_and_serialisable(base_cfg, tmp_path, fake_stages):
    plan = build_plan(_cfg(base_cfg, tmp_path))
    spec = plan.stage("scene").to_dict()
    out = run_stage(json.loads(json.dumps(spec)), {}, str(tmp_path))
    assert out["cached"] is False and out["key"] == spec["key"]
    assert not out["files"]["dataset"].startswith("/")  # relative to the work folder
    assert (tmp_path / out["files"]["dataset"] / "transforms_train.json").is_file()
    json.dumps(out)
    again = run_stage(spec, {}, str(tmp_path))
    assert again["cached"] is True and {k: v for k, v in again.items() if k != "cached"} == \
        {k: v for k, v in out.items() if k != "cached"}
    assert fake_stages == ["scene"]
    assert StageCache(tmp_path).get(spec["key"])["files"] == out["files"]
    with pytest.raises(ValueError, match="missing inputs"):
        run_stage(plan.stage("pretrain/expert0"), {}, str(tmp_path))


def test_cache_off_runs_again_in_a_fresh_folder(base_cfg, tmp_path, fake_stages):
    spec = build_plan(_cfg(base_cfg, tmp_path)).stage("scene")
    a = run_stage(spec, {}, tmp_path, cache=False)
    b = run_stage(spec, {}, tmp_path, cache=False)
    assert fake_stages == ["scene", "scene"] and a["files"] != b["files"]
    assert StageCache(tmp_path).get(spec.key) is None


def _boom(ctx):
    ctx.log_metrics(1, {"loss": 2.0})
    raise RuntimeError("out of luck at step 1\nsecond line")


@pytest.mark.slow
def test_a_failed_stage_ends_failed_with_its_reason_and_reruns_alone(base_cfg, tmp_path, fake_stages, mlflow_template):
    import mlflow
    from mlflow import MlflowClient

    tracking = sqlite_tracking(mlflow_template, tmp_path)
    cfg = _cfg(base_cfg, tmp_path, tracking)
    with override_stages({"baseline": _boom}):
        with pytest.raises(StageFailed) as info:
            run_pipeline(cfg)
    assert info.value.stage == "baseline/extended"
    assert mlflow.active_run() is None
    client = MlflowClient(tracking["uri"])
    exp = client.get_experiment_by_name("test").experiment_id
    failed = client.search_runs([exp], filter_string="attributes.status = 'FAILED'")
    names = {r.info.run_name: r for r in failed}
    assert set(names) == {"baseline/extended", "pipeline:" + build_plan(cfg).meta["name"]}
    assert names["baseline/extended"].data.tags["failure_reason"] == "RuntimeError: out of luck at step 1"
    assert names["baseline/extended"].data.metrics["loss"] == 2.0  # metrics logged before the failure are kept
    assert client.search_runs([exp], filter_string="attributes.status = 'RUNNING'") == []

    fake_stages.clear()
    out = run_pipeline(cfg)
    assert "baseline/extended" in fake_stages and not any(c.startswith(("pretrain", "finetune")) for c in fake_stages)
    assert out["stages"]["pretrain/expert0"]["cached"] and not out["stages"]["baseline/extended"]["cached"]


@pytest.mark.slow
def test_runs_nest_under_the_pipeline_run_with_params_and_metrics(base_cfg, tmp_path, fake_stages, mlflow_template):
    from mlflow import MlflowClient

    tracking = sqlite_tracking(mlflow_template, tmp_path)
    out = run_pipeline(_cfg(base_cfg, tmp_path, tracking))
    client = MlflowClient(tracking["uri"])
    exp = client.get_experiment_by_name("test").experiment_id
    children = client.search_runs([exp], filter_string=f"tags.`mlflow.parentRunId` = '{out['run_id']}'")
    assert {r.info.run_name for r in children} == set(out["stages"])
    pre = next(r for r in children if r.info.run_name == "pretrain/expert1")
    assert pre.data.params["capacity_factor"] == "2.0" and pre.data.params["train.steps"] == "20"
    assert [m.step for m in client.get_metric_history(pre.info.run_id, "loss")] == [1, 7, 13, 19]
    parent = client.get_run(out["run_id"])
    assert parent.info.status == "FINISHED" and parent.data.params["moe.num_experts"] == "2"
    assert "psnr/top2" in parent.data.metrics and "psnr/baseline" in parent.data.metrics
    assert {a.path for a in client.list_artifacts(out["run_id"], "report")} >= {"report/report.md", "report/report.json"}


def _slow_scene(ctx):
    with open(ctx.workdir / "executions.txt", "a") as f:
        f.write(f"{ctx.spec.name}\n")
    time.sleep(1.0)
    return FAKES["scene"](ctx)


def _worker(spec, workdir, queue):
    with override_stages({"scene": _slow_scene}):
        queue.put(run_stage(spec, {}, workdir)["cached"])


def test_two_processes_never_run_one_stage_twice(base_cfg, tmp_path):
    spec = build_plan(_cfg(base_cfg, tmp_path)).stage("scene").to_dict()
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(spec, str(tmp_path), queue)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert sorted(queue.get(timeout=5) for _ in procs) == [False, True]
    assert (tmp_path / "executions.txt").read_text().splitlines() == ["scene"]


@pytest.mark.slow
def test_a_run_left_running_by_a_dead_process_is_marked_failed(base_cfg, tmp_path, fake_stages, mlflow_template):
    from mlflow import MlflowClient

    from pipelines.tracking import STAGE_KEY_TAG, Tracker

    tracking = sqlite_tracking(mlflow_template, tmp_path)
    spec = build_plan(_cfg(base_cfg, tmp_path)).stage("scene")
    stale = Tracker(tracking).start_run("scene", tags={STAGE_KEY_TAG: spec.key})  # as if SIGKILLed mid-stage
    run_stage(spec, {}, tmp_path, tracking)
    run = MlflowClient(tracking["uri"]).get_run(stale)
    assert run.info.status == "FAILED" and "died" in run.data.tags["failure_reason"]


def test_stages_on_two_worker_processes_give_the_same_pipeline(base_cfg, tmp_path, fake_stages, monkeypatch):
    import pipelines.executor as executor

    monkeypatch.setattr(executor, "MP_START_METHOD", "fork")  # the workers inherit the injected fake stages
    serial = run_pipeline(_cfg(base_cfg, tmp_path / "serial"))
    cfg = _cfg(base_cfg, tmp_path / "parallel")
    cfg["jobs"] = 2
    parallel = run_pipeline(cfg)
    assert set(parallel["stages"]) == set(serial["stages"])
    assert all(not s["cached"] for s in parallel["stages"].values())
    assert {n: s["key"] for n, s in parallel["stages"].items()} == {n: s["key"] for n, s in serial["stages"].items()}
    # the same models and figures (the measured CPU seconds aside)
    figures = ("label", "role", "psnr", "val_psnr", "test_psnr_per_view", "val_psnr_per_view", "key")
    strip = lambda ms: [{k: m[k] for k in figures} for m in ms]  # noqa: E731
    assert strip(parallel["models"]) == strip(serial["models"])
    # a failing stage in a worker fails the pipeline with the stage's name and reason
    with override_stages({"restart": _boom}):
        cfg2 = _cfg(base_cfg, tmp_path / "failing")
        cfg2["jobs"] = 2
        with pytest.raises(StageFailed, match="control/restart.*out of luck at step 1") as info:
            run_pipeline(cfg2)
    assert info.value.stage == "control/restart"


@pytest.mark.parametrize("method", ["fork", pytest.param("spawn", marks=pytest.mark.slow)])
def test_the_stage_pool_starts_its_workers_when_made(method, monkeypatch):
    """So they warm up while the parent makes its MLflow run (spawn: the pipeline's; fork: fake stages')."""
    import pipelines.executor as executor

    monkeypatch.setattr(executor, "MP_START_METHOD", method)
    before = {p.pid for p in mp.active_children()}
    with executor.StagePool(2, with_queue=False) as workers:
        started = {p.pid for p in mp.active_children()} - before  # no stage submitted yet
        assert len(started) == 2 and workers.queue is None
        assert workers.pool.submit(_pid).result(timeout=120) in started  # the stages run on those workers
        assert workers.pool.submit(_ends_now).result(timeout=120)  # and end without the interpreter's teardown
    assert not started & {p.pid for p in mp.active_children()}  # leaving the pool ends them


def _pid() -> int:
    import os

    return os.getpid()


def _ends_now() -> bool:
    import pipelines.executor as executor

    return executor._ENDS_NOW


def test_the_workers_training_steps_reach_the_parents_stderr(base_cfg, tmp_path, fake_stages, monkeypatch, capsys):
    import pipelines.executor as executor

    monkeypatch.setattr(executor, "MP_START_METHOD", "fork")
    monkeypatch.setenv("MOENERF_PROGRESS_EVERY", "0")  # every reported step (stderr is no terminal here)
    cfg = _cfg(base_cfg, tmp_path)
    cfg["jobs"] = 2
    summary = run_pipeline(cfg, report_progress=True)
    err = capsys.readouterr().err
    plan = build_plan(cfg)
    n = len(plan.stages)
    for i, spec in enumerate(plan.stages, 1):
        assert f"[stage {i}/{n} {spec.name}] started" in err
    # the fake trainer reports steps 1, 7, 13, 19 of 20 with loss 1/step and PSNR 10 + step
    name = "pretrain/expert0"
    i = [s.name for s in plan.stages].index(name) + 1
    assert f"[stage {i}/{n} {name}]  step 19/20" in err and "loss 0.05263  PSNR 29.00 dB" in err
    assert set(summary["stages"]) == {s.name for s in plan.stages}


_ORPHAN_PARENT = """
import multiprocessing as mp, os, sys, time
from pipelines.executor import _init_worker

def child(parent):
    _init_worker(None, False, parent)
    time.sleep(120)

if __name__ == "__main__":
    p = mp.get_context("spawn").Process(target=child, args=(os.getpid(),))
    p.start()
    print(p.pid, flush=True)
    time.sleep(120)
"""


def test_a_stage_worker_ends_when_the_pipeline_process_is_killed(tmp_path):
    # kill -9 of `pipelines.run` skips the pool's shutdown: its workers must not train on as orphans
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        worker = int(parent.stdout.readline())
        time.sleep(0.5)
        os.kill(worker, 0)  # alive while its parent is
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                break
            # a zombie re-parented to init (or to this pytest) counts as gone once it is reaped
            with open(f"/proc/{worker}/stat") as f:
                if f.read().split(")")[-1].split()[0] == "Z":
                    break
            time.sleep(0.2)
        else:
            os.kill(worker, signal.SIGKILL)
            raise AssertionError("the stage worker outlived its killed parent by 20 s")
    finally:
        if parent.poll() is None:
            parent.kill()


def test_the_workers_open_the_tracking_store_before_their_first_stage(mlflow_template, tmp_path, monkeypatch):
    """A worker's first MLflow client builds its store (seconds on SQLite): warm_tracking has each
    worker do that once the pipeline's run exists, so the first stages do not start late."""
    import pipelines.executor as executor
    from pipelines.tracking import Tracker, resolve_tracking

    monkeypatch.setattr(executor, "MP_START_METHOD", "fork")
    tracking = resolve_tracking(sqlite_tracking(mlflow_template, tmp_path), tmp_path)
    parent = Tracker(tracking)
    run_id = parent.start_run("pipeline:test")  # what the parent has made when it warms the workers
    with executor.StagePool(2, with_queue=False) as workers:
        assert workers.warm_tracking(None) == []  # tracking off: nothing to open
        warm = workers.warm_tracking(tracking)
        assert len(warm) == 2 and [f.result(timeout=120) for f in warm] == [None, None]  # ran, and did not fail
        assert workers.pool.submit(_experiment_id, tracking).result(timeout=120) == parent.experiment_id
    assert [e.name for e in parent.client.search_experiments()].count(tracking["experiment"]) == 1
    assert parent.client.get_run(run_id).info.status == "RUNNING"  # the warm-up wrote nothing to the run


def _experiment_id(tracking) -> str:
    from pipelines.tracking import Tracker

    return Tracker(tracking).experiment_id


class _InstantPool:
    """A stand-in for the worker pool: each submitted stage finishes at once (no process), and
    every submit and every on_done lands in one event list, in the order they happen."""

    def __init__(self, events: list) -> None:
        self.events = events

    def submit(self, fn, spec, inputs, *args):
        import concurrent.futures as cf

        self.events.append(("submit", spec["name"]))
        fut = cf.Future()
        fut.set_result({"key": spec["key"], "kind": spec["kind"]})
        return fut


def test_a_freed_worker_gets_its_next_stage_before_the_parent_records_the_finished_one(base_cfg, tmp_path):
    # on_done tags the pipeline's MLflow run (milliseconds on SQLite, a round trip to a tracking
    # server): the next stage must not wait for it
    from types import SimpleNamespace

    from pipelines.executor import _run_parallel

    plan = build_plan(_cfg(base_cfg, tmp_path))
    events: list = []
    workers = SimpleNamespace(jobs=1, pool=_InstantPool(events), queue=None)
    outputs: dict = {}
    _run_parallel(plan, outputs, tmp_path, None, True, workers, 1,
                  lambda name, out, secs: events.append(("done", name)))
    names = [s.name for s in plan.stages]
    assert set(outputs) == set(names)
    assert sorted(n for e, n in events if e == "submit") == sorted(names)
    assert sorted(n for e, n in events if e == "done") == sorted(names)
    # one worker: every stage but the last is followed by the next stage's submit, then its own done
    for i, (event, name) in enumerate(events[:-1]):
        if event == "done":
            assert events[i - 1][0] == "submit" and events[i - 1][1] != name, events[i - 2 : i + 1]
    first_done = next(i for i, e in enumerate(events) if e[0] == "done")
    assert events[:first_done] == [("submit", events[0][1]), ("submit", events[1][1])]


_EXIT_SCRIPT = """
import atexit, sys
from pipelines.executor import _end_now
atexit.register(_end_now)
atexit.register(lambda: sys.stdout.write("later handler ran; "))
sys.stdout.write("unflushed output")
sys.stderr.write("unflushed error")
"""


def test_a_worker_ends_without_the_interpreter_teardown_after_its_exit_handlers_and_loses_no_output(tmp_path):
    # _end_now is what _init_worker registers first: the handlers registered after it still run,
    # the buffered streams reach their pipes, and the process ends with status 0
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "worker.py"
    script.write_text(_EXIT_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0
    assert done.stdout == "unflushed outputlater handler ran; " and done.stderr == "unflushed error"


def test_stages_whose_inputs_no_stage_produces_fail_the_pipeline_by_name(base_cfg, tmp_path):
    from types import SimpleNamespace

    from pipelines.executor import _run_parallel

    plan = build_plan(_cfg(base_cfg, tmp_path))
    headless = SimpleNamespace(stages=[s for s in plan.stages if s.name != "scene"])  # every stage needs the scene
    events: list = []
    workers = SimpleNamespace(jobs=2, pool=_InstantPool(events), queue=None)
    with pytest.raises(RuntimeError, match=r"wait for inputs that no stage produces") as info:
        _run_parallel(headless, {}, tmp_path, None, True, workers, 1, lambda *a: events.append("done"))
    assert "pretrain/expert0" in str(info.value) and events == []
