"""The LLFF dataset format (forward-facing captures): the reader.

Layout of a scene folder::

    poses_bounds.npy     [N, 17] float: per view a 3x5 matrix, row-major -- the camera-to-world
                         3x4 with columns [down, right, back | centre] and a last column
                         [H, W, focal] of the full-size images -- then the view's near and far
                         scene depth
    images/              the N images, in the order of the rows (sorted by file name)
    images_4/ images_8/  the same images downscaled 4x / 8x (optional)

What is done with it, as the NeRF paper's code and DVGO/TensoRF do:

- poses become OpenGL axes (:func:`moenerf.data.poses.llff_to_opengl`); the world is scaled
  by ``1 / (0.75 * min(near bounds))`` so the nearest content sits at depth 4/3, and
  recentred on the average pose (its axes become the world axes);
- every 8th view (0, 8, 16, ...) is the test split, as the NeRF paper and DVGO/TensoRF hold
  out; the validation split is the views halfway between (4, 12, 20, ...: ``i % 8 == 4``),
  also held out of training, so selecting on val never looks at a test view (those codes
  validate on the test views); the rest train.  ``val_offset=None`` trains on every non-test
  view (the published protocol) and leaves no val split;
- ``ndc=True`` (the default): rays are mapped to normalised device coordinates with the near
  plane at depth 1 (:func:`moenerf.cameras.ndc_rays`); the scene box is the NDC box the
  training rays span (z in [-1, 1]), near 0 and far the box diagonal -- the experts' grids
  cover it;
- ``ndc=False``: world rays; the box holds every training ray's segment between the view's
  near and far bound, near/far are those bounds (0.9x / 1.1x).

``meta["llff"]`` records the scale and the recentring pose: a world point ``x`` of the
capture is ``inv(recenter) @ (scale * x)`` in the loaded scene.
``downscale=k`` reads ``images_k/`` when it is there, else averages ``k x k`` blocks of
``images/``; the focal length scales with the image width.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from moenerf.cameras import ndc_rays, rays_from_poses
from moenerf.data.compositing import check_background, check_downscale, read_view
from moenerf.data.errors import fail
from moenerf.data.poses import check_pose, llff_to_opengl
from moenerf.data.scene import Scene, Split

HOLDOUT = 8  # every 8th view is held out for testing
VAL_OFFSET = 4  # ... and the views halfway between them for validation
BOUND_FACTOR = 0.75  # the nearest bound lands at depth 1 / 0.75 after scaling
NDC_NEAR = 1.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr")


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def average_pose(c2w: np.ndarray) -> np.ndarray:
    """The mean camera (OpenGL c2w [N, 4, 4] -> [4, 4]): mean centre, mean back axis, mean up
    made orthogonal to it (LLFF's ``poses_avg``)."""
    centre = c2w[:, :3, 3].mean(axis=0)
    back = _normalize(c2w[:, :3, 2].sum(axis=0))
    up = c2w[:, :3, 1].sum(axis=0)
    right = _normalize(np.cross(up, back))
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = right, np.cross(back, right), back, centre
    return out


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``poses_bounds.npy`` -> (OpenGL c2w [N, 4, 4], hwf [N, 3], bounds [N, 2]), every number checked."""
    if not path.is_file():
        raise fail(f"{path}: missing poses file")
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise fail(f"{path}: not a readable .npy array: {e}") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0 or arr.dtype.kind not in "fi":
        raise fail(f"{path}: expected an [N, 17] array of numbers, got shape {arr.shape} dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    mats, bounds = arr[:, :15].reshape(-1, 3, 5), arr[:, 15:]
    for i in range(arr.shape[0]):
        if not np.all(np.isfinite(bounds[i])):
            raise fail(f"{path}: view {i} has a non-finite bound {bounds[i].tolist()}")
        if not 0.0 < bounds[i, 0] < bounds[i, 1]:
            raise fail(f"{path}: view {i} needs 0 < near < far bounds, got {bounds[i].tolist()}")
        if not np.all(np.isfinite(mats[i])):
            raise fail(f"{path}: view {i} has a non-finite pose or [H, W, focal]")
        if not np.all(mats[i, :, 4] > 0):
            raise fail(f"{path}: view {i}: [H, W, focal] must be positive, got {mats[i, :, 4].tolist()}")
    c2w = llff_to_opengl(mats[:, :, :4])
    for i in range(len(c2w)):
        check_pose(c2w[i], f"{path}: view {i}", "pose")
    return c2w, mats[:, :, 4], bounds


def _image_files(folder: Path) -> list[Path]:
    return [p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]


def _read_images(root: Path, count: int, downscale: int, background) -> tuple[list[np.ndarray], list[str], str]:
    sub = root / f"images_{downscale}"
    folder, k = (sub, 1) if downscale > 1 and sub.is_dir() else (root / "images", downscale)
    if not folder.is_dir():
        raise fail(f"{folder}: missing image folder")
    files = _image_files(folder)
    if len(files) != count:
        raise fail(f"{folder}: {len(files)} images for the {count} poses of {root / 'poses_bounds.npy'}")
    images, size = [], None
    for path in files:
        rgb, _, size = read_view(path, str(path), background, k, size)
        images.append(rgb)
    return images, [f"{folder.name}/{p.stem}" for p in files], folder.name


def ndc_box(split: Split) -> np.ndarray:
    """The NDC box [2, 3] the split's rays span: x, y over the rays' ends at z = -1 and z = +1."""
    o, d = rays_from_poses(split.c2w.double(), split.height, split.width, split.focal)
    o_ndc, d_ndc = ndc_rays(o, d, split.height, split.width, split.focal, NDC_NEAR, normalize=False)
    ends = torch.cat([o_ndc.reshape(-1, 3), (o_ndc + d_ndc).reshape(-1, 3)])
    lo, hi = ends.amin(dim=0).numpy(), ends.amax(dim=0).numpy()
    lo[2], hi[2] = -1.0, 1.0
    return np.stack([lo, hi])


def world_box(split: Split, bounds: np.ndarray) -> np.ndarray:
    """The box [2, 3] holding every ray's segment between its view's near and far depth."""
    o, d = rays_from_poses(split.c2w.double(), split.height, split.width, split.focal)
    axis = -split.c2w.double()[:, None, :3, 2]  # each camera's optical axis (it looks down -z)
    depth_per_t = (d * axis).sum(-1, keepdim=True)  # depth gained per unit of ray length
    b = torch.as_tensor(bounds, dtype=torch.float64)[:, None, :]
    near_pts = o + d * (b[..., :1] / depth_per_t)
    far_pts = o + d * (b[..., 1:] / depth_per_t)
    pts = torch.cat([near_pts.reshape(-1, 3), far_pts.reshape(-1, 3)])
    return np.stack([pts.amin(dim=0).numpy(), pts.amax(dim=0).numpy()])


def load_llff(
    root: str | Path,
    background: str = "white",
    downscale: int = 1,
    ndc: bool = True,
    holdout: int = HOLDOUT,
    val_offset: int | None = VAL_OFFSET,
) -> Scene:
    """Load an LLFF-format folder into a :class:`Scene` (see the module docstring): view ``i``
    is test when ``i % holdout == 0``, val when ``i % holdout == val_offset``, else train."""
    root = Path(root)
    if isinstance(holdout, bool) or not isinstance(holdout, int) or holdout < 2:
        raise ValueError(f"holdout must be an integer >= 2, got {holdout!r}")
    if val_offset is not None and (isinstance(val_offset, bool) or not isinstance(val_offset, int)
                                   or not 0 < val_offset < holdout):
        raise ValueError(f"val_offset must be None or an integer in [1, {holdout - 1}], got {val_offset!r}")
    bg = check_background(background)
    check_downscale(downscale)
    if not root.is_dir():
        raise fail(f"{root}: dataset folder does not exist")
    poses_path = root / "poses_bounds.npy"
    c2w, hwf, bounds = read_poses_bounds(poses_path)
    images, names, folder = _read_images(root, len(c2w), downscale, bg)
    height, width = images[0].shape[:2]
    focal = float(hwf[0, 2]) * width / float(hwf[0, 1])

    scale = 1.0 / (float(bounds.min()) * BOUND_FACTOR)
    c2w = c2w.copy()
    c2w[:, :3, 3] *= scale
    bounds = bounds * scale
    recenter = average_pose(c2w)
    c2w = np.linalg.inv(recenter)[None] @ c2w

    test_ids = [i for i in range(len(c2w)) if i % holdout == 0]
    val_ids = [i for i in range(len(c2w)) if val_offset is not None and i % holdout == val_offset]
    train_ids = [i for i in range(len(c2w)) if i % holdout not in (0, val_offset)]
    if not train_ids:
        raise fail(f"{poses_path}: {len(c2w)} views leave none for training (every {holdout}th is held out for test"
                   + (f", every {holdout}th from view {val_offset} for val)" if val_offset is not None else ")"))
    ndc_near = NDC_NEAR if ndc else None

    def make(ids: list[int]) -> Split:
        return Split(images=torch.from_numpy(np.stack([images[i] for i in ids])),
                     alphas=torch.ones((len(ids), height, width)),  # LLFF has no alpha: nothing to carve
                     c2w=torch.from_numpy(c2w[ids].astype(np.float32)), focal=focal,
                     names=[names[i] for i in ids], ndc_near=ndc_near)

    splits = {"train": make(train_ids), "test": make(test_ids)}
    if val_ids:
        splits["val"] = make(val_ids)
    if ndc:
        if np.any(c2w[:, 2, 2] <= 0.0):
            raise fail(f"{poses_path}: a camera does not face -z after recentring; the scene is not forward-facing (load it with ndc=False)")
        aabb = ndc_box(splits["train"])
        near, far = 0.0, float(np.linalg.norm(aabb[1] - aabb[0])) + 1e-3
    else:
        aabb = world_box(splits["train"], bounds[train_ids])
        near, far = 0.9 * float(bounds.min()), 1.1 * float(bounds.max())
    meta = {"source": "llff", "root": str(root), "downscale": downscale, "images": folder, "ndc": bool(ndc),
            "holdout": holdout, "val_offset": val_offset, "aabb_source": "ndc rays" if ndc else "bounds",
            "llff": {"scale": scale, "recenter": recenter.tolist(), "bounds": bounds.tolist(),
                     "test_views": test_ids, "val_views": val_ids}}
    return Scene(name=root.resolve().name, splits=splits, aabb=torch.tensor(aabb, dtype=torch.float32),
                 near=near, far=far, background=bg, meta=meta)
