"""Evaluate stages log ground truth | prediction | error tiles and gate maps with a legend."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from pipeline_support import mlflow_template, sqlite_tracking  # noqa: F401  (fixtures)

from pipelines.images import ERROR_MAX, GAP, error_map, scale_bar, tile
from pipelines.links import SHARED_VIEW_TAG, share_key


def test_tile_panels_are_truth_prediction_and_a_fixed_scale_error():
    rng = np.random.default_rng(0)
    gt = rng.random((5, 7, 3))
    pred = np.clip(gt + 0.1, 0, 1)
    for zoom in (1, 3):
        h, w = 5 * zoom, 7 * zoom
        out = tile(gt, pred, zoom)
        assert out.shape == (2 * h + GAP, 2 * w + GAP, 3) and out.dtype == np.uint8
        big = lambda a: a.repeat(zoom, axis=0).repeat(zoom, axis=1)  # noqa: E731
        # uint8 round trip: at most half a level off
        np.testing.assert_allclose(out[:h, :w] / 255.0, big(gt), atol=0.5 / 255 + 1e-12)
        np.testing.assert_allclose(out[:h, w + GAP :] / 255.0, big(pred), atol=0.5 / 255 + 1e-12)
        np.testing.assert_allclose(out[h + GAP :, :w] / 255.0, big(error_map(pred, gt)), atol=0.5 / 255 + 1e-12)
        assert (out[:, w : w + GAP] == 255).all() and (out[h : h + GAP] == 255).all()
    # the fourth panel holds the scale: a row of it is the colour map from 0 to ERROR_MAX, the
    # colours error_map gives those errors
    panel = tile(gt, pred, 30)[150 + GAP :, 210 + GAP :] / 255.0  # 150 x 210
    margin = panel.shape[1] // 16  # scale_panel's margin either side of the bar
    bar = scale_bar(panel.shape[1] - 2 * margin)[0]
    assert any(np.abs(row[margin:-margin] - bar).max() <= 0.5 / 255 + 1e-12 for row in panel), "no row is the error scale"
    ends = error_map(np.array([[[0.0] * 3, [ERROR_MAX] * 3]]), np.zeros((1, 2, 3)))[0]
    np.testing.assert_allclose(bar[[0, -1]], ends, atol=1e-12)
    # a perfect prediction maps to the colour map's bottom, an error past ERROR_MAX to its top,
    # whatever else is in the image (the scale does not follow the image's own maximum)
    perfect, worst = error_map(gt, gt), error_map(np.clip(gt + 2 * ERROR_MAX, 0, 1) * 0 + 1.0, np.zeros_like(gt))
    assert np.ptp(perfect.reshape(-1, 3), axis=0).max() == 0
    assert np.abs(worst - error_map(np.ones((1, 1, 3)), np.zeros((1, 1, 3)))).max() == 0
    assert perfect.sum() < worst[0, 0].sum()


@pytest.mark.slow
def test_evaluate_runs_log_triptychs_and_gate_legends(tmp_path, mlflow_template):  # noqa: F811
    from mlflow import MlflowClient

    from pipelines.config import compose_config
    from pipelines.run import run_pipeline

    cfg = copy.deepcopy(compose_config(["experiment=tiny", "tracking=off"]))
    cfg["workdir"], cfg["tracking"] = str(tmp_path), sqlite_tracking(mlflow_template, tmp_path)
    out = run_pipeline(cfg)
    client = MlflowClient(cfg["tracking"]["uri"])
    evaluate = {n: s["run_id"] for n, s in out["stages"].items() if n.startswith("evaluate/")}
    assert "evaluate/top1" in evaluate and "evaluate/baseline" in evaluate
    for name, run_id in evaluate.items():
        images = [a.path for a in client.list_artifacts(run_id, "images")]
        # one key per fixed view, the same keys for every model (MLflow writes "/" as "~")
        assert any(p.startswith("images/view~r_0+step+0") and p.endswith(".png") for p in images), (name, images)
        assert any(p.startswith("images/gate~r_0+step+0") for p in images) == (name == "evaluate/top1"), (name, images)
        gates = [a.path for a in client.list_artifacts(run_id, "gate")]
        assert (gates == ["gate/r_0_gate_legend.png"]) == (name == "evaluate/top1"), (name, gates)
    # the pipeline's comparison view lays out the keys the evaluate runs logged
    exp = client.get_experiment(client.get_run(out["run_id"]).info.experiment_id)
    state = json.loads(json.loads(exp.tags[SHARED_VIEW_TAG + share_key(out["run_id"])])["state"])
    cards = [c["imageKeys"] for c in state["compareRunCharts"] if c["type"] == "IMAGE"]
    logged = {p.split("+step+")[0].replace("images/", "", 1).replace("~", "/") for rid in evaluate.values()
              for p in (a.path for a in client.list_artifacts(rid, "images"))}
    assert logged == {"view/r_0", "gate/r_0"}, logged  # the tiny preset: one test view, one gated mixture
    assert sorted(cards) == [["gate/r_0"], ["view/r_0"]], cards  # one card a key, no key twice



def test_the_parent_run_gets_few_metrics_and_the_report_plots_as_images(tmp_path, mlflow_template):  # noqa: F811
    """The pipeline run's chart view: PSNR-per-model plots (log_image) and a handful of metric
    families, not every figure of every model."""
    from mlflow import MlflowClient
    from PIL import Image

    from pipelines.plots import plot_pareto
    from pipelines.run import PARENT_MODEL_METRICS, finish_pipeline_run
    from pipelines.tracking import Tracker

    tracking = sqlite_tracking(mlflow_template, tmp_path)
    models = [{"label": "baseline", "role": "baseline", "psnr": 30.0, "val_psnr": 30.2, "ssim": 0.9, "lpips": 0.1,
               "gflops_per_image": 2.0, "total_cpu_seconds": 10.0, "psnr_ci": {"ci_low": 29.5, "ci_high": 30.5, "n": 2}},
              {"label": "top1", "role": "moe", "psnr": 31.0, "val_psnr": 31.1, "ssim": 0.92, "lpips": 0.08,
               "gflops_per_image": 1.0, "total_cpu_seconds": 12.0}]
    plot = plot_pareto(models, "gflops_per_image", "GFLOPs per image", tmp_path / "psnr_vs_gflops.png", "t")
    tracker = Tracker(tracking)
    run_id = tracker.start_run("pipeline:t")
    finish_pipeline_run(tracking, run_id, tmp_path, {"report": {"models": models, "files": {"psnr_vs_gflops": plot.name}}})
    client = MlflowClient(tracking["uri"])
    run = client.get_run(run_id)
    families = {k.split("/")[0] for k in run.data.metrics if "/" in k}
    assert families <= set(PARENT_MODEL_METRICS) | {"gain_vs_best_control"} and "psnr" in families
    assert not any(k.startswith(("ssim/", "lpips/", "psnr_ci")) for k in run.data.metrics)
    assert run.data.metrics["psnr_gain_db"] == pytest.approx(1.0, abs=1e-12)  # 31 - 30, one subtraction
    images = [a.path for a in client.list_artifacts(run_id, "images")]
    logged = [p for p in images if p.startswith("images/comparison~psnr_vs_gflops+step+0") and p.endswith(".png")]
    assert logged, images
    with Image.open(plot) as src, Image.open(client.download_artifacts(run_id, logged[0], str(tmp_path / "dl"))) as got:
        assert got.size == src.size
