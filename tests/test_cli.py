"""The package CLI end to end on tiny data: simulate -> fit -> evaluate, a hand-written
Blender folder, and one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from moenerf.cli import main

FIXTURE = Path(__file__).parent / "fixtures" / "handmade_blender"
TINY_FIT = ["--steps", "20", "--batch-rays", "128", "--set", "num_voxels=4096", "--set", "mlp_hidden=16",
            "--no-progress", "--checkpoint-every", "10"]


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "diffuse"
    assert main(["simulate", "diffuse", "--out", str(out), "--num-train", "6", "--num-val", "1",
                 "--num-test", "2", "--resolution", "32", "--supersample", "1"]) == 0
    return out


@pytest.mark.slow
def test_simulate_fit_evaluate(tiny_scene, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", str(tiny_scene), "--expert", "dense", "--out", str(run)] + TINY_FIT) == 0
    results = json.loads((run / "results.json").read_text())
    assert results["scene"]["num_images"] == 2 and len(results["per_image"]) == 2
    m = results["metrics"]
    assert 5 < m["psnr"]["mean"] < 60 and 0 < m["ssim"]["mean"] <= 1
    assert m["gflops_per_image"] > 0 and 0 < m["nonzero_parameters"] <= m["total_parameters"]
    assert m["lpips"]["mean"] is None or m["lpips"]["mean"] >= 0
    assert (m["lpips"]["mean"] is None) == (m["lpips_unavailable_reason"] is not None)
    assert results["protocol"]["flops"]["name"] and results["protocol"]["image_metrics"]
    assert results["training"]["steps_run"] == 20 and results["config"]["expert"] == "dense"
    assert sorted(p.name for p in (run / "renders").glob("*.png")) == ["r_0.png", "r_1.png"]
    table = capsys.readouterr().out
    assert "PSNR" in table and "GFLOPs/img" in table

    # re-evaluation of the saved checkpoint gives the same numbers
    assert main(["evaluate", str(run), "--no-progress"]) == 0
    again = json.loads((run / "results.json").read_text())
    assert again["metrics"]["psnr"]["mean"] == pytest.approx(m["psnr"]["mean"], abs=1e-6)
    assert again["training"]["steps_run"] == 20

    # the same command again resumes (nothing left to train) instead of starting over
    assert main(["fit", str(tiny_scene), "--expert", "dense", "--out", str(run)] + TINY_FIT) == 0
    assert json.loads((run / "results.json").read_text())["training"]["steps_run"] == 0


@pytest.mark.slow
def test_fit_on_a_hand_written_blender_folder(tmp_path):
    run = tmp_path / "run"
    args = ["fit", str(FIXTURE), "--out", str(run), "--steps", "5", "--batch-rays", "32",
            "--set", "num_voxels=512", "--set", "mlp_hidden=8", "--no-progress"]
    assert main(args) == 0
    results = json.loads((run / "results.json").read_text())
    assert results["scene"]["num_images"] == 2 and results["scene"]["height"] == 8


def test_bad_dataset_is_one_line_error(tmp_path, capsys):
    assert main(["fit", str(tmp_path), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("moenerf: error:") and "transforms_train.json" in err and "\n" not in err


def test_unknown_expert_and_bad_set(tmp_path, capsys):
    assert main(["fit", str(FIXTURE), "--expert", "nope", "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "unknown expert family 'nope'" in capsys.readouterr().err
    assert main(["fit", str(FIXTURE), "--set", "num_voxels", "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "--set expects key=value" in capsys.readouterr().err


def test_evaluate_needs_a_run_folder(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_module_entry_point_runs():
    out = subprocess.run([sys.executable, "-m", "moenerf", "--help"], capture_output=True, text=True, check=True)
    assert "simulate" in out.stdout and "fit" in out.stdout and "evaluate" in out.stdout


@pytest.mark.slow
def test_fit_a_mixture_of_pretrained_experts(tiny_scene, tmp_path):
    runs = []
    for i, voxels in enumerate((2048, 4096)):
        run = tmp_path / f"e{i}"
        args = ["fit", str(tiny_scene), "--out", str(run), "--steps", "10", "--batch-rays", "64",
                "--set", f"num_voxels={voxels}", "--set", "mlp_hidden=8", "--set", "upsample_steps=[]", "--no-progress"]
        assert main(args) == 0
        runs.append(str(run))
    moe_run = tmp_path / "moe"
    args = ["fit", str(tiny_scene), "--moe", ",".join(runs), "--top-k", "1", "--out", str(moe_run),
            "--steps", "5", "--batch-rays", "64", "--no-progress",
            "--moe-set", 'gate={"resolution": 8}']
    assert main(args) == 0
    results = json.loads((moe_run / "results.json").read_text())
    assert results["field"]["family"] == "moe"
    assert results["config"]["moe"]["top_k"] == 1 and results["config"]["experts"] == runs
    assert results["moe"]["pruning"]["verified"] is True
    assert results["metrics"]["nonzero_parameters_reachable"] <= results["metrics"]["nonzero_parameters"]
    assert results["moe"]["routing"]
    # re-evaluation rebuilds the whole mixture from its own checkpoint
    assert main(["evaluate", str(moe_run), "--no-progress"]) == 0
