"""Faults against the real Redis and PostgreSQL on 127.0.0.1, with real worker and API processes.

- a worker killed with SIGKILL mid-stage: the job still finishes, the stage resumed from its
  checkpoint (attempt 2, start step > 0), never ran twice at once;
- the API killed and restarted: no job lost, none duplicated;
- Redis restarted (a private redis-server with an append-only file on another loopback port;
  the shared one on 6379 is never restarted): queued jobs still run, and a job submitted
  while Redis was down is published when it is back;
- the visibility-timeout trap (a stage longer than the timeout, two workers): the duplicate
  delivery waits on the stage lock instead of running the stage a second time.

The stage runner is ``service.testing.fake_run_stage`` (resumable, sleeps instead of
training) so these take tens of seconds; test_service_e2e.py runs the real pipelines.
Redis: DB 13 (broker) and 14 (results) of the shared server, flushed before and after.
PostgreSQL: a database created and dropped by the fixture.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import pytest

from service.testing import (
    REDIS_URL,
    RedisServer,
    flush_redis_db,
    free_port,
    pg_database,
    read_executions,
    service_env,
    services_available,
    start_fake_api,
    start_worker,
)

pytestmark = [pytest.mark.services, pytest.mark.slow, pytest.mark.timeout(300)]
TOKEN = "faults-token-0123456789"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def database():
    missing = services_available()
    if missing:
        pytest.skip(missing)
    with pg_database() as url:
        yield url


@pytest.fixture
def stack(tmp_path, database):
    """Settings for one test: its own state folder and work folder, the shared DB and Redis DBs."""
    import sqlalchemy

    broker, backend = f"{REDIS_URL}/13", f"{REDIS_URL}/14"
    for url in (broker, backend):
        flush_redis_db(url)
    env = {
        "MOENERF_STATE_DIR": str(tmp_path / "state"),
        "MOENERF_DATABASE_URL": database,
        "MOENERF_BROKER_URL": broker,
        "MOENERF_RESULT_BACKEND": backend,
        "MOENERF_API_TOKENS": f"tester:{TOKEN}",
        "MOENERF_EMBEDDED_WORKER": "false",
        "MOENERF_TRACKING_ENABLED": "false",
        "MOENERF_STAGE_RUNNER": "service.testing:fake_run_stage",
        "MOENERF_VISIBILITY_TIMEOUT": "6",
        "MOENERF_UNACKED_RESTORE_INTERVAL": "1",
        "MOENERF_STAGE_LOCK_TTL": "3",
        "MOENERF_LOCK_RETRY_SECONDS": "0.5",
        "MOENERF_WORKER_MAX_TASKS_PER_CHILD": "1000",
        "MOENERF_DISPATCH_POLL_SECONDS": "0.5",
    }
    procs = []
    ctx = {"env": env, "tmp": tmp_path, "procs": procs, "work": tmp_path / "state" / "work"}
    yield ctx
    for proc in procs:
        proc.stop()
    for url in (broker, backend):
        flush_redis_db(url)
    engine = sqlalchemy.create_engine(database)
    with engine.begin() as conn:  # the next test starts from empty tables
        for table in ("job_logs", "stage_locks", "idempotency_keys", "stages", "jobs", "sweeps"):
            conn.execute(sqlalchemy.text(f"DELETE FROM {table}"))
    engine.dispose()


def api(ctx, name="api"):
    port = ctx.get("port") or free_port()
    ctx["port"] = port
    proc = start_fake_api(service_env(ctx["env"]), port, ctx["tmp"], name)
    ctx["procs"].append(proc)
    return proc, f"http://127.0.0.1:{port}"


def worker(ctx, name):
    proc = start_worker(service_env(ctx["env"]), name, ctx["tmp"])
    ctx["procs"].append(proc)
    return proc


def submit(base, overrides, key=None):
    headers = dict(HEADERS, **({"Idempotency-Key": key} if key else {}))
    r = httpx.post(f"{base}/jobs", json={"overrides": overrides}, headers=headers, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()


def get(base, job_id):
    return httpx.get(f"{base}/jobs/{job_id}", headers=HEADERS, timeout=30).json()


def wait_state(base, job_ids, timeout=150.0, procs=()):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        jobs = [get(base, j) for j in job_ids]
        if all(j["state"] in ("succeeded", "failed", "cancelled") for j in jobs):
            return jobs
        time.sleep(0.5)
    logs = "\n".join(p.log_text()[-3000:] for p in procs)
    raise AssertionError(f"jobs not finished: {[(j['id'], j['state'], j['progress']) for j in jobs]}\n{logs}")


def stage(job, name):
    return next(s for s in job["stages"] if s["name"] == name)


def checkpoint_step(work: Path, key: str) -> int:
    path = work / "fake-stages" / key[:16] / "checkpoint.json"
    try:
        return json.loads(path.read_text())["step"]
    except (OSError, ValueError):
        return 0


def assert_no_overlap(executions):
    """No two executions of one stage key at the same time."""
    by_key = {}
    for e in executions:
        by_key.setdefault(e["key"], []).append(e)
    for key, events in by_key.items():
        running = 0
        for e in sorted(events, key=lambda e: e["start"] if e["event"] == "start" else e["end"]):
            running += 1 if e["event"] == "start" else -1
            # a killed execution never logs its end: count it ended when the next one starts
            running = min(running, 1)
            assert running <= 1, key


def test_worker_sigkill_mid_stage_resumes_from_its_checkpoint(stack):
    _, base = api(stack)
    job = submit(base, ["fake.experts=1", "fake.steps=30", "fake.step_seconds=0.2"])
    key = stage(job, "pretrain/expert0")["key"]
    first = worker(stack, "w1")
    deadline = time.monotonic() + 90
    while checkpoint_step(stack["work"], key) < 3:
        assert time.monotonic() < deadline, first.log_text()[-3000:]
        time.sleep(0.05)
    first.kill()  # SIGKILL to the whole worker: main process and pool child
    killed_at = checkpoint_step(stack["work"], key)
    assert 3 <= killed_at < 30
    assert get(base, job["id"])["state"] == "running"
    second = worker(stack, "w2")
    (done,) = wait_state(base, [job["id"]], procs=[second])
    assert done["state"] == "succeeded", done["reason"]
    resumed = stage(done, "pretrain/expert0")
    assert resumed["attempts"] == 2
    assert resumed["training"]["start_step"] >= killed_at  # resumed, not restarted
    assert resumed["training"]["steps_run"] == 30 - resumed["training"]["start_step"]
    runs = [e for e in read_executions(stack["work"]) if e["key"] == key]
    assert [e["event"] for e in runs] == ["start", "start", "end"]
    assert runs[0]["start_step"] == 0 and runs[1]["start_step"] >= killed_at
    assert all(s["attempts"] == 1 for s in done["stages"] if s["name"] != "pretrain/expert0")
    assert_no_overlap(read_executions(stack["work"]))


def test_api_restart_loses_no_job(stack):
    api_proc, base = api(stack)
    ids = [submit(base, [f"seed={i}", "fake.experts=1"], key=f"k{i}")["id"] for i in range(3)]
    api_proc.kill()  # SIGKILL: no shutdown hook runs
    _, base = api(stack, "api2")
    listed = httpx.get(f"{base}/jobs", headers=HEADERS, timeout=30).json()
    assert sorted(j["id"] for j in listed["items"]) == sorted(ids) and listed["total"] == 3
    # a client retrying after the crash gets the job it created, not a new one
    assert submit(base, ["seed=0", "fake.experts=1"], key="k0")["id"] == ids[0]
    w = worker(stack, "w1")
    jobs = wait_state(base, ids, procs=[w])
    assert [j["state"] for j in jobs] == ["succeeded"] * 3
    starts = [e for e in read_executions(stack["work"]) if e["event"] == "start"]
    assert len(starts) == len({e["key"] for e in starts})  # every stage ran once


def test_redis_restart_keeps_queued_jobs(stack, tmp_path):
    redis_server = RedisServer(tmp_path / "redis")
    redis_server.start()
    try:
        stack["env"]["MOENERF_BROKER_URL"] = f"{redis_server.url}/0"
        stack["env"]["MOENERF_RESULT_BACKEND"] = f"{redis_server.url}/1"
        _, base = api(stack)
        queued = [submit(base, [f"seed={i}", "fake.experts=1"])["id"] for i in range(2)]
        import redis

        broker = redis.Redis.from_url(f"{redis_server.url}/0")
        deadline = time.monotonic() + 30
        while broker.llen("moenerf.stages") < 2:  # published: both jobs' first stages are in Redis now
            assert time.monotonic() < deadline, "the jobs were not published"
            time.sleep(0.05)
        redis_server.stop()
        during = submit(base, ["seed=7", "fake.experts=1"])["id"]  # accepted while Redis is down
        assert get(base, during)["state"] == "queued"
        redis_server.start()
        w = worker(stack, "w1")
        jobs = wait_state(base, [*queued, during], procs=[w])
        assert [j["state"] for j in jobs] == ["succeeded"] * 3, [j["reason"] for j in jobs]
    finally:
        for proc in stack["procs"]:
            proc.stop()
        stack["procs"].clear()
        redis_server.stop()


def test_a_redelivered_long_stage_waits_on_the_lock_instead_of_running_twice(stack):
    stack["env"]["MOENERF_VISIBILITY_TIMEOUT"] = "2"  # far below the stage's 6 s: Redis redelivers it
    _, base = api(stack)
    job = submit(base, ["fake.experts=1", "fake.steps=12", "fake.step_seconds=0.5"])
    workers = [worker(stack, "w1"), worker(stack, "w2")]
    (done,) = wait_state(base, [job["id"]], procs=workers)
    assert done["state"] == "succeeded", done["reason"]
    executions = read_executions(stack["work"])
    starts = [e for e in executions if e["event"] == "start"]
    assert len(starts) == len({e["key"] for e in starts}) == len(done["stages"])  # each stage ran once
    assert_no_overlap(executions)
    assert all(s["attempts"] == 1 for s in done["stages"])
    logs = "".join(w.log_text() for w in workers)
    assert "Retry in" in logs  # the redelivered copy met the lock and backed off


def test_cancelling_a_running_job_stops_its_stage_and_the_graph(stack):
    _, base = api(stack)
    job = submit(base, ["fake.experts=1", "fake.steps=60", "fake.step_seconds=0.25"])
    key = stage(job, "pretrain/expert0")["key"]
    w = worker(stack, "w1")
    deadline = time.monotonic() + 90
    while checkpoint_step(stack["work"], key) < 2:
        assert time.monotonic() < deadline, w.log_text()[-3000:]
        time.sleep(0.05)
    r = httpx.post(f"{base}/jobs/{job['id']}/cancel", headers=HEADERS, timeout=30)
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    deadline = time.monotonic() + 30
    while "stopped, the job was cancelled" not in w.log_text():  # a heartbeat noticed and interrupted it
        assert time.monotonic() < deadline, w.log_text()[-3000:]
        time.sleep(0.1)
    assert checkpoint_step(stack["work"], key) < 60  # stopped before the end
    done = get(base, job["id"])
    assert done["state"] == "cancelled" and done["reason"] == "cancelled by tester"
    assert {s["state"] for s in done["stages"][1:]} == {"cancelled"}
    runs = [e for e in read_executions(stack["work"]) if e["key"] == key]
    assert [e["event"] for e in runs] == ["start"]  # interrupted, never finished
    assert not any(e["stage"] == "finetune/top1" for e in read_executions(stack["work"]))
    assert w.alive()  # the worker survives the interruption and takes the next job
    nxt = submit(base, ["fake.experts=1", "seed=5"])
    (after,) = wait_state(base, [nxt["id"]], procs=[w])
    assert after["state"] == "succeeded"


def test_a_stage_that_kills_its_worker_every_time_fails_the_job_after_the_cap(stack):
    stack["env"]["MOENERF_STAGE_MAX_ATTEMPTS"] = "2"
    _, base = api(stack)
    job = submit(base, ["fake.experts=1", "fake.crash=pretrain_expert0"])
    w = worker(stack, "w1")
    (done,) = wait_state(base, [job["id"]], procs=[w])
    assert done["state"] == "failed"
    assert "started 2 times without finishing" in done["reason"]
    poison = stage(done, "pretrain/expert0")
    assert poison["state"] == "failed" and poison["attempts"] == 3
    starts = [e for e in read_executions(stack["work"]) if e["stage"] == "pretrain/expert0"]
    assert len(starts) == 2  # the pool process died twice, then the stage was not started again
    assert stage(done, "finetune/top1")["state"] == "pending"
    assert w.alive()  # the worker's main process replaced its pool process each time
