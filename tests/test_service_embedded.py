"""The embedded mode (no server at all): ``uvicorn`` with nothing configured runs the stage
graph itself, one process per stage (forked by its stage server), and keeps every record in
SQLite files of the state folder.  Tested: concurrent jobs all succeed; a stage process SIGKILLed mid-stage is
resumed at once from its checkpoint; an API SIGKILLed mid-stage leaves its stage process
running to the end, and the restarted API carries on; cancelling ends the job.

The stage runner is the fake, resumable one (``service.testing``); real pipelines run the
same way (``bench/soak.py`` runs the tiny preset).
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from service.execution import process_alive
from service.testing import free_port, read_executions, service_env, stage_holders, start_fake_api

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
TOKEN = "embedded-token-0123456789"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


def stage_processes(state: Path) -> dict[int, str]:
    """pid -> command line of every live ``service.stage_process`` of the state folder ``state``
    (the stage server and the stage processes it forked)."""
    out = {}
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            text = cmd.read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (cmd.parent / "stat").read_text().rsplit(")", 1)[1].split()[0]
            ours = f"MOENERF_STATE_DIR={state}".encode() in (cmd.parent / "environ").read_bytes()
        except OSError:
            continue
        if "service.stage_process" in text and stat != "Z" and ours:
            out[int(cmd.parent.name)] = text
    return out


def wait_job(base, job_id, timeout=150):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/jobs/{job_id}", headers=HEADERS, timeout=30).json()
        if job["state"] not in ("queued", "running"):
            return job
        time.sleep(0.3)
    raise AssertionError(f"job still {job['state']}: {job['progress']}")


def wait_checkpoint(ckpt: Path, step: int, log: Path, timeout=120) -> None:
    deadline = time.monotonic() + timeout
    while not (ckpt.is_file() and json.loads(ckpt.read_text())["step"] >= step):
        assert time.monotonic() < deadline, log.read_text()[-3000:] if log.is_file() else "no worker.log"
        time.sleep(0.05)


@pytest.fixture
def embedded(tmp_path):
    env = service_env({
        "MOENERF_STATE_DIR": str(tmp_path / "state"),
        "MOENERF_API_TOKENS": f"me:{TOKEN}",
        "MOENERF_TRACKING_ENABLED": "false",
        "MOENERF_STAGE_RUNNER": "service.testing:fake_run_stage",
        "MOENERF_STAGE_LOCK_TTL": "60",  # long: a resume must not wait for it
        "MOENERF_WORKER_CONCURRENCY": "2",
        "MOENERF_DISPATCH_POLL_SECONDS": "0.5",
    })
    port = free_port()
    procs = []
    state = tmp_path / "state"

    def start(name):
        api = start_fake_api(env, port, tmp_path, name)
        procs.append(api)
        return api

    yield start, f"http://127.0.0.1:{port}", state, f"sqlite:///{state / 'jobs.sqlite'}"
    for proc in procs:
        proc.stop()
    left = stage_processes(state)
    for pid in left:  # do not leak them, then fail: none should be left
        os.kill(pid, signal.SIGKILL)
    assert not left, f"stage processes outlived the test: {left}"


def test_concurrent_jobs_all_succeed_and_a_killed_stage_process_resumes_at_once(embedded):
    start, base, state, db = embedded
    start("api1")
    assert httpx.get(f"{base}/health", timeout=10).json()["embedded_worker"] == "alive"
    jobs = [httpx.post(f"{base}/jobs", headers=HEADERS, timeout=30,
                       json={"overrides": ["fake.experts=2", "fake.steps=4", "fake.step_seconds=0.05", f"seed={i}"]}).json()
            for i in range(4)]
    slow = httpx.post(f"{base}/jobs", headers=HEADERS, timeout=30,
                      json={"overrides": ["fake.experts=1", "fake.steps=40", "fake.step_seconds=0.1", "seed=99"]}).json()
    key = next(s["key"] for s in slow["stages"] if s["name"] == "pretrain/expert0")
    wait_checkpoint(state / "work" / "fake-stages" / key[:16] / "checkpoint.json", 3, state / "worker.log")
    victim = stage_holders(db, slow["id"])["pretrain/expert0"]
    assert victim in stage_processes(state)
    killed_at = time.monotonic()
    os.kill(victim, signal.SIGKILL)
    done = [wait_job(base, job["id"]) for job in [*jobs, slow]]
    assert [d["state"] for d in done] == ["succeeded"] * 5, [d["reason"] for d in done]
    stage = next(s for s in done[-1]["stages"] if s["name"] == "pretrain/expert0")
    assert stage["attempts"] == 2 and stage["training"]["start_step"] >= 3  # resumed, not restarted
    runs = [e for e in read_executions(state / "work") if e["key"] == key]
    assert [e["event"] for e in runs] == ["start", "start", "end"]
    # resumed at once: long before the 60 s lease of the dead process could have expired
    assert runs[1]["start"] - time.time() + (time.monotonic() - killed_at) < 30
    assert not (state / "celery-broker.sqlite").exists()


def test_a_killed_api_leaves_its_stage_running_and_the_next_api_carries_on(embedded):
    start, base, state, db = embedded
    api = start("api1")
    job = httpx.post(f"{base}/jobs", headers=HEADERS, timeout=30,
                     json={"overrides": ["fake.experts=1", "fake.steps=30", "fake.step_seconds=0.1"]}).json()
    key = next(s["key"] for s in job["stages"] if s["name"] == "pretrain/expert0")
    ckpt = state / "work" / "fake-stages" / key[:16] / "checkpoint.json"
    wait_checkpoint(ckpt, 3, state / "worker.log")
    running = list(stage_holders(db, job["id"]).values())
    assert len(running) == 1 and running[0] in stage_processes(state)
    api.kill()  # SIGKILL to the API alone: its stage process is in a session of its own
    # the stage goes on after its API died (a positive signal: its checkpoint advances)
    step = json.loads(ckpt.read_text())["step"]
    wait_checkpoint(ckpt, step + 3, state / "worker.log", timeout=30)
    start("api2")
    done = wait_job(base, job["id"])
    assert done["state"] == "succeeded", done["reason"]
    stage = next(s for s in done["stages"] if s["name"] == "pretrain/expert0")
    assert stage["attempts"] == 1 and stage["training"]["start_step"] == 0  # finished by its first process
    runs = [e for e in read_executions(state / "work") if e["key"] == key]
    assert [e["event"] for e in runs] == ["start", "end"] and runs[0]["pid"] == running[0]


def test_cancel_interrupts_the_running_stage(embedded):
    start, base, state, db = embedded
    start("api1")
    job = httpx.post(f"{base}/jobs", headers=HEADERS, timeout=30,
                     json={"overrides": ["fake.experts=1", "fake.steps=200", "fake.step_seconds=0.1"]}).json()
    key = next(s["key"] for s in job["stages"] if s["name"] == "pretrain/expert0")
    wait_checkpoint(state / "work" / "fake-stages" / key[:16] / "checkpoint.json", 2, state / "worker.log")
    pid = stage_holders(db, job["id"])["pretrain/expert0"]
    r = httpx.post(f"{base}/jobs/{job['id']}/cancel", headers=HEADERS, timeout=30)
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    deadline = time.monotonic() + 30
    while process_alive(pid):
        assert time.monotonic() < deadline, "the cancelled stage kept running"
        time.sleep(0.1)
    runs = [e for e in read_executions(state / "work") if e["key"] == key]
    assert [e["event"] for e in runs] == ["start"]  # interrupted: it never ended normally
