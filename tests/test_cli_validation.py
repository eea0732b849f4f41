"""Every CLI option and --set / --train-set / --eval-set / --moe-set key is checked before any
folder is made: a bad one is one line on stderr naming the option and what it allows, exit 2,
and no run folder is left behind.  The ranges are the core config dataclasses' own (and the
expert constructors'), so the pipelines and the REST API apply the same checks."""

from __future__ import annotations

from pathlib import Path

import pytest

from moenerf.cli import main

FIXTURE = Path(__file__).parent / "fixtures" / "handmade_blender"
TINY = ["--set", "num_voxels=512", "--set", "mlp_hidden=8", "--no-progress"]


def _fails(argv: list[str], capsys) -> str:
    """Run the CLI; it must exit 2 with one line on stderr, which is returned."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err
    return err


@pytest.mark.parametrize("option, words", [
    (["--steps", "0"], ["--steps", "integer >= 1", "got 0"]),
    (["--steps", "-5"], ["--steps", "integer >= 1", "got -5"]),
    (["--batch-rays", "0"], ["--batch-rays", "integer >= 1"]),
    (["--set", "num_voxels=0"], ["--set num_voxels", "integer >= 8", "got 0"]),
    (["--set", "num_voxels=-1"], ["--set num_voxels", "integer >= 8", "got -1"]),
    (["--set", "nosuch=1"], ["--set nosuch", "unknown", "num_voxels", "mlp_hidden"]),
    (["--train-set", "carve_threshold=2"], ["--train-set carve_threshold", "[0, 1]"]),
    (["--train-set", "lr_decay=0"], ["--train-set lr_decay", "> 0"]),
    (["--train-set", "nosuch=1"], ["--train-set nosuch", "unknown", "batch_rays"]),
    (["--eval-max-images", "-1"], ["--eval-max-images", ">= 0"]),
    (["--eval-set", "split=nope"], ["--eval-set split", "train, val, test"]),
    (["--max-seconds", "-1"], ["--max-seconds", ">= 0"]),
    (["--checkpoint-every", "-1"], ["--checkpoint-every", ">= 0"]),
    (["--downscale", "0"], ["--downscale", ">= 1"]),
    (["--steps", "1.5"], ["--steps", "1.5"]),
    (["--top-k", "1"], ["--top-k", "--moe"]),
    (["--device", "nosuchdevice"], ["--device", "nosuchdevice"]),
])
def test_a_bad_fit_option_is_one_line_naming_it_and_no_folder_is_made(option, words, tmp_path, capsys):
    out = tmp_path / "run"
    err = _fails(["fit", str(FIXTURE), "--out", str(out), *TINY, *option], capsys)
    for w in words:
        assert w in err, err
    assert not out.exists()


def _expert_runs(tmp_path) -> list[str]:
    from moenerf.fields import build_field
    from moenerf.fields.checkpoint import save_checkpoint

    runs = []
    for i, voxels in enumerate((512, 1000)):
        run = tmp_path / f"expert{i}"
        run.mkdir()
        save_checkpoint(run / "field.pt", build_field("dense", aabb=[[-1.5] * 3, [1.5] * 3], num_voxels=voxels,
                                                      mlp_hidden=8, upsample_steps=[]))
        runs.append(str(run))
    return runs


@pytest.mark.parametrize("option, words", [
    (["--top-k", "3"], ["--top-k", "between 1 and the number of experts (2)"]),
    (["--top-k", "0"], ["--top-k", ">= 1"]),
    (["--lambda-aux", "-1"], ["--lambda-aux", ">= 0"]),
    (["--moe-set", "nosuch=1"], ["--moe-set nosuch", "unknown", "lambda_aux"]),
    (["--moe-set", "weights=geometric"], ["--moe-set weights", "paper, authors, uniform"]),
    (["--moe-set", 'gate={"nosuch": 1}'], ["--moe-set gate", "nosuch"]),
    (["--moe-set", 'filter={"init": "middle"}'], ["--moe-set filter", "middle"]),
    (["--set", "num_voxels=512"], ["--set", "--moe-set"]),
])
def test_a_bad_mixture_option_is_one_line_naming_it_and_no_folder_is_made(option, words, tmp_path, capsys):
    out = tmp_path / "moe"
    runs = ",".join(_expert_runs(tmp_path))
    err = _fails(["fit", str(FIXTURE), "--out", str(out), "--no-progress", "--moe", runs, *option], capsys)
    for w in words:
        assert w in err, err
    assert not out.exists()


def test_errors_found_after_the_inputs_are_read_leave_no_empty_out_folder(tmp_path, capsys):
    # these are only found once the dataset / the expert runs are read: still before the folder
    out = tmp_path / "run"
    err = _fails(["fit", str(FIXTURE), "--out", str(out), "--no-progress", "--moe", f"{tmp_path / 'a'},{tmp_path / 'b'}"], capsys)
    assert "--moe" in err and "field.pt" in err
    assert not out.exists()
    err = _fails(["fit", str(tmp_path / "no-dataset"), "--out", str(out), *TINY], capsys)
    assert "no-dataset" in err
    assert not out.exists()


def test_evaluate_checks_its_options_too(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text('{"data": "x", "background": "white", "downscale": 1, "eval": {}}')
    err = _fails(["evaluate", str(run), "--eval-max-images", "-2"], capsys)
    assert "--eval-max-images" in err and ">= 0" in err


def test_simulate_checks_its_options(tmp_path, capsys):
    out = tmp_path / "data"
    err = _fails(["simulate", "diffuse", "--out", str(out), "--resolution", "0"], capsys)
    assert "--resolution" in err and ">= 1" in err
    assert not out.exists()


def test_fit_help_shows_every_option_with_its_default(capsys):
    with pytest.raises(SystemExit) as info:
        main(["fit", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    from moenerf.cli import build_parser

    fit = next(a for a in build_parser()._subparsers._group_actions[0].choices.items() if a[0] == "fit")[1]
    for action in fit._actions:
        if action.help is not None and action.help != "==SUPPRESS==" and action.option_strings:
            assert action.option_strings[-1] in text
    assert "default 2000" in text  # --steps: TrainConfig's default, stated from the core
    assert "integer >= 1" in text


def test_help_set_lists_the_keys_of_a_family_and_of_the_configs(capsys):
    import inspect

    from moenerf.fields import families

    assert main(["fit", "--expert", "dense", "--help-set"]) == 0
    text = capsys.readouterr().out
    params = [n for n in inspect.signature(families()["dense"].__init__).parameters if n not in ("self", "aabb")]
    assert params and all(f"  {n} = " in text for n in params)
    assert "  num_voxels = 512000" in text
    assert "--train-set" in text and "  carve_threshold = 0.02" in text and "--moe-set" in text
