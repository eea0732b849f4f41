"""The scene box found from the data (moenerf.scenebox) and the flat built-in scene it is measured on."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from moenerf.cli import CLIError, _prepare_fit, build_parser
from moenerf.config import ConfigError, TrainConfig
from moenerf.data.blender import load_blender
from moenerf.data.simulate import load_spec, simulate
from moenerf.data.simulate.render import compile_scene
from moenerf.fields import build_field
from torch.testing import assert_close
from moenerf.scenebox import camera_cube, carved_box, scene_box


@pytest.fixture(scope="module")
def tabletop_folder(tmp_path_factory):
    """The flat built-in scene, small, written as a folder *without* a box in its metadata (as a real
    capture is): its data box is then the cameras' cube, and the carving alone has to find the content."""
    root = simulate("tabletop", tmp_path_factory.mktemp("tabletop") / "tabletop", num_train=24, num_val=0,
                    num_test=1, resolution=32, supersample=1)
    for path in root.glob("transforms_*.json"):
        doc = json.loads(path.read_text())
        doc.pop("aabb", None)
        path.write_text(json.dumps(doc))
    return root


@pytest.fixture(scope="module")
def tabletop(tabletop_folder):
    return load_blender(tabletop_folder)


def _content_bounds() -> np.ndarray:
    """The tabletop's objects' exact world bounds (no padding)."""
    bodies = compile_scene(load_spec("tabletop")).bodies
    return np.stack([np.min([b.world_bounds[0] for b in bodies], axis=0), np.max([b.world_bounds[1] for b in bodies], axis=0)])


# a coarse carving grid keeps the tests fast (the default is 64)
FAST = {"box_resolution": 32, "progress": False}


def _volume(box) -> float:
    box = torch.as_tensor(box, dtype=torch.float64)
    return float((box[1] - box[0]).prod())


def test_tabletop_is_flat_and_wide_and_specular_only_where_a_material_says():
    spec = load_spec("tabletop")
    lo, hi = _content_bounds()
    extent = hi - lo
    assert min(extent[0], extent[1]) >= 4 * extent[2]  # several times wider than tall
    effects = {name: set(m.effects) for name, m in spec.materials.items()}
    assert all("transparency" not in e for e in effects.values())  # nothing here needs it
    specular = {name for name, e in effects.items() if "specular" in e}
    assert specular == {"glazed", "enamel", "tin"}  # the rest (wood, paper, fruit) is matte
    assert all("albedo" in e for e in effects.values())


def test_the_carved_box_contains_the_content_and_is_far_tighter_than_the_cube(tabletop):
    assert tabletop.meta["aabb_source"].startswith("cameras")  # no box in the folder: the cube
    box, record = scene_box(tabletop, TrainConfig(**FAST))  # the default: carve
    assert record["mode"] == "carve" and record["source"] == "carved" and "fallback" not in record
    content = _content_bounds()
    # the visual hull contains the objects: every content bound lies inside the box (the 1e-4
    # only absorbs the float32 box)
    assert np.all(box[0].numpy() <= content[0] + 1e-4) and np.all(box[1].numpy() >= content[1] - 1e-4)
    cube = camera_cube(tabletop)
    assert_close(cube, tabletop.aabb, atol=1e-5, rtol=0)  # the folder's box is the cameras' cube
    # the cube holds 15x the content's volume.  The hull of views from 20-80 degrees elevation is
    # loose above a wide table (a point above it projects onto the table from every such view) and
    # padded: measured 0.27 of the cube (4.1x the content) at this 32-voxel carving grid and these
    # 32-pixel views (0.19 and 2.9x at the default 64 voxels on 64-pixel views); deterministic
    assert _volume(box) < 0.3 * _volume(cube)
    assert _volume(box) < 5.0 * _volume(content)
    assert record["volume_fraction_of_data_box"] == pytest.approx(_volume(box) / _volume(cube), rel=1e-4)
    # flat: the box keeps (most of) the content's aspect ratio, 5.3 for the content, 2.9 measured here
    extent = box[1] - box[0]
    assert float(extent[:2].min() / extent[2]) > 2.5


def test_box_modes_and_the_override(tabletop):
    data, rec = scene_box(tabletop, TrainConfig(box="data", progress=False))
    assert rec["source"] == "data" and torch.equal(data, tabletop.aabb.float())
    cube, rec = scene_box(tabletop, TrainConfig(box="cube", progress=False))
    assert rec["source"] == "cameras" and torch.equal(cube, camera_cube(tabletop))
    mine = [[-1.5, -1.0, -0.4], [1.5, 1.0, 0.2]]
    box, rec = scene_box(tabletop, TrainConfig(aabb=mine, progress=False))  # wins over box="carve"
    assert rec["mode"] == "override"
    assert_close(box, torch.tensor(mine), atol=1e-6, rtol=0)  # float32
    box, _ = scene_box(tabletop, TrainConfig(box="cube", progress=False), override=[*mine[0], *mine[1]])
    assert_close(box, torch.tensor(mine), atol=1e-6, rtol=0)
    with pytest.raises(ConfigError, match=r"^aabb: the max corner must exceed the min corner"):
        TrainConfig(aabb=[[0, 0, 0], [1, -1, 1]])
    with pytest.raises(ConfigError, match=r"^aabb: must be \[\[xmin"):
        TrainConfig(aabb=[1, 2, 3])


def test_nothing_to_carve_keeps_the_data_box_and_says_why(tabletop):
    import dataclasses

    opaque = dataclasses.replace(tabletop.split("train"), alphas=torch.ones_like(tabletop.split("train").alphas))
    scene = dataclasses.replace(tabletop, splits={**tabletop.splits, "train": opaque})
    box, rec = scene_box(scene, TrainConfig(**FAST))
    assert torch.equal(box, scene.aabb.float()) and rec["fallback"] == "data"
    assert "no background pixel" in rec["source"]


def _fit_args(folder, *extra):
    return build_parser().parse_args(["fit", str(folder), "--out", "unused", "--no-progress",
                                      "--train-set", f"box_resolution={FAST['box_resolution']}", *extra])


def test_the_cli_builds_the_expert_over_the_found_box_and_takes_set_aabb(tabletop_folder, tabletop):
    _, field, what, *_ = _prepare_fit(_fit_args(tabletop_folder, "--set", "num_voxels=4096"))
    want, _ = scene_box(tabletop, TrainConfig(**FAST))
    assert_close(field.aabb, want, atol=0, rtol=0)  # deterministic: the same carving
    assert what["box"]["mode"] == "carve" and what["box"]["aabb"] == want.tolist()

    mine = "[[-1.5,-1.0,-0.4],[1.5,1.0,0.2]]"
    _, field, what, *_ = _prepare_fit(_fit_args(tabletop_folder, "--set", f"aabb={mine}", "--set", "num_voxels=4096"))
    assert_close(field.aabb, torch.tensor(json.loads(mine)), atol=1e-6, rtol=0)
    assert what["box"]["source"] == "--set aabb"
    _, field, _, *_ = _prepare_fit(_fit_args(tabletop_folder, "--train-set", f"aabb={mine}", "--set", "num_voxels=4096"))
    assert_close(field.aabb, torch.tensor(json.loads(mine)), atol=1e-6, rtol=0)
    _, field, _, *_ = _prepare_fit(_fit_args(tabletop_folder, "--train-set", "box=cube", "--set", "num_voxels=4096"))
    assert torch.equal(field.aabb, camera_cube(tabletop))
    with pytest.raises(CLIError, match=r"^--set aabb: the max corner must exceed"):
        _prepare_fit(_fit_args(tabletop_folder, "--set", "aabb=[[0,0,0],[1,1,0]]"))
    with pytest.raises(CLIError, match=r"^--train-set box: must be one of carve, data, cube"):
        _prepare_fit(_fit_args(tabletop_folder, "--train-set", "box=sphere"))


CUBE = [[-1.44, -1.44, -1.44], [1.44, 1.44, 1.44]]
FLAT = [[-1.35, -0.95, -0.33], [1.35, 0.95, 0.11]]  # the tabletop's box: 2.7 x 1.9 x 0.44


def test_aspect_ratio_allocation_keeps_the_voxel_budget_and_the_dense_parameter_count():
    for family, kwargs in (("dense", {"num_voxels": 48**3, "upsample_steps": []}), ("tensorf", {"num_voxels": 48**3})):
        cube, flat = build_field(family, aabb=CUBE, **kwargs), build_field(family, aabb=FLAT, **kwargs)
        shape = flat.resolution()["final_voxel_grid"]
        # voxels in the box's aspect ratio (cubic voxels: each axis' count follows its extent) ...
        extent = np.array(FLAT[1]) - np.array(FLAT[0])
        per_unit = torch.tensor(shape / extent, dtype=torch.float64)
        # (rounding each axis to whole voxels: the thinnest, 8 voxels, by up to half a voxel, 6.25%)
        assert_close(per_unit, per_unit.mean().expand(3), rtol=0.0625, atol=0)
        # ... at the same budget: each axis is rounded to whole voxels, the thinnest (8 voxels here)
        # by up to half a voxel, so the product stays within 1 / 16 = 6.25% of num_voxels
        assert abs(math.prod(shape) / kwargs["num_voxels"] - 1) < 0.0625
        assert abs(math.prod(cube.resolution()["final_voxel_grid"]) / kwargs["num_voxels"] - 1) < 0.0625
        if family == "dense":
            # the dense grids' parameters are proportional to the voxel count (the colour MLP is the same)
            assert abs(flat.num_parameters() / cube.num_parameters() - 1) < 0.0625
    # the hash family's budget is its table size: the same cap per level, never more entries
    cube, flat = build_field("hash", aabb=CUBE), build_field("hash", aabb=FLAT)
    assert flat.resolution()["log2_table_size"] == cube.resolution()["log2_table_size"]
    assert flat.num_parameters() <= cube.num_parameters()


def test_a_mixture_s_experts_and_gate_share_one_box(tabletop):
    from moenerf.moe import build_moe

    box, _ = scene_box(tabletop, TrainConfig(**FAST))
    experts = [build_field("dense", aabb=scene_box(tabletop, TrainConfig(**FAST))[0].tolist(),
                           num_voxels=n**3, upsample_steps=[]) for n in (8, 12)]
    moe = build_moe(experts, {"top_k": 1})
    for e in moe.experts:
        assert torch.equal(e.aabb, moe.aabb)
    assert torch.equal(moe.aabb, box)
    # the gate reads positions normalised over that box: its corners map to -1 and 1
    assert_close(moe.normalize(box), torch.tensor([[-1.0] * 3, [1.0] * 3]), atol=1e-6, rtol=0)
    other = build_field("dense", aabb=CUBE, num_voxels=16**3, upsample_steps=[])
    with pytest.raises(ValueError, match="the experts' scene boxes differ"):
        build_moe([*experts, other], {"top_k": 1})


def test_the_carved_box_is_found_once_per_scene_and_settings(tabletop, monkeypatch):
    import moenerf.scenebox as sb
    from moenerf.occupancy import ObjectCache

    calls = []
    monkeypatch.setattr(sb, "_BOXES", ObjectCache())
    monkeypatch.setattr(sb, "carved_box", lambda *a, **k: calls.append(1) or carved_box(*a, **k))
    box, record = scene_box(tabletop, TrainConfig(**FAST))
    box[:] = 0.0  # the caller's copy
    again, record_again = scene_box(tabletop, TrainConfig(**FAST))
    assert len(calls) == 1 and record_again == record
    assert torch.equal(again, carved_box(tabletop, tabletop.aabb.float(), 32, 0.02, TrainConfig().box_padding)[0])
    scene_box(tabletop, TrainConfig(**{**FAST, "box_padding": 0.1}))  # other settings: found anew
    assert len(calls) == 2
