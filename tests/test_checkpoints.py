"""Checkpoints a run can rely on: a default interval that leaves one to resume from, a line
saying it resumed, a run folder that refuses another command, torn files named in one line."""

import json
from pathlib import Path

import pytest
import torch

from moenerf.cli import main
from moenerf.fields import build_field
from moenerf.fields.checkpoint import load_checkpoint, save_checkpoint
from moenerf.train import CHECKPOINT_NAME, TrainConfig, train_field

from scenes import make_scene

FIXTURE = Path(__file__).parent / "fixtures" / "handmade_blender"
SCENE = make_scene(n_train=2, n_test=1, size=8)
TINY = ["--steps", "4", "--batch-rays", "32", "--set", "num_voxels=512", "--set", "mlp_hidden=8", "--no-progress",
        "--eval-max-images", "1"]


class Killed(Exception):
    pass


def dense(family="dense"):
    torch.manual_seed(0)
    kwargs = {"num_voxels": 8**3, "mlp_hidden": 8, "upsample_steps": []} if family == "dense" else {}
    return build_field(family, aabb=SCENE.aabb.tolist(), **kwargs)


def quick(**kw):
    base = dict(batch_rays=64, log_every=1, progress=False, occupancy_every=0, carve=False)
    base.update(kw)
    return TrainConfig(**base)


def kill_at(n):
    def on_log(step, _):
        if step == n:
            raise Killed

    return on_log


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("moenerf: error:"), err
    return err[0]


def test_default_interval_leaves_a_checkpoint_and_resuming_says_so(tmp_path, capsys):
    # with default checkpoint settings (every 10% of the steps, every 60 s) a run killed past its
    # first tenth resumes; the step-count default alone (every 1000 steps) left nothing at 400
    with pytest.raises(Killed):
        train_field(dense(), SCENE, quick(steps=40), tmp_path, on_log=kill_at(27))
    assert (tmp_path / CHECKPOINT_NAME).is_file()
    resumed = train_field(dense(), SCENE, quick(steps=40), tmp_path)
    assert resumed.start_step == 24 and resumed.final_step == 40
    assert "resuming from step 24 of 40" in capsys.readouterr().err


def test_time_based_checkpoint(tmp_path):
    # no step-based trigger at all: only the time since the last checkpoint
    cfg = quick(steps=10, checkpoint_every=0, checkpoint_fraction=0.0, checkpoint_seconds=1e-9)
    with pytest.raises(Killed):
        train_field(dense(), SCENE, cfg, tmp_path, on_log=kill_at(3))
    assert torch.load(tmp_path / CHECKPOINT_NAME, weights_only=False)["step"] == 2


def test_resume_into_another_kind_of_field_is_refused(tmp_path):
    train_field(dense(), SCENE, quick(steps=2), tmp_path)
    with pytest.raises(ValueError, match=r"checkpoint\.pt: holds a dense field, not the tensorf"):
        train_field(dense("tensorf"), SCENE, quick(steps=2), tmp_path)


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_a_torn_training_checkpoint_is_named(tmp_path, damage):
    train_field(dense(), SCENE, quick(steps=2), tmp_path)
    path = tmp_path / CHECKPOINT_NAME
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"not a checkpoint"}[damage])
    with pytest.raises(ValueError, match=r"checkpoint\.pt: (empty|unreadable)") as err:
        train_field(dense(), SCENE, quick(steps=4), tmp_path)
    assert "\n" not in str(err.value)


def _field_run(tmp_path, name="run"):
    run = tmp_path / name
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"data": str(FIXTURE), "background": "white", "downscale": 1}))
    save_checkpoint(run / "field.pt", dense(), train_step=1, occupancy=None)
    return run


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_evaluate_with_a_torn_field_checkpoint_is_one_line(tmp_path, capsys, damage):
    run = _field_run(tmp_path)
    data = (run / "field.pt").read_bytes()
    (run / "field.pt").write_bytes(b"" if damage == "empty" else data[: len(data) // 3])
    assert main(["evaluate", str(run), "--no-progress"]) == 2
    assert str(run / "field.pt") in one_line_error(capsys)


def test_moe_with_a_torn_expert_checkpoint_is_one_line(tmp_path, capsys):
    good, torn = _field_run(tmp_path, "a"), _field_run(tmp_path, "b")
    data = (torn / "field.pt").read_bytes()
    (torn / "field.pt").write_bytes(data[:100])
    assert load_checkpoint(good / "field.pt")[0].family == "dense"
    code = main(["fit", str(FIXTURE), "--moe", f"{good},{torn}", "--out", str(tmp_path / "moe")] + TINY[:4] + TINY[8:])
    assert code == 2 and str(torn / "field.pt") in one_line_error(capsys)


def test_a_run_folder_refuses_another_command_unless_force_new(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", str(FIXTURE), "--expert", "dense", "--out", str(run)] + TINY) == 0
    capsys.readouterr()
    assert main(["fit", str(FIXTURE), "--expert", "tensorf", "--out", str(run)] + TINY[:4] + TINY[8:]) == 2
    line = one_line_error(capsys)
    assert "expert (dense -> tensorf)" in line and "--force-new" in line
    assert json.loads((run / "run.json").read_text())["expert"] == "dense"  # nothing overwritten
    # the same command resumes; --force-new starts the other one over
    assert main(["fit", str(FIXTURE), "--expert", "dense", "--out", str(run)] + TINY) == 0
    assert "resuming from step 4 of 4" in capsys.readouterr().err
    assert main(["fit", str(FIXTURE), "--expert", "tensorf", "--out", str(run), "--force-new"] + TINY[:4] + TINY[8:]) == 0
    results = json.loads((run / "results.json").read_text())
    assert results["config"]["expert"] == "tensorf" and results["field"]["family"] == "tensorf"
    assert results["training"]["start_step"] == 0


def test_config_differences_name_keys_and_ignore_reporting_settings():
    from moenerf.runfolder import config_differences

    old = {"data": "d", "expert": "dense", "expert_kwargs": {"num_voxels": 512}, "train": {"steps": 4, "log_every": 50},
           "eval": {"max_images": 0}}
    same = {**old, "train": {"steps": 4, "log_every": 1}, "eval": {"max_images": 2}, "added_later": 1}
    assert config_differences(old, same) == []
    other = {**old, "expert": "tensorf", "expert_kwargs": {}, "train": {"steps": 8, "log_every": 50}}
    assert config_differences(old, other) == ["expert", "expert_kwargs.num_voxels", "train.steps"]


@pytest.mark.slow  # two CLI processes (torch import each)
def test_kill_9_during_a_400_step_fit_with_default_flags_resumes(tmp_path):
    import os
    import re
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "moenerf", "fit", str(FIXTURE), "--out", str(run), "--steps", "400", "--batch-rays", "32",
           "--set", "num_voxels=512", "--set", "mlp_hidden=8", "--no-progress", "--eval-max-images", "1"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (run / CHECKPOINT_NAME).is_file() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the fit ended before its first checkpoint could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    step = int(re.search(r"resuming from step (\d+) of 400", again.stderr).group(1))
    assert 0 < step < 400
    assert json.loads((run / "results.json").read_text())["training"]["start_step"] == step


def test_the_resumable_state_is_written_without_checksums_and_resumes(tmp_path):
    # torch.load does not check the zip records' CRC-32s: the state skips them (the final field
    # file keeps them, and the setting is restored after each write)
    import zipfile

    from torch.utils.serialization import config

    res = train_field(dense(), SCENE, quick(steps=2), tmp_path)
    with zipfile.ZipFile(tmp_path / CHECKPOINT_NAME) as z:
        assert {i.CRC for i in z.infolist() if i.file_size > 0} == {0}
    assert config.save.compute_crc32 is True
    again = train_field(dense(), SCENE, quick(steps=4), tmp_path)
    assert again.start_step == 2 and again.final_step == 4 and res.final_step == 2
