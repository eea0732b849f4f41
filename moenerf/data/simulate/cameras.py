"""Deterministic camera rigs: views on a spherical band around a target, looking at it.

Positions follow a Fibonacci lattice on the band between two elevations
(equal-area in height, golden-angle steps in azimuth), so views are spread
evenly for any count.  Each split uses its own phase of the lattice, so val
and test views differ from the training views and from each other while
covering the same band.  World up is +z (Blender); poses are OpenGL
camera-to-world (the camera looks along its -z axis, y up).
"""

from __future__ import annotations

import math

import numpy as np

from moenerf.data.simulate.spec import CameraRig

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# split -> (height offset within a lattice step, azimuth of the first view in radians)
SPLIT_PHASE = {"train": (0.5, 0.0), "val": (0.25, 1.0), "test": (0.75, 2.0)}


def fibonacci_band(count: int, elevation_deg: tuple[float, float], offset: float = 0.5,
                   azimuth0: float = 0.0) -> np.ndarray:
    """``count`` unit vectors on the band of elevations [lo, hi] degrees: [count, 3]."""
    lo, hi = (math.sin(math.radians(e)) for e in elevation_deg)
    i = np.arange(count, dtype=np.float64)
    z = lo + (hi - lo) * (i + offset) / max(count, 1)
    azimuth = azimuth0 + i * GOLDEN_ANGLE
    rho = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([rho * np.cos(azimuth), rho * np.sin(azimuth), z], axis=-1)


def look_at(positions: np.ndarray, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world [N, 4, 4] (OpenGL axes) for cameras at ``positions`` [N, 3] looking at ``target``."""
    positions = np.asarray(positions, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - positions
    forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
    back = -forward
    right = np.cross(np.asarray(up, dtype=np.float64), back)
    norm = np.linalg.norm(right, axis=-1, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError("a camera looks straight along the up axis; its orientation is undefined")
    right /= norm
    cam_up = np.cross(back, right)
    c2w = np.zeros((len(positions), 4, 4))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, cam_up, back, positions
    c2w[:, 3, 3] = 1.0
    return c2w


def split_poses(rig: CameraRig, split: str, count: int | None = None) -> np.ndarray:
    """The deterministic poses of one split: [N, 4, 4]."""
    count = rig.count(split) if count is None else count
    offset, azimuth0 = SPLIT_PHASE[split]
    directions = fibonacci_band(count, rig.elevation, offset, azimuth0)
    target = np.asarray(rig.target, dtype=np.float64)
    return look_at(target + rig.radius * directions, target)


def focal_length(rig: CameraRig, width: int | None = None) -> float:
    """Pixels: 0.5 * W / tan(0.5 * camera_angle_x), as the Blender loader computes it."""
    width = rig.width if width is None else width
    return 0.5 * width / math.tan(0.5 * rig.camera_angle_x)


# Forward-facing rig (LLFF): camera centres on a disc this wide (a fraction of the rig radius)
# in the plane facing the target, all with the centre camera's orientation -- a hand-held capture
# of a scene in front of the camera, as LLFF's scenes are.
FORWARD_SPREAD = 0.125


def forward_facing_poses(rig: CameraRig, count: int, spread: float = FORWARD_SPREAD) -> np.ndarray:
    """``count`` parallel cameras [N, 4, 4] (OpenGL c2w) on a sunflower disc of radius
    ``spread * rig.radius`` around the point at ``rig.radius`` from the target, at the middle
    of the rig's elevation band, all looking along the centre camera's axis."""
    elevation = math.radians(0.5 * (rig.elevation[0] + rig.elevation[1]))
    direction = np.array([math.cos(elevation), 0.0, math.sin(elevation)])
    target = np.asarray(rig.target, dtype=np.float64)
    centre = look_at((target + rig.radius * direction)[None], target)[0]
    i = np.arange(count, dtype=np.float64)
    r = spread * rig.radius * np.sqrt((i + 0.5) / max(count, 1))
    a = i * GOLDEN_ANGLE
    offsets = r[:, None] * (np.cos(a)[:, None] * centre[None, :3, 0] + np.sin(a)[:, None] * centre[None, :3, 1])
    c2w = np.repeat(centre[None], count, axis=0)
    c2w[:, :3, 3] += offsets
    return c2w


def view_depth_bounds(c2w: np.ndarray, aabb: np.ndarray) -> np.ndarray:
    """Per view [N, 2]: the nearest and farthest depth (along the optical axis) of the box's
    corners -- what LLFF's bounds hold, from the scene's own extent instead of SfM points."""
    lo, hi = np.asarray(aabb, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    depth = np.einsum("nkc,nc->nk", corners[None] - c2w[:, None, :3, 3], -c2w[:, :3, 2])
    near = np.maximum(depth.min(axis=1), 0.05 * depth.max(axis=1))  # a camera inside the box: clamp
    return np.stack([near, depth.max(axis=1)], axis=1)
