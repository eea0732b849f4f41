"""The NeRF Blender (NeRF-synthetic) dataset format: the reader.

Poses are checked by :mod:`moenerf.data.poses`, pixels composited by
:mod:`moenerf.data.compositing`, and the writer is :mod:`moenerf.data.blender_writer`.

Layout of a scene folder::

    transforms_train.json  transforms_val.json  transforms_test.json
    train/r_0.png ...      val/...               test/...

Each JSON holds ``camera_angle_x`` (horizontal field of view, radians) and
``frames``: a list of ``{"file_path": "./train/r_0", "transform_matrix": 4x4}``
where ``file_path`` has no extension (``.png`` is appended) and the matrix is
camera-to-world in OpenGL axes.  Optional keys this project writes and reads:
``near``, ``far`` (ray-depth bounds) and ``aabb`` (``[[xmin,ymin,zmin],[xmax,ymax,zmax]]``).

Choices made here (documented because datasets in the wild differ):

- Splits: ``train`` and ``test`` are required when asked for; ``val`` is
  optional -- when its file is missing the scene gets an *empty* val split
  (zero frames, the train split's size and focal) and ``meta["missing_splits"]``
  says so.
- near/far: an explicit argument wins, then the JSON's ``near``/``far``, then
  the Blender convention 2.0 / 6.0.
- Scene box: the JSON's ``aabb`` when present, else :func:`aabb_from_cameras`.
- Alpha is straight (see :mod:`moenerf.data.compositing`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from moenerf.data.blender_writer import write_blender  # noqa: F401  (the format's other half, re-exported)
from moenerf.data.compositing import BACKGROUNDS, check_background, check_downscale, read_view
from moenerf.data.errors import DatasetError  # noqa: F401  (re-exported: callers catch it from here)
from moenerf.data.errors import fail as _fail
from moenerf.data.image_formats import check_image_formats
from moenerf.data.poses import aabb_from_cameras, check_pose
from moenerf.data.scene import Scene, Split

DEFAULT_NEAR, DEFAULT_FAR = 2.0, 6.0
REQUIRED_SPLITS = ("train", "test")
_IMAGE_SUFFIXES = (".png", ".exr")


def _frame_image_path(root: Path, file_path: str) -> Path:
    path = root / file_path
    if path.suffix.lower() in _IMAGE_SUFFIXES:
        return path
    return path.with_name(path.name + ".png")


# ----------------------------------------------------------------------------- loader


def _read_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise _fail(f"{path}: invalid JSON: {e}") from None
    except OSError as e:
        raise _fail(f"{path}: cannot read: {e.strerror}") from None
    if not isinstance(meta, dict):
        raise _fail(f"{path}: expected a JSON object at the top level")
    return meta


def _number(meta: dict, key: str, path: Path) -> float:
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(f"{path}: {key!r} must be a finite number, got {value!r}")
    return float(value)


def _load_split(root: Path, split: str, json_path: Path, downscale: int, background) -> tuple[dict, dict]:
    meta = _read_json(json_path)
    for key in ("camera_angle_x", "frames"):
        if key not in meta:
            raise _fail(f"{json_path}: missing key {key!r}")
    angle = _number(meta, "camera_angle_x", json_path)
    if not 0.0 < angle < math.pi:
        raise _fail(f"{json_path}: 'camera_angle_x' must be in (0, pi) radians, got {angle}")
    frames = meta["frames"]
    if not isinstance(frames, list):
        raise _fail(f"{json_path}: 'frames' must be a list")
    images, alphas, poses, names = [], [], [], []
    size = None
    for index, frame in enumerate(frames):
        where = f"{json_path}: frame {index}"
        if not isinstance(frame, dict):
            raise _fail(f"{where}: expected an object with 'file_path' and 'transform_matrix'")
        for key in ("file_path", "transform_matrix"):
            if key not in frame:
                raise _fail(f"{where}: missing key {key!r}")
        file_path = frame["file_path"]
        if not isinstance(file_path, str) or not file_path:
            raise _fail(f"{where}: 'file_path' must be a non-empty string")
        where = f"{json_path}: frame {index} ({file_path})"
        pose = check_pose(frame["transform_matrix"], where)
        image_path = _frame_image_path(root, file_path)
        if not image_path.is_file():
            raise _fail(f"{where}: missing image {image_path}")
        rgb, alpha, size = read_view(image_path, where, background, downscale, size)
        images.append(rgb)
        alphas.append(alpha)
        poses.append(pose)
        names.append(file_path)
    extra = {k: v for k, v in meta.items() if k != "frames"}
    loaded = {"images": images, "alphas": alphas, "poses": poses, "names": names, "angle": angle, "size": size}
    return loaded, extra


def _make_split(loaded: dict, downscale: int) -> Split:
    height, width = loaded["size"][0] // downscale, loaded["size"][1] // downscale
    focal = 0.5 * width / math.tan(0.5 * loaded["angle"])
    return Split(
        images=torch.from_numpy(np.stack(loaded["images"])),
        alphas=torch.from_numpy(np.stack(loaded["alphas"])),
        c2w=torch.from_numpy(np.stack(loaded["poses"]).astype(np.float32)),
        focal=float(focal),
        names=list(loaded["names"]),
    )


def _empty_split(like: Split) -> Split:
    return Split(
        images=like.images.new_zeros((0, like.height, like.width, 3)),
        alphas=like.alphas.new_zeros((0, like.height, like.width)),
        c2w=like.c2w.new_zeros((0, 4, 4)),
        focal=like.focal,
        names=[],
    )


def _metadata_bounds(extras: dict[str, dict], order: Sequence[str]) -> tuple[dict, dict]:
    """near/far/aabb from the first split JSON that has them (train first)."""
    found, source = {}, {}
    for split in order:
        if split not in extras:
            continue
        for key in ("near", "far", "aabb"):
            if key in extras[split] and key not in found:
                found[key], source[key] = extras[split][key], split
    return found, source


def load_blender(
    root: str | Path,
    background: str = "white",
    downscale: int = 1,
    splits: Sequence[str] = ("train", "val", "test"),
    near: float | None = None,
    far: float | None = None,
    mixed_images: str = "refuse",
) -> Scene:
    """Load a Blender-format folder into a :class:`Scene` (images composited on ``background``).

    ``train`` and ``test`` are required when listed in ``splits``; a missing
    ``val`` file gives an empty val split.  See the module docstring for
    near/far and the scene box.
    """
    root = Path(root)
    check_background(background)
    check_downscale(downscale)
    if isinstance(splits, str):
        splits = (splits,)
    if not root.is_dir():
        raise _fail(f"{root}: dataset folder does not exist")
    bg = BACKGROUNDS[background]
    loaded, extras, missing = {}, {}, []
    for split in splits:
        json_path = root / f"transforms_{split}.json"
        if not json_path.is_file():
            if split in REQUIRED_SPLITS:
                raise _fail(f"{json_path}: missing split file (train and test are required)")
            missing.append(split)
            continue
        loaded[split], extras[split] = _load_split(root, split, json_path, downscale, bg)
        if not loaded[split]["names"]:
            if split in REQUIRED_SPLITS:
                raise _fail(f"{json_path}: 'frames' is empty")
            del loaded[split]
            missing.append(split)
    if not loaded:
        raise _fail(f"{root}: none of the splits {list(splits)} has any frames")

    result = {name: _make_split(data, downscale) for name, data in loaded.items()}
    reference = result.get("train") or next(iter(result.values()))
    for split in missing:
        result[split] = _empty_split(reference)
    ordered = {s: result[s] for s in splits if s in result}

    order = ["train", "val", "test"] + [s for s in splits if s not in ("train", "val", "test")]
    bounds, bounds_from = _metadata_bounds(extras, order)

    def meta_path(key: str) -> Path:
        return root / f"transforms_{bounds_from[key]}.json"

    scene_near = _bound("near", near, bounds, meta_path, DEFAULT_NEAR)
    scene_far = _bound("far", far, bounds, meta_path, DEFAULT_FAR)
    if not 0.0 <= scene_near < scene_far:
        raise _fail(f"{root}: need 0 <= near < far, got near={scene_near}, far={scene_far}")

    if "aabb" in bounds:
        aabb = _parse_aabb(bounds["aabb"], meta_path("aabb"))
        aabb_source = "metadata"
    else:
        ref_name = "train" if "train" in loaded else next(iter(loaded))
        ref = loaded[ref_name]
        aabb = aabb_from_cameras(np.stack(ref["poses"]), ref["angle"], ref["size"][1], ref["size"][0],
                                 fallback_depth=0.5 * (DEFAULT_NEAR + DEFAULT_FAR))
        aabb_source = f"cameras ({ref_name})"

    meta = {
        "source": "blender",
        "root": str(root),
        "downscale": downscale,
        "aabb_source": aabb_source,
        "missing_splits": missing,
        "json": {name: extra for name, extra in extras.items()},
        "images": check_image_formats(((f"{root / f'transforms_{sp}.json'}: frame {i} ({n})", _frame_image_path(root, n))
                                       for sp, d in loaded.items() for i, n in enumerate(d["names"])), mixed_images),
    }
    return Scene(
        name=root.resolve().name,
        splits=ordered,
        aabb=torch.tensor(aabb, dtype=torch.float32),
        near=float(scene_near),
        far=float(scene_far),
        background=bg,
        meta=meta,
    )


def _bound(key: str, given, found: dict, meta_path, default: float) -> float:
    if given is not None:
        return float(given)
    if key in found:
        value = found[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise _fail(f"{meta_path(key)}: {key!r} must be a finite number, got {value!r}")
        return float(value)
    return default


def _parse_aabb(value, path: Path) -> np.ndarray:
    try:
        box = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        box = None
    if box is None or box.shape != (2, 3) or not np.all(np.isfinite(box)):
        raise _fail(f"{path}: 'aabb' must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] of finite numbers")
    if not np.all(box[1] > box[0]):
        raise _fail(f"{path}: 'aabb' max corner must exceed the min corner, got {box.tolist()}")
    return box
