"""Evaluate stages log ground truth | prediction | error triptychs and gate maps with a legend."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from pipeline_support import mlflow_template, sqlite_tracking  # noqa: F401  (fixtures)

from pipelines.images import ERROR_MAX, GAP, error_map, triptych


def test_triptych_panels_are_truth_prediction_and_a_fixed_scale_error():
    rng = np.random.default_rng(0)
    gt = rng.random((5, 7, 3))
    pred = np.clip(gt + 0.1, 0, 1)
    row = triptych(gt, pred)
    assert row.shape == (5, 3 * 7 + 2 * GAP, 3) and row.dtype == np.uint8
    # uint8 round trip: at most half a level off
    np.testing.assert_allclose(row[:, :7] / 255.0, gt, atol=0.5 / 255 + 1e-12)
    np.testing.assert_allclose(row[:, 7 + GAP : 14 + GAP] / 255.0, pred, atol=0.5 / 255 + 1e-12)
    assert (row[:, 7 : 7 + GAP] == 255).all()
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
