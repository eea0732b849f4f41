"""One pixel format per dataset: an RGB or 16-bit gray frame among RGBA ones is refused, naming
the frame, unless ``mixed_images="allow"``; an RGB-only dataset loads as opaque and says so."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from moenerf.cli import main
from moenerf.data.blender import load_blender
from moenerf.data.images import read_image, write_image

FIXTURE = Path(__file__).parent / "fixtures" / "handmade_blender"


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "scene"
    shutil.copytree(FIXTURE, root)
    return root


def test_the_fixture_is_rgba_8_bit():
    assert read_image(FIXTURE / "train" / "r_0.png").shape[2] == 4
    assert load_blender(FIXTURE).meta["images"]["formats"] == {"RGBA uint8": 6}


def test_one_rgb_frame_among_rgba_is_refused_naming_it(dataset):
    write_image(dataset / "train" / "r_1.png", np.full((8, 8, 3), 0.25))
    with pytest.raises(ValueError, match=r"transforms_train.json: frame 1 \(./train/r_1\): image is RGB uint8 but .*frame 0 .* is RGBA uint8"):
        load_blender(dataset)


def test_one_16_bit_gray_frame_is_refused_naming_it(dataset):
    write_image(dataset / "test" / "r_1.png", np.full((8, 8), 0.5), bits=16)
    with pytest.raises(ValueError, match=r"transforms_test.json: frame 1 .*gray uint16"):
        load_blender(dataset)


def test_a_16_bit_rgba_frame_among_8_bit_ones_is_refused(dataset):
    write_image(dataset / "val" / "r_0.png", np.ones((8, 8, 4)), bits=16)
    with pytest.raises(ValueError, match=r"frame 0 \(./val/r_0\): image is RGBA uint16"):
        load_blender(dataset)


def test_allow_reads_each_image_by_its_own_channels_and_says_so(dataset):
    write_image(dataset / "train" / "r_1.png", np.full((8, 8, 3), 0.25))
    scene = load_blender(dataset, mixed_images="allow")
    assert torch.all(scene.split("train").alphas[1] == 1.0)
    assert scene.meta["images"]["alpha"].startswith("mixed") and scene.meta["images"]["formats"]["RGB uint8"] == 1


def test_an_rgb_only_dataset_is_opaque_and_results_say_so(dataset, tmp_path, capsys):
    for png in dataset.glob("*/*.png"):
        write_image(png, read_image(png)[..., :3])
    scene = load_blender(dataset)
    assert all(bool(torch.all(s.alphas == 1.0)) for s in scene.splits.values() if s.num_images)
    run = tmp_path / "run"
    assert main(["fit", str(dataset), "--out", str(run), "--steps", "2", "--batch-rays", "16", "--set", "num_voxels=512",
                 "--set", "mlp_hidden=8", "--no-progress"]) == 0
    stated = json.loads((run / "results.json").read_text())["scene"]
    assert stated["images"]["alpha"].startswith("none: every image is opaque") and stated["background"] == [1.0, 1.0, 1.0]


def test_cli_names_the_frame_in_one_line(dataset, tmp_path, capsys):
    write_image(dataset / "train" / "r_2.png", np.full((8, 8, 3), 0.25))
    assert main(["fit", str(dataset), "--out", str(tmp_path / "run"), "--steps", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frame 2 (./train/r_2)" in err[0]
