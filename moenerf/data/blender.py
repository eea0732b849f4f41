"""The NeRF Blender (NeRF-synthetic) dataset format: loader and writer.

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
- Alpha is straight: ``rgb * a + background * (1 - a)``.  Downscaling averages
  ``k x k`` blocks of premultiplied colour and of alpha, then composites, which
  equals compositing at full resolution and then averaging.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from moenerf.data.image_formats import check_image_formats
from moenerf.data.images import ImageReadError, read_image, write_image
from moenerf.data.scene import Scene, Split
from moenerf.text import one_line

DEFAULT_NEAR, DEFAULT_FAR = 2.0, 6.0
REQUIRED_SPLITS = ("train", "test")
BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}
_IMAGE_SUFFIXES = (".png", ".exr")
_RIGID_TOL = 1e-3


class DatasetError(ValueError):
    """Bad data in a dataset folder.  The message is one line naming the file (and frame)."""


def _fail(message: str) -> DatasetError:
    return DatasetError(one_line(message))


# ----------------------------------------------------------------------------- poses


def check_pose(matrix, where: str) -> np.ndarray:
    """Validate one ``transform_matrix``: a finite rigid 4x4 camera-to-world.  Returns float64 [4, 4]."""
    try:
        pose = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(f"{where}: transform_matrix is not a 4x4 array of numbers") from None
    if pose.shape != (4, 4):
        raise _fail(f"{where}: transform_matrix must be 4x4, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise _fail(f"{where}: transform_matrix has non-finite entries")
    if np.abs(pose[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise _fail(f"{where}: transform_matrix last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    rot = pose[:3, :3]
    ortho_err = float(np.abs(rot.T @ rot - np.eye(3)).max())
    if ortho_err > _RIGID_TOL:
        raise _fail(f"{where}: transform_matrix rotation is not orthonormal (max |R^T R - I| = {ortho_err:.3g})")
    det = float(np.linalg.det(rot))
    if abs(det - 1.0) > _RIGID_TOL:
        raise _fail(f"{where}: transform_matrix rotation has determinant {det:.4g}, expected +1 (a reflection?)")
    return pose


def aabb_from_cameras(c2w: np.ndarray, camera_angle_x: float, width: int, height: int) -> np.ndarray:
    """Scene box derived from the cameras alone: [2, 3] float64.

    Rule: the centre is the point closest (least squares) to every camera's
    optical axis -- where the cameras look; the half-size is the median over
    cameras of ``distance_to_centre * tan(half of the narrower field of view)``,
    the half-width of what a camera frames at the centre's depth.  An object
    framed by all the cameras fits inside.  For the standard layout (cameras on
    a sphere of radius ~4, ``camera_angle_x`` ~0.69) this gives about
    [-1.45, 1.45]^3, the usual [-1.5, 1.5]^3 box.  When the optical axes are
    (nearly) parallel there is no look-at point; the centre is then put on the
    mean axis at the Blender-convention mid depth (4.0).
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    origins = c2w[:, :3, 3]
    axes = -c2w[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    # Least squares: sum_i (I - a_i a_i^T) (c - o_i) = 0.
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    lhs = proj.sum(axis=0)
    rhs = np.einsum("nij,nj->i", proj, origins)
    eig = np.linalg.eigvalsh(lhs)
    if eig[0] < 1e-3 * max(eig[-1], 1e-12):
        centre = origins.mean(axis=0) + axes.mean(axis=0) * 0.5 * (DEFAULT_NEAR + DEFAULT_FAR)
    else:
        centre = np.linalg.solve(lhs, rhs)
    half_fov_x = 0.5 * camera_angle_x
    half_fov_y = math.atan(math.tan(half_fov_x) * height / width)
    tan_half = math.tan(min(half_fov_x, half_fov_y))
    depth = np.einsum("ni,ni->n", centre[None] - origins, axes)
    half = float(np.median(np.abs(depth))) * tan_half
    return np.stack([centre - half, centre + half])


# ----------------------------------------------------------------------------- images


def _to_rgba(pixels: np.ndarray) -> np.ndarray:
    """[H, W, C] with C in {1, 2, 3, 4} -> straight-alpha RGBA [H, W, 4]."""
    channels = pixels.shape[2]
    if channels == 1:
        return np.concatenate([np.repeat(pixels, 3, axis=2), np.ones_like(pixels)], axis=2)
    if channels == 2:
        return np.concatenate([np.repeat(pixels[..., :1], 3, axis=2), pixels[..., 1:]], axis=2)
    if channels == 3:
        return np.concatenate([pixels, np.ones_like(pixels[..., :1])], axis=2)
    return pixels[..., :4]


def composite_rgba(rgba: np.ndarray, background, downscale: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Alpha "over" (not volume compositing: that is :func:`moenerf.render.composite`).

    Straight-alpha RGBA [H, W, 4] -> (rgb on background [H/k, W/k, 3], alpha [H/k, W/k]).

    Downscaling averages premultiplied colour and alpha over k x k blocks (area
    filter), so the result equals compositing first and averaging after.
    """
    rgba = np.clip(np.asarray(rgba, dtype=np.float32), 0.0, 1.0)
    alpha = rgba[..., 3:4]
    premult = rgba[..., :3] * alpha
    if downscale > 1:
        h, w = rgba.shape[0] // downscale, rgba.shape[1] // downscale
        premult = premult.reshape(h, downscale, w, downscale, 3).mean(axis=(1, 3))
        alpha = alpha.reshape(h, downscale, w, downscale, 1).mean(axis=(1, 3))
    bg = np.asarray(background, dtype=np.float32)
    rgb = premult + bg * (1.0 - alpha)
    return np.clip(rgb, 0.0, 1.0).astype(np.float32), alpha[..., 0].astype(np.float32)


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
        try:
            pixels = read_image(image_path)
        except ImageReadError as e:
            raise _fail(f"{where}: unreadable image: {e}") from None
        if size is None:
            size = pixels.shape[:2]
            if size[0] % downscale or size[1] % downscale:
                raise _fail(f"{where}: image size {size[1]}x{size[0]} is not divisible by downscale {downscale}")
        elif pixels.shape[:2] != size:
            raise _fail(
                f"{where}: image size {pixels.shape[1]}x{pixels.shape[0]} differs from the split's "
                f"{size[1]}x{size[0]} (frame 0)"
            )
        rgb, alpha = composite_rgba(_to_rgba(pixels), background, downscale)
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
    if background not in BACKGROUNDS:
        raise ValueError(f"background must be one of {sorted(BACKGROUNDS)}, got {background!r}")
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise ValueError(f"downscale must be a positive integer, got {downscale!r}")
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
        aabb = aabb_from_cameras(np.stack(ref["poses"]), ref["angle"], ref["size"][1], ref["size"][0])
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


# ----------------------------------------------------------------------------- writer


def _as_numpy(x, dtype) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def write_blender(
    root: str | Path,
    splits: Mapping[str, Mapping],
    camera_angle_x: float,
    aabb=None,
    near: float | None = None,
    far: float | None = None,
    extra_meta: Mapping | None = None,
    bits: int = 8,
) -> Path:
    """Write a Blender-format folder.

    splits: ``{name: {"images_rgba": [N, H, W, 4] float straight alpha in [0, 1],
    "c2w": [N, 4, 4] OpenGL camera-to-world, "names": optional list of N file stems}}``.
    A split with zero frames is not written (the loader treats a missing val as empty).
    Images go to ``root/<split>/<name>.png`` (``r_<i>`` by default) as ``bits``-bit PNG;
    ``file_path`` is ``./<split>/<name>``.  ``aabb``, ``near``, ``far`` and ``extra_meta``
    are written into every JSON.  Returns ``root``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    header: dict = {"camera_angle_x": float(camera_angle_x)}
    if near is not None:
        header["near"] = float(near)
    if far is not None:
        header["far"] = float(far)
    if aabb is not None:
        box = _as_numpy(aabb, np.float64)
        if box.shape != (2, 3):
            raise ValueError(f"aabb must have shape [2, 3], got {box.shape}")
        header["aabb"] = box.tolist()
    for key, value in (extra_meta or {}).items():
        if key in ("frames", "camera_angle_x"):
            raise ValueError(f"extra_meta may not override {key!r}")
        header[key] = value
    for split, data in splits.items():
        images = _as_numpy(data["images_rgba"], np.float32)
        poses = _as_numpy(data["c2w"], np.float64)
        if images.ndim != 4 or images.shape[-1] != 4:
            raise ValueError(f"split {split!r}: images_rgba must be [N, H, W, 4], got {images.shape}")
        if poses.shape != (images.shape[0], 4, 4):
            raise ValueError(f"split {split!r}: c2w must be [{images.shape[0]}, 4, 4], got {poses.shape}")
        names = list(data.get("names") or [f"r_{i}" for i in range(images.shape[0])])
        if len(names) != images.shape[0]:
            raise ValueError(f"split {split!r}: {len(names)} names for {images.shape[0]} images")
        if images.shape[0] == 0:
            # No file at all rather than an empty one: the loader reads a missing
            # val as empty and a stale file from an earlier run must not survive.
            (root / f"transforms_{split}.json").unlink(missing_ok=True)
            continue
        frames = []
        for name, image, pose in zip(names, images, poses):
            check_pose(pose, f"split {split!r} frame {name!r}")
            write_image(root / split / f"{name}.png", image, bits=bits)
            frames.append({"file_path": f"./{split}/{name}", "rotation": 0.0, "transform_matrix": pose.tolist()})
        with open(root / f"transforms_{split}.json", "w", encoding="utf-8") as f:
            json.dump({**header, "frames": frames}, f, indent=2)
            f.write("\n")
    return root
