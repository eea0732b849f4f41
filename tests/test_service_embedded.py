"""The embedded mode (no server at all): ``uvicorn`` with nothing configured starts its own
worker process, keeps jobs, broker and results in SQLite files of the state folder, and
survives a hard crash of both the API and its worker.

The stage runner is the fake, resumable one (``service.testing``); real pipelines run the
same way (test_service_e2e.py covers them with Redis and PostgreSQL).
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from service.testing import free_port, read_executions, service_env, start_fake_api

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
TOKEN = "embedded-token-0123456789"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


def children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def wait_job(base, job_id, timeout=150):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/jobs/{job_id}", headers=HEADERS, timeout=30).json()
        if job["state"] not in ("queued", "running"):
            return job
        time.sleep(0.5)
    raise AssertionError(f"job still {job['state']}: {job['progress']}")


def test_embedded_mode_runs_jobs_and_survives_a_crash_of_api_and_worker(tmp_path):
    env = service_env({
        "MOENERF_STATE_DIR": str(tmp_path / "state"),
        "MOENERF_API_TOKENS": f"me:{TOKEN}",
        "MOENERF_TRACKING_ENABLED": "false",
        "MOENERF_STAGE_RUNNER": "service.testing:fake_run_stage",
        "MOENERF_STAGE_LOCK_TTL": "3",
        "MOENERF_LOCK_RETRY_SECONDS": "0.5",
        "MOENERF_WORKER_MAX_TASKS_PER_CHILD": "1000",
        "MOENERF_DISPATCH_POLL_SECONDS": "0.5",
    })
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    procs = []
    try:
        api = start_fake_api(env, port, tmp_path, "api1")
        procs.append(api)
        assert httpx.get(f"{base}/health", timeout=10).json()["embedded_worker"] == "alive"
        r = httpx.post(f"{base}/jobs", headers=HEADERS, timeout=30,
                       json={"overrides": ["fake.experts=1", "fake.steps=20", "fake.step_seconds=0.25"]})
        assert r.status_code == 202
        job = r.json()
        key = next(s["key"] for s in job["stages"] if s["name"] == "pretrain/expert0")
        ckpt = tmp_path / "state" / "work" / "fake-stages" / key[:16] / "checkpoint.json"
        deadline = time.monotonic() + 120
        while not (ckpt.is_file() and json.loads(ckpt.read_text())["step"] >= 3):
            assert time.monotonic() < deadline, (tmp_path / "state" / "worker.log").read_text()[-3000:]
            time.sleep(0.05)
        # hard crash: the embedded worker (and its pool) and the API, all SIGKILLed
        for pid in children(api.pid):
            with_group = os.getpgid(pid)
            os.killpg(with_group, signal.SIGKILL)
        api.kill()
        assert not api.alive()

        api2 = start_fake_api(env, port, tmp_path, "api2")
        procs.append(api2)
        done = wait_job(base, job["id"])
        assert done["state"] == "succeeded", done["reason"]
        stage = next(s for s in done["stages"] if s["name"] == "pretrain/expert0")
        assert stage["attempts"] == 2 and stage["training"]["start_step"] >= 3  # resumed, not restarted
        runs = [e for e in read_executions(tmp_path / "state" / "work") if e["key"] == key]
        assert [e["event"] for e in runs] == ["start", "start", "end"]
        for name in ("jobs.sqlite", "celery-broker.sqlite", "celery-results.sqlite"):
            assert (tmp_path / "state" / name).is_file()
    finally:
        for proc in procs:
            for pid in children(proc.pid):
                with_suppress_kill(pid)
            proc.stop()


def with_suppress_kill(pid: int) -> None:
    try:
        os.killpg(os.getpgid(pid), signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
