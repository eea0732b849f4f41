"""The NSVF dataset format (Synthetic-NSVF, and NSVF's Tanks and Temples release): the reader.

Layout of a scene folder::

    intrinsics.txt       the camera matrix: 4x4 (or 3x3, or 16 numbers on a line), or the
                         DeepVoxels style whose first line is ``f cx cy 0``
    pose/<name>.txt      camera-to-world 4x4 (or 3x4) in OpenCV axes (x right, y down, +z ahead)
    rgb/<name>.png       the image of the pose with the same name (RGBA or RGB; .png/.jpg/.exr)
    bbox.txt             ``xmin ymin zmin xmax ymax zmax [voxel_size]`` (optional)

The split is the file name's prefix: ``0_`` train, ``1_`` val, ``2_`` test.  A folder with
no ``2_`` views (NSVF's Tanks and Temples) is tested on its ``1_`` views, as NSVF and
TensoRF do; ``meta["test_from"]`` says so.

Choices made here: one focal length (``fx`` must equal ``fy``) and no skew -- the
package's pinhole model; the principal point is kept (T&T's is off-centre by pixels).
Poses become OpenGL axes (:func:`moenerf.data.poses.opencv_to_opengl`).  The scene box is
``bbox.txt``, else :func:`aabb_from_cameras`; near/far enclose the box from every camera
(:func:`bounds_around_box`, the simulator's rule) unless given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from moenerf.data.compositing import check_background, check_downscale, read_view
from moenerf.data.errors import fail
from moenerf.data.poses import aabb_from_cameras, bounds_around_box, check_pose, opencv_to_opengl, parse_aabb
from moenerf.data.scene import Scene, Split

SPLIT_PREFIX = {"train": "0_", "val": "1_", "test": "2_"}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr")
_PRINCIPAL_TOL = 1e-6  # relative: fx and fy must agree to float rounding


def _numbers(path: Path) -> list[list[float]]:
    """Rows of numbers of a text file; a token that is not a number is an error naming the line."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise fail(f"{path}: cannot read: {e.strerror}") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append([float(tok) for tok in line.split()])
        except ValueError:
            raise fail(f"{path}: line {number} does not parse as numbers: {line.strip()[:60]!r}") from None
    return rows


def read_intrinsics(path: Path) -> tuple[float, float, float]:
    """``intrinsics.txt`` -> (focal, cx, cy) in pixels of the stored images."""
    if not path.is_file():
        raise fail(f"{path}: missing intrinsics file")
    rows = _numbers(path)
    flat = [v for row in rows for v in row]
    if not all(math.isfinite(v) for v in flat):
        raise fail(f"{path}: intrinsics hold non-finite numbers")
    widths = {len(r) for r in rows}
    if len(rows) == 1 and len(rows[0]) == 16:
        K = np.asarray(rows[0]).reshape(4, 4)
    elif len(widths) == 1 and len(rows) in (3, 4) and widths == {len(rows)}:
        K = np.asarray(rows)
    elif rows and len(rows[0]) == 4:  # DeepVoxels style: "f cx cy 0" then other lines
        f, cx, cy, _ = rows[0]
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    else:
        raise fail(f"{path}: intrinsics do not parse: expected a 3x3 or 4x4 matrix or a first line 'f cx cy 0'")
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    if not (fx > 0 and fy > 0):
        raise fail(f"{path}: focal lengths must be positive, got fx={fx}, fy={fy}")
    if abs(fx - fy) > _PRINCIPAL_TOL * fx:
        raise fail(f"{path}: fx={fx} and fy={fy} differ; only square pixels are supported")
    if skew != 0.0:
        raise fail(f"{path}: a skewed camera matrix (K[0,1]={skew}) is not supported")
    return float(fx), float(cx), float(cy)


def _read_pose(path: Path) -> np.ndarray:
    rows = _numbers(path)
    flat = [v for row in rows for v in row]
    if len(flat) == 12:
        flat += [0.0, 0.0, 0.0, 1.0]
    if len(flat) != 16:
        raise fail(f"{path}: a pose must be 16 numbers (4x4) or 12 (3x4), got {len(flat)}")
    return opencv_to_opengl(check_pose(np.asarray(flat).reshape(4, 4), str(path), "pose"))


def _listing(root: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    rgb_dir, pose_dir = root / "rgb", root / "pose"
    for d in (rgb_dir, pose_dir):
        if not d.is_dir():
            raise fail(f"{d}: missing folder (an NSVF scene has rgb/ and pose/)")
    images = {p.stem: p for p in sorted(rgb_dir.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}
    poses = {p.stem: p for p in sorted(pose_dir.iterdir()) if p.suffix == ".txt"}
    for stem, path in images.items():
        if stem not in poses:
            raise fail(f"{pose_dir / (stem + '.txt')}: missing pose for image {path}")
        if not any(stem.startswith(p) for p in SPLIT_PREFIX.values()):
            raise fail(f"{path}: the file name must start with 0_, 1_ or 2_ (train, val, test)")
    if len(poses) != len(images):
        orphan = next(poses[s] for s in poses if s not in images)
        raise fail(f"{root}: {len(poses)} poses in pose/ but {len(images)} images in rgb/ ({orphan} has no image)")
    if not images:
        raise fail(f"{rgb_dir}: no images")
    return images, poses


def load_nsvf(
    root: str | Path,
    background: str = "white",
    downscale: int = 1,
    splits: Sequence[str] = ("train", "val", "test"),
    near: float | None = None,
    far: float | None = None,
) -> Scene:
    """Load an NSVF-format folder into a :class:`Scene` (images composited on ``background``)."""
    root = Path(root)
    bg = check_background(background)
    check_downscale(downscale)
    if isinstance(splits, str):
        splits = (splits,)
    if not root.is_dir():
        raise fail(f"{root}: dataset folder does not exist")
    focal, cx, cy = read_intrinsics(root / "intrinsics.txt")
    images, poses = _listing(root)
    stems = {s: [k for k in images if k.startswith(p)] for s, p in SPLIT_PREFIX.items()}
    test_from = "2_"
    if not stems["test"]:
        stems["test"], test_from = list(stems["val"]), "1_"
    for required in ("train", "test"):
        if required in splits and not stems[required]:
            raise fail(f"{root / 'rgb'}: no {required} views ({SPLIT_PREFIX[required]}*)")

    size = None
    loaded: dict[str, Split] = {}
    all_poses = []
    for split in splits:
        rgbs, alphas, c2ws = [], [], []
        for stem in stems[split]:
            c2w = _read_pose(poses[stem])
            rgb, alpha, size = read_view(images[stem], str(images[stem]), bg, downscale, size)
            rgbs.append(rgb)
            alphas.append(alpha)
            c2ws.append(c2w)
        all_poses += c2ws
        h, w = (size[0] // downscale, size[1] // downscale) if size else (1, 1)
        loaded[split] = Split(
            images=torch.from_numpy(np.stack(rgbs)) if rgbs else torch.zeros((0, h, w, 3)),
            alphas=torch.from_numpy(np.stack(alphas)) if alphas else torch.zeros((0, h, w)),
            c2w=torch.from_numpy(np.stack(c2ws).astype(np.float32)) if c2ws else torch.zeros((0, 4, 4)),
            focal=focal / downscale,
            names=[f"rgb/{s}" for s in stems[split]],
            # the principal point of the downscaled image, in its own pixels (pixel centres at +0.5)
            principal=(cx / downscale, cy / downscale),
        )
    if size is None:
        raise fail(f"{root}: none of the splits {list(splits)} has any views")

    bbox_path = root / "bbox.txt"
    if bbox_path.is_file():
        flat = [v for row in _numbers(bbox_path) for v in row]
        if len(flat) not in (6, 7):
            raise fail(f"{bbox_path}: expected 'xmin ymin zmin xmax ymax zmax [voxel_size]', got {len(flat)} numbers")
        aabb, aabb_source = parse_aabb(flat[:6], str(bbox_path)), "bbox.txt"
    else:
        angle = 2.0 * math.atan(0.5 * size[1] / focal)
        aabb, aabb_source = aabb_from_cameras(np.stack(all_poses), angle, size[1], size[0]), "cameras"
    auto_near, auto_far = bounds_around_box(aabb, np.stack(all_poses)[:, :3, 3])
    scene_near = auto_near if near is None else float(near)
    scene_far = auto_far if far is None else float(far)
    if not 0.0 <= scene_near < scene_far:
        raise fail(f"{root}: need 0 <= near < far, got near={scene_near}, far={scene_far}")
    meta = {"source": "nsvf", "root": str(root), "downscale": downscale, "aabb_source": aabb_source,
            "test_from": test_from, "missing_splits": [s for s in splits if not loaded[s].num_images],
            "intrinsics": {"focal": focal, "cx": cx, "cy": cy}}
    return Scene(name=root.resolve().name, splits=loaded, aabb=torch.tensor(aabb, dtype=torch.float32),
                 near=float(scene_near), far=float(scene_far), background=bg, meta=meta)
