"""The job view shows a running stage's step/ETA: the stage's training steps (the pipeline's
progress callback) reach the job record through the stage's heartbeat."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from service.api.views import job_out
from service.execution import execute_stage
from service.settings import Settings
from service.store import JobStore, NewJob, NewStage


def _job(store: JobStore) -> str:
    spec = {"name": "pretrain/expert0", "kind": "pretrain", "config": {"train": {"steps": 40}}, "deps": [], "key": "k" * 64,
            "runtime": {}}
    stage = NewStage(name="pretrain/expert0", kind="pretrain", key="k" * 64, deps=[], spec=spec)
    new = NewJob(request={}, overrides=[], config={}, stages=[stage], name="p", plan_meta={})
    return store.submit(owner_hash="h" * 64, owner_name="t", jobs=[new]).job_ids[0]


def test_a_running_stage_shows_step_eta_loss_and_psnr(tmp_path):
    from pipelines.progress import tee

    settings = Settings(state_dir=tmp_path / "state", tracking_enabled=False, stage_lock_ttl=0.6, api_tokens="")
    settings.prepare_dirs()
    store = JobStore(f"sqlite:///{tmp_path / 'jobs.db'}")
    store.create_schema()
    job_id = _job(store)
    request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(settings=settings)))
    seen = {}

    def runner(spec, inputs, workdir, tracking):
        log = tee(lambda step, record: None)  # what pipelines.stages hands the trainer
        log(10, {"loss": 0.5, "psnr": 12.0})
        time.sleep(0.3)
        log(20, {"loss": 0.25, "psnr": 15.5})
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # the heartbeat (every 0.2 s here) writes the figures
            stage = job_out(request, store.get_job(job_id)).stages[0]
            if stage.progress is not None and stage.progress.step == 20:
                seen["stage"] = stage
                break
            time.sleep(0.05)
        return {"name": spec["name"], "key": spec["key"], "run_id": None}

    out = execute_stage(store, settings, job_id, "pretrain/expert0", 0, "test:1", runner=runner, tracking=lambda: None)
    assert out["action"] == "ran", out
    st = seen["stage"]
    assert st.state == "running"
    p = st.progress
    assert (p.index, p.count, p.step, p.total, p.loss, p.psnr) == (1, 1, 20, 40, 0.25, 15.5)
    # 10 steps in >= 0.3 s: 20 steps left take >= 0.6 s (and far less than a minute on any machine)
    assert 0.6 * 0.99 <= p.eta_seconds < 60
    done = job_out(request, store.get_job(job_id)).stages[0]
    assert done.state == "succeeded" and done.progress is None  # the outputs replaced the live figures
