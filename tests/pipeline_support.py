"""Shared helpers of the pipeline tests: fake stage functions (to test orchestration without
training) and a migrated SQLite MLflow store to copy (creating one costs several seconds)."""

from __future__ import annotations

import json
import shutil
import time
import zlib
from pathlib import Path

import pytest

CALLS: list[str] = []  # stage names, in the order the fakes ran them


def fake_scene(ctx):
    CALLS.append(ctx.spec.name)
    out = ctx.stage_dir / "dataset"
    out.mkdir(exist_ok=True)
    (out / "transforms_train.json").write_text("{}")
    return {"files": {"dataset": out}}


def fake_train(ctx):
    """pretrain / finetune / baseline: 'trains' for the configured steps, logs stepped metrics."""
    CALLS.append(ctx.spec.name)
    cfg = ctx.config
    steps = int(cfg.get("extra_steps") or cfg["train"]["steps"])
    for step in range(1, steps + 1, max(1, steps // 3)):
        ctx.log_metrics(step, {"loss": 1.0 / step, "psnr": 10.0 + step})
    ckpt = ctx.stage_dir / "field.pt"
    ckpt.write_text(json.dumps({"stage": ctx.spec.name, "inputs": sorted(ctx.inputs)}))
    seconds = float(steps) / 1000.0
    out = {"files": {"checkpoint": ckpt}, "training": {"start_step": 0, "steps_run": steps, "final_step": steps,
                                                       "train_seconds": seconds}}
    if ctx.spec.kind == "equal_time":  # a two-point curve, as the real stage records
        out["curve"] = [{"step": 0, "cpu_seconds": 1.0, "wall_seconds": 1.0, "val_psnr": 29.0},
                        {"step": steps, "cpu_seconds": 2.0, "wall_seconds": 2.0, "val_psnr": 30.0}]
    return out


def fake_psnr(model: str, key: str) -> float:
    base = {"baseline": 30.0, "ensemble": 31.0}.get(model, 29.0)
    if model.startswith("top"):
        base = 30.0 + 0.4 * int(model[3:])
    return base + (zlib.crc32(key.encode()) % 100) / 1000.0


def fake_evaluate(ctx):
    CALLS.append(ctx.spec.name)
    model_dep = [d for d in ctx.spec.deps if d != "scene"][0]
    psnr = fake_psnr(ctx.config["model"], ctx.inputs[model_dep]["key"])
    k = int(ctx.config["model"][3:]) if ctx.config["model"].startswith("top") else 1
    views = [psnr - 0.1, psnr, psnr + 0.1]  # per-view figures whose mean is psnr
    results = {
        "metrics": {"psnr": {"mean": psnr}, "ssim": {"mean": 0.9}, "lpips": {"mean": None},
                    "gflops_per_image": 0.1 * k, "nonzero_parameters": 1000 * k},
        "per_image": [{"name": f"v{i}", "psnr": v} for i, v in enumerate(views)],
        "validation": {"psnr": {"mean": psnr + 0.5}, "per_image": [{"name": f"r{i}", "psnr": v + 0.5} for i, v in enumerate(views)]},
        "timings": {"render_seconds_per_image": 0.01 * k},
        "cost": {"points_by_component_per_image": {"expert0.forward": 30.0 * k, "expert1.forward": 10.0 * k}},
        "budget": ctx.config["budget"],
    }
    path = ctx.stage_dir / "results.json"
    path.write_text(json.dumps(results))
    from pipelines.results import summarize_results

    ctx.log_summary({k: v for k, v in summarize_results(results).items() if v is not None})  # as the real stage logs
    ctx.log_artifact(path)
    return {"files": {"results": path}, "model": ctx.config["model"], "metrics": {"psnr": psnr}}


def fast_report(ctx):
    """The real report without its plots (matplotlib would dominate these tests' time)."""
    from pipelines.report import collect_models, write_report

    models = collect_models(ctx.config["models"], ctx.inputs, ctx.workdir)
    files = write_report(models, ctx.config["meta"], ctx.stage_dir, plots=False)
    for path in files.values():
        ctx.log_artifact(path, "report")
    return {"files": files, "models": models}


FAKES = {"scene": fake_scene, "pretrain": fake_train, "finetune": fake_train, "baseline": fake_train,
         "restart": fake_train, "equal_time": fake_train, "evaluate": fake_evaluate, "report": fast_report}


@pytest.fixture
def fake_stages():
    from pipelines.stages import override_stages

    CALLS.clear()
    with override_stages(FAKES):
        yield CALLS


@pytest.fixture(scope="session")
def mlflow_template(tmp_path_factory):
    """A SQLite MLflow store with its schema created, copied by :func:`sqlite_tracking`."""
    from mlflow import MlflowClient

    path = tmp_path_factory.mktemp("mlflow-template") / "mlflow.db"
    MlflowClient(f"sqlite:///{path}").search_experiments()
    return path


def sqlite_tracking(template: Path, workdir: Path, experiment: str = "test") -> dict:
    workdir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(template, workdir / "mlflow.db")
    return {"enabled": True, "uri": f"sqlite:///{workdir / 'mlflow.db'}", "experiment": experiment,
            "artifact_location": (workdir / "mlartifacts").as_uri(), "log_checkpoints": True}


def wait_for(predicate, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
