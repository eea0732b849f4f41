"""The scene box an expert allocates its grid over, found from the data.

A data folder states a box (Blender/NSVF metadata) or gets one derived from its cameras (a cube
of about +-1.44 for the usual rig, :func:`moenerf.data.poses.aabb_from_cameras`).  On a scene
that does not fill that cube -- a table-top arrangement several times wider than tall -- most
voxels of every family would sit in empty space.  :func:`scene_box` finds the box the content
occupies before a field is built (DVGO finds it in its coarse stage, TensoRF shrinks its box at
the first alpha-mask update):

``carve`` (the default)
    the visual hull of the training views' alpha: the space carving of
    :meth:`moenerf.occupancy.OccupancyGrid.carve` over the data box, at ``box_resolution`` voxels
    per axis (voxels inside fewer than :data:`MIN_SEEN` of the views dropped too); the box around
    where the foreground rays first enter that hull (:func:`visible_hull_points`: the hull alone
    is loose where no camera looks from), one voxel more, padded on each side by ``box_padding``
    times that axis' extent, clipped to the data box.  A scene with no
    background pixel to carve from (LLFF, opaque images) or NDC rays keeps the data box; the
    record says why.
``data``
    the box the folder gives (its metadata, else its cameras' cube).
``cube``
    the cube derived from the training cameras alone, whatever the metadata says (what a folder
    without a box gets; the comparison point of the tight box).

``aabb`` (``--set aabb=...`` / ``--train-set aabb=...`` / ``train.pretrain.aabb``) overrides all
three.  The families allocate voxels in proportion to the box's extent (cubic voxels), at the
budget they are given (``num_voxels``, the hash table size), so a tighter box spends the same
parameters on smaller voxels.  A mixture takes its experts' box: they must all share one.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from moenerf.config import BOX_MODES, TrainConfig, check_aabb
from moenerf.data.scene import Scene
from moenerf.occupancy import ObjectCache, OccupancyGrid

# carving uses at most this many training views (evenly spaced): the hull of 50 views around
# the scene is as tight as that of 100 for the box's purpose, at half the cost
MAX_CARVE_VIEWS = 50


# a voxel inside fewer than this fraction of the carving views is not trusted as matter: the
# corners of the cameras' cube fall outside most frusta, and the few views that frame them may all
# see foreground there (content cropped out of some views is still inside most of them)
MIN_SEEN = 0.25


def camera_cube(scene: Scene) -> Tensor:
    """The box derived from the training cameras alone (:func:`aabb_from_cameras`)."""
    from moenerf.data.poses import aabb_from_cameras

    split = scene.split("train")
    if split.ndc_near is not None:  # NDC: the box is the NDC cube already
        return scene.aabb.clone().float()
    angle_x = 2.0 * math.atan(0.5 * split.width / float(split.focal))
    box = aabb_from_cameras(split.c2w.double().numpy(), angle_x, split.width, split.height)
    return torch.tensor(box, dtype=torch.float32)


def carved_box(scene: Scene, search: Tensor, resolution: int = 64, threshold: float = 0.02,
               padding: float = 0.05) -> tuple[Tensor | None, str]:
    """(box, why): the padded box of the visual hull carved inside ``search``; (None, reason)
    where nothing can be carved.  ``padding``: fraction of each axis' hull extent added on each side."""
    split = scene.split("train")
    if split.ndc_near is not None:
        return None, "NDC rays: the box is the NDC cube"
    if split.num_images == 0:
        return None, "no training views"
    if not bool((split.alphas <= threshold).any()):
        return None, "no background pixel in the training views' alpha (nothing to carve)"
    ids = np.unique(np.linspace(0, split.num_images - 1, min(split.num_images, MAX_CARVE_VIEWS)).round().astype(int))
    grid = OccupancyGrid(search.float().cpu(), resolution)
    grid.carve(split.c2w[ids], split.alphas[ids], split.focal, threshold, split.principal, min_seen=MIN_SEEN)
    if not bool(grid.occupied.any()):
        return None, "the carving kept no voxel (the content lies outside the data box?)"
    points = visible_hull_points(grid, split, ids, threshold)
    if points.shape[0] == 0:
        return None, "no foreground ray meets the carved hull"
    lo, hi = search[0].double(), search[1].double()
    voxel = (hi - lo) / resolution
    # one voxel more on each side: a first hit is a sample inside the voxel, not its far face
    box = torch.stack([points.amin(0).double() - voxel, points.amax(0).double() + voxel])
    pad = padding * (box[1] - box[0])
    box = torch.stack([torch.maximum(box[0] - pad, lo), torch.minimum(box[1] + pad, hi)])
    return box.float(), "carved"


# the carved boxes this process found: a box is a function of the scene and the box settings alone
_BOXES = ObjectCache()


def scene_box(scene: Scene, cfg: TrainConfig | None = None, override: Any = None) -> tuple[Tensor, dict[str, Any]]:
    """The box a field for ``scene`` is built over, and a record of how it was found (for
    ``results.json``).  ``override`` (a [2, 3] box; ``cfg.aabb`` when None) wins over ``cfg.box``."""
    cfg = cfg if cfg is not None else TrainConfig(progress=False)
    data_box = scene.aabb.clone().float().cpu()
    record: dict[str, Any] = {"mode": cfg.box, "data_aabb": data_box.tolist(),
                              "data_aabb_source": scene.meta.get("aabb_source")}
    chosen = override if override is not None else cfg.aabb
    if chosen is not None:
        box = torch.tensor(check_aabb("aabb", chosen), dtype=torch.float32)
        record.update(mode="override", source="aabb")
    elif cfg.box == "data":
        box, record["source"] = data_box, "data"
    elif cfg.box == "cube":
        box, record["source"] = camera_cube(scene), "cameras"
    elif cfg.box == "carve":
        key = (tuple(data_box.flatten().tolist()), cfg.box_resolution, cfg.carve_threshold, cfg.box_padding)
        found = _BOXES.get(scene, key)  # every expert of a mixture finds the same box
        if found is None:
            found = carved_box(scene, data_box, cfg.box_resolution, cfg.carve_threshold, cfg.box_padding)
            _BOXES.put(scene, key, found)
        box, why = found[0].clone() if found[0] is not None else None, found[1]
        record.update(source=why, resolution=cfg.box_resolution, padding=cfg.box_padding)
        if box is None:
            box = data_box
            record["fallback"] = "data"
    else:  # pragma: no cover - TrainConfig checks the choices
        raise ValueError(f"box must be one of {', '.join(BOX_MODES)}, got {cfg.box!r}")
    record["aabb"] = box.tolist()
    record["extent"] = (box[1] - box[0]).tolist()
    record["volume_fraction_of_data_box"] = float((box[1] - box[0]).prod() / (data_box[1] - data_box[0]).prod())
    return box, record


@torch.no_grad()
def visible_hull_points(grid: OccupancyGrid, split, ids, threshold: float, chunk: int = 1 << 21) -> Tensor:
    """Where each foreground ray of the views ``ids`` first enters the carved hull ``grid``: [Q, 3].

    The visual hull alone is loose wherever no camera looks from: under a table top seen only
    from above, every point projects onto the table, so the hull reaches down to the search box.
    That space is never in front of anything a view sees, so no ray enters the hull there first;
    the box around the first entries is the box of what the views see (the hull is conservative,
    so each entry lies at or in front of the surface the pixel shows)."""
    from moenerf.cameras import ray_aabb_intersect, rays_from_poses

    aabb = grid.aabb.cpu()
    step = 0.5 * float(((aabb[1] - aabb[0]) / grid.resolution).min())
    found = []
    for i in ids:
        origins, dirs = rays_from_poses(split.c2w[i : i + 1].float(), split.height, split.width, split.focal, split.principal)
        fg = split.alphas[i].reshape(-1) > threshold
        o, d = origins[0][fg], dirs[0][fg]
        t0, t1 = ray_aabb_intersect(o, d, aabb)
        t0 = t0.clamp(min=0.0)
        meets = t1 > t0
        o, d, t0, t1 = o[meets], d[meets], t0[meets], t1[meets]
        if o.shape[0] == 0:
            continue
        n = int(math.ceil(float((t1 - t0).max()) / step))
        rays = max(1, chunk // max(n, 1))
        for c in range(0, o.shape[0], rays):
            oc, dc, a, b = o[c : c + rays], d[c : c + rays], t0[c : c + rays], t1[c : c + rays]
            t = a[:, None] + (torch.arange(n, dtype=torch.float32) + 0.5)[None] * step
            x = oc[:, None] + t[..., None] * dc[:, None]
            inside = grid.query(x.reshape(-1, 3)).reshape(t.shape) & (t < b[:, None])
            hit = inside.any(dim=1)
            first = inside.float().argmax(dim=1)
            found.append(x[hit, first[hit]])
    return torch.cat(found) if found else torch.zeros((0, 3))
