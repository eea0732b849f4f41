"""The trainer: learns, reports, checkpoints, resumes, is reproducible."""

import pytest
import torch

from moenerf.fields import build_field
from moenerf.render import render_image
from moenerf.train import TrainConfig, train_field, training_rays

from scenes import make_scene

SCENE = make_scene(n_train=8, n_test=2, size=16)


def cfg(**kw):
    base = dict(steps=60, batch_rays=256, log_every=10, progress=False, occupancy_every=0, checkpoint_every=0,
                checkpoint_fraction=0.0, checkpoint_seconds=0.0)  # only the checkpoints a test asks for
    base.update(kw)
    return TrainConfig(**base)


def field():
    torch.manual_seed(0)
    return build_field("dense", aabb=SCENE.aabb.tolist(), num_voxels=24**3)


def test_rays_that_miss_the_box_are_dropped():
    o, d, rgb = training_rays(SCENE, torch.tensor([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]]), "cpu")
    total = SCENE.split("train").num_images * 16 * 16
    assert 0 < o.shape[0] < total and o.shape == d.shape and rgb.shape[0] == o.shape[0]


@pytest.mark.slow
def test_training_reduces_the_loss():
    result = train_field(field(), SCENE, cfg(steps=80))
    first, last = result.history[0], result.history[-1]
    assert last["mse"] < 0.5 * first["mse"]
    assert result.steps_run == 80 and result.start_step == 0 and result.final_step == 80
    assert {"psnr", "rays_per_s", "samples_per_ray", "seconds"} <= set(last)


def test_same_seed_same_result():
    a = train_field(field(), SCENE, cfg(steps=15, seed=3))
    b = train_field(field(), SCENE, cfg(steps=15, seed=3))
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]


@pytest.mark.slow
def test_resume_continues_from_the_last_checkpoint(tmp_path):
    class Killed(Exception):
        pass

    def kill_at_25(step, _):
        if step == 25:
            raise Killed

    with pytest.raises(Killed):
        train_field(field(), SCENE, cfg(steps=40, log_every=5, checkpoint_every=10), tmp_path, on_log=kill_at_25)
    resumed = train_field(field(), SCENE, cfg(steps=40, log_every=5, checkpoint_every=10), tmp_path)
    assert resumed.start_step == 20 and resumed.steps_run == 20 and resumed.final_step == 40
    # the run as a whole equals an uninterrupted one (same RNG stream, optimizer state restored)
    straight = train_field(field(), SCENE, cfg(steps=40, log_every=5))
    assert resumed.history[-1]["loss"] == pytest.approx(straight.history[-1]["loss"], rel=1e-5)
    # and a finished run is not trained again
    again = train_field(field(), SCENE, cfg(steps=40, log_every=5, checkpoint_every=10), tmp_path)
    assert again.steps_run == 0


def test_reported_losses_are_added_and_logged():
    f = field()
    original = f.forward

    def forward_with_report(x, d):
        f.report_loss("extra", torch.tensor(0.25))
        f.report_stat("points", x.shape[0])
        return original(x, d)

    f.forward = forward_with_report
    result = train_field(f, SCENE, cfg(steps=10, log_every=10, opacity_entropy_weight=0.0))
    rec = result.history[-1]
    assert rec["loss/extra"] == 0.25 and rec["loss"] == pytest.approx(rec["mse"] + 0.25, rel=1e-5)
    assert rec["stat/points"] > 0


@pytest.mark.slow
def test_upsampling_schedule_rebuilds_the_optimizer_and_keeps_training():
    f = build_field("dense", aabb=SCENE.aabb.tolist(), num_voxels=24**3, upsample_steps=[20])
    result = train_field(f, SCENE, cfg(steps=40))
    assert result.field.resolution()["voxel_grid"] == result.field.resolution()["final_voxel_grid"]
    assert result.history[-1]["mse"] < result.history[0]["mse"]


@pytest.mark.slow
def test_training_with_an_occupancy_grid_refresh():
    result = train_field(field(), SCENE, cfg(steps=60, occupancy_every=20, occupancy_start=20))
    assert 0 < result.history[-1]["occupied_fraction"] < 0.8  # carved from the views' alpha
    assert result.occupancy is not None and result.occupancy.carved is not None
    assert result.history[-1]["mse"] < result.history[0]["mse"]
