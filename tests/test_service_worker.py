"""Stage tasks on Celery, in-process: the canvas order (parallel waves, fan-in), failure with a
reason through the errback, bounded attempts, the stage lock, stale rounds, cancellation.

A real Celery worker thread (``celery.contrib.testing``, solo pool) on the ``memory://``
broker with the in-memory result backend (chords included); the stage runner is the fake
one from ``service.testing``; job records in SQLite under tmp_path.
"""

from __future__ import annotations

import threading
import time

import pytest

from service import worker as worker_mod
from service.auth import token_hash
from service.execution import JobLogHandler
from service.store import JobStore
from service.orchestrate import CeleryDispatcher, build_canvas, waves
from service.settings import Settings
from service.testing import FakePlanner, fake_run_stage

pytestmark = pytest.mark.slow  # one in-process worker for the module: ~10 s in all


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from celery.contrib.testing.worker import start_worker

    tmp = tmp_path_factory.mktemp("worker")
    settings = Settings(state_dir=tmp / "state", broker_url="memory://", result_backend="cache+memory://",
                        tracking_enabled=False, stage_lock_ttl=1.0, lock_retry_seconds=0.2, stage_max_attempts=2,
                        api_tokens="")
    settings.prepare_dirs()
    app = worker_mod.configure(settings)
    calls: list[tuple[str, float, float]] = []
    lock = threading.Lock()

    def recording_runner(spec, inputs, workdir, tracking):
        t0 = time.monotonic()
        out = fake_run_stage(spec, inputs, workdir, tracking)
        with lock:
            calls.append((spec["name"], t0, time.monotonic()))
        return out

    worker_mod.set_stage_runner(recording_runner)
    store = worker_mod.store()
    with start_worker(app, pool="solo", perform_ping_check=False, shutdown_timeout=10):
        yield {"settings": settings, "app": app, "store": store, "calls": calls,
               "dispatcher": CeleryDispatcher(app), "planner": FakePlanner(settings)}
    worker_mod.set_stage_runner(None)


def submit(env, overrides=()):
    new = env["planner"].plan_job({"overrides": list(overrides)})
    sub = env["store"].submit(owner_hash=token_hash("t" * 20), owner_name="t", jobs=[new])
    job_id = sub.job_ids[0]
    job = env["store"].get_job(job_id)
    ids = env["dispatcher"].dispatch(job_id, job.round, [(s.name, s.deps) for s in job.stages])
    env["store"].mark_dispatched(job_id, job.round, ids)
    return job_id


def wait_task(env, task_id: str, states=("SUCCESS",), timeout: float = 30.0):
    """A positive signal that the worker handled a task: its result reached one of ``states``."""
    result = env["app"].AsyncResult(task_id)
    deadline = time.monotonic() + timeout
    while result.state not in states:
        assert time.monotonic() < deadline, f"task {task_id} still {result.state}"
        time.sleep(0.05)
    return result


def drain(env) -> None:
    """Run a sentinel job to its end: the (solo, FIFO) worker has handled what came before."""
    assert wait_terminal(env["store"], submit(env, ["fake.experts=1", f"seed={time.time_ns()}"])).state == "succeeded"


def wait_terminal(store: JobStore, job_id: str, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = store.get_job(job_id)
        if job.state in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {store.get_job(job_id).state}")


def test_waves_group_independent_stages_and_check_dependencies():
    stages = [("scene", []), ("a", ["scene"]), ("b", ["scene"]), ("ft", ["scene", "a", "b"]), ("ev", ["ft"]),
              ("report", ["ev", "a"])]
    assert waves(stages) == [["scene"], ["a", "b"], ["ft"], ["ev"], ["report"]]
    with pytest.raises(ValueError, match="depends on 'later'"):
        waves([("x", ["later"]), ("later", [])])


def test_canvas_chains_chords_with_errbacks_and_deterministic_ids(env):
    canvas, ids = build_canvas(env["app"], "J", 3, [("scene", []), ("a", ["scene"]), ("b", ["scene"]), ("r", ["a", "b"])])
    assert ids == {n: f"moenerf:J:3:{n}" for n in ("scene", "a", "b", "r")}
    chords = []

    def leaves(sig):
        name = type(sig).__name__
        if name == "_chord":
            chords.append(sig)
            yield from (x for t in sig.tasks for x in leaves(t))
            yield from leaves(sig.body)
        elif name in ("_chain", "group"):
            yield from (x for t in sig.tasks for x in leaves(t))
        else:
            yield sig

    tasks = list(leaves(canvas))
    assert [t.name for t in tasks] == ["moenerf.run_stage"] * 3 + ["moenerf.barrier", "moenerf.run_stage", "moenerf.finalize"]
    assert len(chords) == 1 and [t.args[1] for t in chords[0].tasks] == ["a", "b"]  # the parallel wave
    for sig in tasks:
        assert sig.immutable
        assert [e["task"] for e in sig.options["link_error"]] == ["moenerf.on_job_error"]


def test_a_job_runs_its_stages_in_dependency_order(env):
    env["calls"].clear()
    job_id = submit(env, ["fake.experts=3", "fake.steps=2", "fake.step_seconds=0.05"])
    job = wait_terminal(env["store"], job_id)
    assert job.state == "succeeded", job.reason
    order = {name: (t0, t1) for name, t0, t1 in env["calls"]}
    assert set(order) == {s.name for s in job.stages}
    for stage in job.stages:
        for dep in stage.deps:  # a stage starts after each input finished
            assert order[stage.name][0] >= order[dep][1], (stage.name, dep)
    assert all(s.state == "succeeded" and s.attempts == 1 for s in job.stages)
    assert job.stages[-1].outputs["inputs"] == ["evaluate/top1", "finetune/top1"]
    assert job.results["table"] == [{"model": "top1", "psnr": 32.0}]
    # the stage's inputs were the outputs of its deps, from the job database
    finetune = next(s for s in job.stages if s.name == "finetune/top1")
    assert finetune.outputs["inputs"] == ["pretrain/expert0", "pretrain/expert1", "pretrain/expert2", "scene"]


def test_a_failing_stage_fails_the_job_with_its_reason_and_stops_the_graph(env):
    job_id = submit(env, ["fake.experts=2", "fake.fail=pretrain_expert1", "seed=11"])
    job = wait_terminal(env["store"], job_id)
    assert job.state == "failed"
    assert "pretrain/expert1" in job.reason and "fake failure" in job.reason
    states = {s.name: s.state for s in job.stages}
    assert states["pretrain/expert1"] == "failed"
    assert states["finetune/top1"] == states["report"] == "pending"  # never started
    drain(env)  # whatever the worker had queued for this job has been handled by now
    assert env["store"].get_job(job_id).stages[-1].state == "pending"


def test_a_stage_that_keeps_dying_gives_up_after_max_attempts(env):
    store = env["store"]
    new = env["planner"].plan_job({"overrides": ["seed=12"]})
    job_id = store.submit(owner_hash="o", owner_name="o", jobs=[new]).job_ids[0]
    # two earlier deliveries started the scene stage and their worker died each time
    for _ in range(2):
        assert store.start_stage(job_id, "scene", 0, max_attempts=2).action == "run"
    job = store.get_job(job_id)
    ids = env["dispatcher"].dispatch(job_id, 0, [(s.name, s.deps) for s in job.stages])
    store.mark_dispatched(job_id, 0, ids)
    job = wait_terminal(store, job_id)
    assert job.state == "failed"
    assert "started 2 times without finishing" in job.reason
    assert job.stages[0].attempts == 3 and job.stages[0].state == "failed"


def test_a_held_stage_lock_makes_the_task_wait_not_run_twice(env):
    store, settings = env["store"], env["settings"]
    new = env["planner"].plan_job({"overrides": ["seed=13"]})
    scene_key = new.stages[0].key
    assert store.acquire_lock(scene_key, "someone-else", ttl=30)
    job_id = store.submit(owner_hash="o", owner_name="o", jobs=[new]).job_ids[0]
    job = store.get_job(job_id)
    ids = env["dispatcher"].dispatch(job_id, 0, [(s.name, s.deps) for s in job.stages])
    store.mark_dispatched(job_id, 0, ids)
    wait_task(env, ids["scene"], states=("RETRY",))  # the task found the lock held and backed off
    assert store.get_job(job_id).stages[0].state == "pending" and store.get_job(job_id).stages[0].attempts == 0
    store.release_lock(scene_key, "someone-else")
    job = wait_terminal(store, job_id)
    assert job.state == "succeeded" and job.stages[0].attempts == 1
    assert settings.stage_lock_ttl == 1.0


def test_an_expired_lock_of_a_dead_holder_is_taken_over(env):
    store = env["store"]
    assert store.acquire_lock("k", "dead", ttl=0.2)
    assert not store.acquire_lock("k", "alive", ttl=5)
    time.sleep(0.3)
    assert store.acquire_lock("k", "alive", ttl=5)
    assert not store.renew_lock("k", "dead", ttl=5)
    store.release_lock("k", "alive")


def test_tasks_of_a_superseded_round_and_of_a_cancelled_job_do_nothing(env):
    store = env["store"]
    env["calls"].clear()
    new = env["planner"].plan_job({"overrides": ["seed=14"]})
    job_id = store.submit(owner_hash="o", owner_name="o", jobs=[new]).job_ids[0]
    store.redispatch_active()  # round 1 now: round 0's messages are stale
    job = store.get_job(job_id)
    ids = env["dispatcher"].dispatch(job_id, 0, [(s.name, s.deps) for s in job.stages])
    assert wait_task(env, ids["scene"]).result["action"] == "skip"  # handled: dropped as stale
    assert env["calls"] == [] and store.get_job(job_id).state == "queued"
    store.cancel(job_id, "o", "changed my mind")
    ids = env["dispatcher"].dispatch(job_id, 1, [(s.name, s.deps) for s in job.stages])
    assert wait_task(env, ids["scene"]).result["action"] == "skip"  # handled: the job is cancelled
    assert env["calls"] == []
    assert store.get_job(job_id).state == "cancelled"


def test_stage_logs_are_captured_without_secrets(env):
    import logging

    store = env["store"]
    secret = "super-secret-token-xyz"
    settings = env["settings"]
    handler = JobLogHandler(store, "job-log", "stage", [secret])
    logging.getLogger("pipelines.test").setLevel(logging.INFO)  # the test worker sets the root to ERROR
    logging.getLogger("pipelines.test").addHandler(handler)
    try:
        logging.getLogger("pipelines.test").warning("connecting with %s now", secret)
    finally:
        logging.getLogger("pipelines.test").removeHandler(handler)
    handler.flush()
    lines = [r.line for r in store.tail_logs("job-log", 10)]
    assert len(lines) == 1 and "connecting with *** now" in lines[0] and secret not in lines[0]
    assert settings.tracking_enabled is False
