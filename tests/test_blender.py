"""The Blender-format loader and writer, on a hand-written fixture and broken copies of it."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from moenerf.cameras import rays_from_poses
from moenerf.data.blender import load_blender
from moenerf.data.blender_writer import write_blender
from moenerf.data.errors import DatasetError
from moenerf.data.poses import aabb_from_cameras
from moenerf.data.images import read_image, write_image
from moenerf.data.simulate.cameras import look_at

FIXTURE = Path(__file__).parent / "fixtures" / "handmade_blender"
ANGLE = 0.6911112070083618


@pytest.fixture
def dataset(tmp_path):
    """A writable copy of the hand-made fixture."""
    root = tmp_path / "scene"
    shutil.copytree(FIXTURE, root)
    return root


def _edit_json(root, split, edit):
    path = root / f"transforms_{split}.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


# ----------------------------------------------------------------------------- loading


def test_fixture_loads_with_the_declared_layout():
    scene = load_blender(FIXTURE)
    assert list(scene.splits) == ["train", "val", "test"]
    assert [scene.split(s).num_images for s in ("train", "val", "test")] == [3, 1, 2]
    train = scene.split("train")
    assert train.images.shape == (3, 8, 8, 3) and train.alphas.shape == (3, 8, 8)
    assert train.images.dtype == torch.float32
    assert train.focal == pytest.approx(0.5 * 8 / math.tan(0.5 * ANGLE), rel=1e-6)
    assert train.names == ["./train/r_0", "./train/r_1", "./train/r_2"]
    meta = json.loads((FIXTURE / "transforms_train.json").read_text())
    assert np.allclose(train.c2w.numpy(), [f["transform_matrix"] for f in meta["frames"]], atol=1e-7)
    assert (scene.near, scene.far) == (2.0, 6.0)  # Blender convention when the JSON has none


def test_straight_alpha_composited_on_white_and_black():
    white = load_blender(FIXTURE, background="white")
    black = load_blender(FIXTURE, background="black")
    assert white.background == (1.0, 1.0, 1.0) and black.background == (0.0, 0.0, 0.0)
    rgba = read_image(FIXTURE / "train" / "r_1.png")
    alpha = rgba[..., 3:]
    assert np.allclose(black.split("train").images[1].numpy(), rgba[..., :3] * alpha, atol=1e-6)
    assert np.allclose(white.split("train").images[1].numpy(), rgba[..., :3] * alpha + (1 - alpha), atol=1e-6)
    # white - black = 1 - alpha in every channel; the colour kept at alpha 0 does not leak
    diff = white.split("train").images - black.split("train").images
    assert torch.allclose(diff, (1 - white.split("train").alphas)[..., None].expand_as(diff), atol=1e-6)
    assert torch.equal(white.split("train").alphas, black.split("train").alphas)  # alpha is read, not composited
    assert 0.4 < float(white.split("train").alphas.unique()[1]) < 0.6  # the half-transparent ring


def test_downscale_area_averages_premultiplied_colour():
    full = load_blender(FIXTURE, background="white")
    half = load_blender(FIXTURE, background="white", downscale=2)
    assert half.split("test").images.shape == (2, 4, 4, 3)
    assert half.split("test").focal == pytest.approx(full.split("test").focal / 2)
    # compositing is linear in premultiplied colour: averaging blocks of the composite is the same
    blocks = full.split("test").images.reshape(2, 4, 2, 4, 2, 3).mean(dim=(2, 4))
    assert torch.allclose(half.split("test").images, blocks, atol=1e-6)
    alpha_blocks = full.split("test").alphas.reshape(2, 4, 2, 4, 2).mean(dim=(2, 4))
    assert torch.allclose(half.split("test").alphas, alpha_blocks, atol=1e-6)
    # and it differs from the naive average of straight colour where alpha varies in a block
    rgba = read_image(FIXTURE / "test" / "r_0.png").reshape(4, 2, 4, 2, 4)
    naive = rgba.mean(axis=(1, 3))
    naive_rgb = naive[..., :3] * naive[..., 3:] + (1 - naive[..., 3:])
    assert np.abs(naive_rgb - half.split("test").images[0].numpy()).max() > 0.01


def test_downscale_must_divide_the_size():
    with pytest.raises(DatasetError, match="not divisible by downscale 3"):
        load_blender(FIXTURE, downscale=3)


def test_derived_box_comes_from_the_cameras():
    scene = load_blender(FIXTURE)
    assert scene.meta["aabb_source"].startswith("cameras")
    lo, hi = scene.aabb
    assert torch.all(lo <= -1.0) and torch.all(hi >= 1.0)
    assert torch.all(lo > -2.0) and torch.all(hi < 2.0)


def test_box_from_metadata_wins(dataset):
    box = [[-0.5, -0.25, -1.0], [0.5, 0.75, 0.25]]
    _edit_json(dataset, "train", lambda m: m.update(aabb=box, near=1.5, far=7.0))
    scene = load_blender(dataset)
    assert scene.meta["aabb_source"] == "metadata"
    assert torch.allclose(scene.aabb, torch.tensor(box))
    assert (scene.near, scene.far) == (1.5, 7.0)
    assert (load_blender(dataset, near=0.5, far=9.0).near, load_blender(dataset, near=0.5, far=9.0).far) == (0.5, 9.0)


def test_bad_box_metadata_is_an_error(dataset):
    _edit_json(dataset, "train", lambda m: m.update(aabb=[[0, 0, 0], [1, -1, 1]]))
    with pytest.raises(DatasetError, match="transforms_train.json.*aabb"):
        load_blender(dataset)


def test_standard_layout_box_contains_the_object_and_is_not_huge():
    # cameras on a sphere of radius 4 looking at the origin, NeRF-synthetic field of view
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(60, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) + 0.1
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c2w = look_at(4.03 * dirs, [0.0, 0.0, 0.0])
    lo, hi = aabb_from_cameras(c2w, ANGLE, 800, 800)
    assert np.all(lo <= -1.0) and np.all(hi >= 1.0)
    assert np.all(hi - lo < 3.5)
    # the look-at point is found when it is not the origin
    lo, hi = aabb_from_cameras(look_at(np.array([0.5, -0.2, 1.0]) + 4.0 * dirs, [0.5, -0.2, 1.0]), ANGLE, 100, 100)
    assert np.allclose(0.5 * (lo + hi), [0.5, -0.2, 1.0], atol=1e-9)


def test_rays_through_the_loaded_cameras_hit_the_image_centre_axis():
    scene = load_blender(FIXTURE)
    split = scene.split("train")
    origins, dirs = rays_from_poses(split.c2w, split.height, split.width, split.focal)
    # the 4 central pixel rays of an 8x8 image straddle the optical axis, which points at the origin
    centre = dirs.reshape(3, 8, 8, 3)[:, 3:5, 3:5].mean(dim=(1, 2))
    centre = centre / centre.norm(dim=-1, keepdim=True)
    to_origin = -origins[:, 0] / origins[:, 0].norm(dim=-1, keepdim=True)
    assert torch.allclose(centre, to_origin, atol=1e-6)


# ----------------------------------------------------------------------------- splits


def test_missing_val_gives_an_empty_split(dataset):
    (dataset / "transforms_val.json").unlink()
    scene = load_blender(dataset)
    val = scene.split("val")
    assert val.num_images == 0 and val.images.shape == (0, 8, 8, 3) and val.names == []
    assert scene.meta["missing_splits"] == ["val"]


@pytest.mark.parametrize("split", ["train", "test"])
def test_missing_required_split_is_an_error(dataset, split):
    (dataset / f"transforms_{split}.json").unlink()
    with pytest.raises(DatasetError, match=f"transforms_{split}.json: missing split file"):
        load_blender(dataset)


def test_only_requested_splits_load(dataset):
    (dataset / "transforms_test.json").unlink()
    scene = load_blender(dataset, splits=("train",))
    assert list(scene.splits) == ["train"]


def test_missing_folder():
    with pytest.raises(DatasetError, match="does not exist"):
        load_blender(FIXTURE.parent / "no_such_scene")


# ----------------------------------------------------------------------------- bad data


def _break_pose(value):
    def edit(meta):
        meta["frames"][1]["transform_matrix"] = value

    return edit


_ROT = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, -4.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
_SCALED = [[2.0 * v for v in row[:3]] + [row[3]] for row in _ROT[:3]] + [_ROT[3]]
_MIRRORED = [[-1.0, 0.0, 0.0, 0.0]] + _ROT[1:]
_SHEARED = [[1.0, 0.01, 0.0, 0.0]] + _ROT[1:]
_BAD_ROW = _ROT[:3] + [[0.0, 0.0, 1.0, 1.0]]


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (_break_pose([[float("nan")] * 4] * 4), "non-finite"),
        (_break_pose(_ROT[:2] + [[0.0, 1.0, float("inf"), 0.0], _ROT[3]]), "non-finite"),
        (_break_pose(_SCALED), "not orthonormal"),
        (_break_pose(_SHEARED), "not orthonormal"),
        (_break_pose(_MIRRORED), "determinant"),
        (_break_pose(_BAD_ROW), "last row"),
        (_break_pose(_ROT[:3]), "must be 4x4"),
        (_break_pose("identity"), "4x4"),
        (lambda m: m["frames"][1].pop("transform_matrix"), "missing key 'transform_matrix'"),
        (lambda m: m["frames"][1].pop("file_path"), "missing key 'file_path'"),
    ],
)
def test_bad_frame_names_file_and_frame(dataset, edit, pattern):
    _edit_json(dataset, "train", edit)
    with pytest.raises(DatasetError) as info:
        load_blender(dataset)
    message = str(info.value)
    assert "\n" not in message
    assert "transforms_train.json: frame 1" in message
    assert pattern in message


@pytest.mark.parametrize("key", ["camera_angle_x", "frames"])
def test_missing_top_level_key(dataset, key):
    _edit_json(dataset, "test", lambda m: m.pop(key))
    with pytest.raises(DatasetError, match=f"transforms_test.json: missing key '{key}'"):
        load_blender(dataset)


def test_invalid_json(dataset):
    (dataset / "transforms_val.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="transforms_val.json: invalid JSON"):
        load_blender(dataset)


def test_missing_image(dataset):
    (dataset / "test" / "r_1.png").unlink()
    with pytest.raises(DatasetError, match=r"transforms_test.json: frame 1 \(./test/r_1\): missing image .*r_1.png"):
        load_blender(dataset)


def test_unreadable_png(dataset):
    (dataset / "train" / "r_2.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DatasetError) as info:
        load_blender(dataset)
    message = str(info.value)
    assert "transforms_train.json: frame 2 (./train/r_2): unreadable image" in message
    assert "r_2.png" in message and "\n" not in message


def test_size_mismatch(dataset):
    write_image(dataset / "train" / "r_1.png", np.ones((6, 8, 4)))
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 1 \(./train/r_1\): image size 8x6 differs"):
        load_blender(dataset)


def test_rgb_and_grey_images_count_as_opaque(dataset):
    write_image(dataset / "val" / "r_0.png", np.full((8, 8, 3), 0.25))
    scene = load_blender(dataset, background="black", mixed_images="allow")  # one RGB among RGBA: by option only
    assert torch.all(scene.split("val").alphas == 1.0)
    assert torch.allclose(scene.split("val").images, torch.tensor(64 / 255.0))


# ----------------------------------------------------------------------------- writer


def test_write_then_load_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    images = rng.random((4, 6, 10, 4)).astype(np.float32)
    images[0, :2, :, 3] = 0.0
    dirs = np.array([[1.0, 0.0, 0.3], [0.0, 1.0, 0.5], [-1.0, 0.2, 0.2], [0.3, -1.0, 0.8]])
    c2w = look_at(4.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True), [0.0, 0.0, 0.0])
    box = [[-1.0, -1.0, -0.5], [1.0, 1.0, 0.5]]
    write_blender(tmp_path, {"train": {"images_rgba": images[:3], "c2w": c2w[:3]},
                             "test": {"images_rgba": images[3:], "c2w": c2w[3:], "names": ["view_a"]},
                             "val": {"images_rgba": images[:0], "c2w": c2w[:0]}},
                  camera_angle_x=0.8, aabb=box, near=1.0, far=5.0, extra_meta={"note": "x"})
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    assert meta["frames"][1]["file_path"] == "./train/r_1" and meta["note"] == "x"
    assert (tmp_path / "test" / "view_a.png").is_file()
    assert not (tmp_path / "transforms_val.json").exists()
    scene = load_blender(tmp_path, background="black")
    assert scene.split("val").num_images == 0
    assert torch.allclose(scene.aabb, torch.tensor(box)) and (scene.near, scene.far) == (1.0, 5.0)
    train = scene.split("train")
    assert train.focal == pytest.approx(0.5 * 10 / math.tan(0.4))
    assert np.allclose(train.c2w.numpy(), c2w[:3], atol=1e-6)
    expected = images[:3, ..., :3] * images[:3, ..., 3:]
    assert np.abs(train.images.numpy() - expected).max() <= 1.5 / 255
    assert np.abs(train.alphas.numpy() - images[:3, ..., 3]).max() <= 0.5 / 255 + 1e-6


def test_writer_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match="images_rgba"):
        write_blender(tmp_path, {"train": {"images_rgba": np.zeros((1, 4, 4, 3)), "c2w": np.eye(4)[None]}}, 0.7)
    with pytest.raises(ValueError, match="c2w"):
        write_blender(tmp_path, {"train": {"images_rgba": np.zeros((2, 4, 4, 4)), "c2w": np.eye(4)[None]}}, 0.7)
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])[None]
    with pytest.raises(DatasetError, match="not orthonormal"):
        write_blender(tmp_path, {"train": {"images_rgba": np.zeros((1, 4, 4, 4)), "c2w": scaled}}, 0.7)
