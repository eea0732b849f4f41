"""The trainer's non-finite guard inside a pipeline stage: the stage's MLflow run ends FAILED
with the guard's one-line reason (the stage runner's exception path records it)."""

import copy

import pytest
import torch
from pipeline_support import fake_stages, mlflow_template, sqlite_tracking  # noqa: F401  (fixtures)

from pipelines.config import compose_config
from pipelines.run import run_pipeline
from pipelines.stages import StageFailed, _train_and_save, override_stages

from scenes import make_scene


def _nan_baseline(ctx):
    """The real train-and-save path of a stage, on a field whose density grid is partly NaN."""
    from moenerf.fields import build_field
    from moenerf.train import TrainConfig

    scene = make_scene(n_train=2, n_test=1, size=8)
    field = build_field("dense", aabb=scene.aabb.tolist(), num_voxels=8**3, mlp_hidden=8, upsample_steps=[])
    with torch.no_grad():
        field.density_grid.grid[:, :, :, :3] = float("nan")  # [1, nx, ny, nz, 1]: three z slabs
    cfg = TrainConfig(steps=3, batch_rays=32, progress=False, occupancy_every=0, carve=False)
    return _train_and_save(ctx, field, scene, cfg)


@pytest.mark.slow  # a pipeline with MLflow on SQLite: several seconds
def test_a_non_finite_field_fails_the_stage_with_the_reason(tmp_path, fake_stages, mlflow_template):
    from mlflow import MlflowClient

    cfg = copy.deepcopy(compose_config(["experiment=tiny", "tracking=off", "moe.top_k=[1]"]))
    cfg["workdir"] = str(tmp_path)
    cfg["tracking"] = sqlite_tracking(mlflow_template, tmp_path)
    with override_stages({"baseline": _nan_baseline}):
        with pytest.raises(StageFailed) as info:
            run_pipeline(cfg)
    assert info.value.stage.startswith("baseline")
    client = MlflowClient(cfg["tracking"]["uri"])
    exp = client.get_experiment_by_name("test").experiment_id
    failed = {r.info.run_name: r for r in client.search_runs([exp], filter_string="attributes.status = 'FAILED'")}
    reason = failed[info.value.stage].data.tags["failure_reason"]
    assert reason.startswith("NonFiniteError: training: the field holds non-finite values in density_grid.grid")
