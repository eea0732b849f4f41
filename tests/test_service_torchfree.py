"""The API process never imports torch (nor mlflow); the worker's main process neither.

Checked in a fresh interpreter: importing the app, building it, and planning a real job
(Hydra composition + the stage graph, what POST /jobs does) leave torch out of sys.modules.
Workers import the stage runner, and with it torch, inside the task (after the pool forks).
"""

from __future__ import annotations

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
