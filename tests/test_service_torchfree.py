"""The API process never imports torch (nor mlflow); importing the worker module neither.

Checked in a fresh interpreter: importing the app, building it, and planning a real job
(Hydra composition + the stage graph, what POST /jobs does) leave torch out of sys.modules.
Stage processes get torch from the process they fork from: the embedded mode's stage
server, or a Celery worker's main process once the worker starts (``worker_init``), never
at import (``tests/test_service_stage_server.py``, ``tests/test_service_worker.py``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys
import service.app, service.worker, service.mlflow_runs, service.executor, service.stage_process
from service.app import create_app
from service.planning import Planner
from service.settings import Settings
assert service.worker.celery_app.main == "moenerf"
heavy = [m for m in ("torch", "mlflow", "pipelines.stages", "moenerf.train") if m in sys.modules]
assert not heavy, f"after import: {heavy}"
settings = Settings(state_dir=sys.argv[1])
create_app(settings, embedded_worker=False)
job = Planner(settings).plan_job({"overrides": ["experiment=tiny", "moe.num_experts=3"]})
assert [s.name for s in job.stages][:4] == ["scene", "pretrain/expert0", "pretrain/expert1", "pretrain/expert2"]
heavy = [m for m in ("torch", "mlflow", "pipelines.stages", "moenerf.train") if m in sys.modules]
assert not heavy, f"after planning a job: {heavy}"
print("torch-free")
"""


@pytest.mark.slow  # a fresh interpreter importing FastAPI, Celery and Hydra: ~5 s on 2 busy cores
def test_api_and_worker_main_process_stay_torch_free(tmp_path):
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and "torch-free" in r.stdout, r.stdout + r.stderr


PRELOAD_SCRIPT = r"""
import sys
import service.worker
from celery import signals
assert "torch" not in sys.modules
signals.worker_init.send(sender=None)  # what a starting worker sends in its main process
from service.stage_process import PRELOAD
missing = [m for m in PRELOAD if m not in sys.modules]
assert not missing, missing
import threading
assert threading.active_count() == 1, threading.enumerate()  # nothing a fork could copy mid-lock
print("preloaded")
"""


@pytest.mark.slow  # imports torch, MLflow and the pipelines: ~8 s
def test_a_starting_worker_preloads_the_stage_modules_before_its_pool_forks(tmp_path):
    r = subprocess.run([sys.executable, "-c", PRELOAD_SCRIPT], cwd=ROOT, capture_output=True, text=True,
                       timeout=300, env={**os.environ, "MOENERF_STATE_DIR": str(tmp_path)})
    assert r.returncode == 0 and "preloaded" in r.stdout, r.stdout + r.stderr
