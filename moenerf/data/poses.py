"""Camera poses shared by the dataset readers and writers: validation, axis conventions, a box.

Inside the package a pose is a camera-to-world 4x4 in OpenGL axes (x right, y up, the
camera looks along -z), as the Blender format stores it.  NSVF (and COLMAP) store OpenCV
axes (x right, y down, looking along +z); LLFF stores ``[down, right, back]`` columns.
The conversions here are exact permutations / sign flips of the rotation's columns.
"""

from __future__ import annotations

import math

import numpy as np

from moenerf.data.errors import fail

_RIGID_TOL = 1e-3
# c2w_opengl = c2w_opencv @ OPENCV_TO_OPENGL: the camera's y and z axes flip, the centre stays
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world [..., 4, 4] from OpenCV to OpenGL camera axes (an involution)."""
    return np.asarray(c2w, dtype=np.float64) @ OPENCV_TO_OPENGL


opengl_to_opencv = opencv_to_opengl


def llff_to_opengl(poses_3x4: np.ndarray) -> np.ndarray:
    """LLFF's [N, 3, 4] ``[down, right, back | centre]`` -> OpenGL [N, 4, 4] (``[right, up, back]``)."""
    p = np.asarray(poses_3x4, dtype=np.float64)
    out = np.zeros((p.shape[0], 4, 4))
    out[:, :3, 0], out[:, :3, 1], out[:, :3, 2], out[:, :3, 3] = p[:, :, 1], -p[:, :, 0], p[:, :, 2], p[:, :, 3]
    out[:, 3, 3] = 1.0
    return out


def opengl_to_llff(c2w: np.ndarray) -> np.ndarray:
    """OpenGL [N, 4, 4] -> LLFF's [N, 3, 4] ``[down, right, back | centre]``."""
    c = np.asarray(c2w, dtype=np.float64)
    return np.stack([-c[:, :3, 1], c[:, :3, 0], c[:, :3, 2], c[:, :3, 3]], axis=-1)


def check_pose(matrix, where: str, what: str = "transform_matrix") -> np.ndarray:
    """Validate one camera-to-world matrix (``what`` names it in errors): finite, rigid, 4x4.
    Returns float64 [4, 4]."""
    try:
        pose = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise fail(f"{where}: {what} is not a 4x4 array of numbers") from None
    if pose.shape != (4, 4):
        raise fail(f"{where}: {what} must be 4x4, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise fail(f"{where}: {what} has non-finite entries")
    if np.abs(pose[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise fail(f"{where}: {what} last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    rot = pose[:3, :3]
    ortho_err = float(np.abs(rot.T @ rot - np.eye(3)).max())
    if ortho_err > _RIGID_TOL:
        raise fail(f"{where}: {what} rotation is not orthonormal (max |R^T R - I| = {ortho_err:.3g})")
    det = float(np.linalg.det(rot))
    if abs(det - 1.0) > _RIGID_TOL:
        raise fail(f"{where}: {what} rotation has determinant {det:.4g}, expected +1 (a reflection?)")
    return pose


def aabb_from_cameras(c2w: np.ndarray, camera_angle_x: float, width: int, height: int,
                      fallback_depth: float = 4.0) -> np.ndarray:
    """Scene box derived from the cameras alone: [2, 3] float64.

    Rule: the centre is the point closest (least squares) to every camera's
    optical axis -- where the cameras look; the half-size is the median over
    cameras of ``distance_to_centre * tan(half of the narrower field of view)``,
    the half-width of what a camera frames at the centre's depth.  An object
    framed by all the cameras fits inside.  For the standard layout (cameras on
    a sphere of radius ~4, ``camera_angle_x`` ~0.69) this gives about
    [-1.45, 1.45]^3, the usual [-1.5, 1.5]^3 box.  When the optical axes are
    (nearly) parallel there is no look-at point; the centre is then put on the
    mean axis at ``fallback_depth`` (the Blender-convention mid depth, 4.0).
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
        centre = origins.mean(axis=0) + axes.mean(axis=0) * fallback_depth
    else:
        centre = np.linalg.solve(lhs, rhs)
    half_fov_x = 0.5 * camera_angle_x
    half_fov_y = math.atan(math.tan(half_fov_x) * height / width)
    tan_half = math.tan(min(half_fov_x, half_fov_y))
    depth = np.einsum("ni,ni->n", centre[None] - origins, axes)
    half = float(np.median(np.abs(depth))) * tan_half
    return np.stack([centre - half, centre + half])


def bounds_around_box(aabb: np.ndarray, camera_positions: np.ndarray) -> tuple[float, float]:
    """Ray-depth bounds enclosing the box from every camera: a sphere around the box (the
    simulator's rule, so a folder read in any format samples the same points)."""
    aabb = np.asarray(aabb, dtype=np.float64)
    centre = 0.5 * (aabb[0] + aabb[1])
    radius = 0.5 * float(np.linalg.norm(aabb[1] - aabb[0]))
    dist = np.linalg.norm(np.asarray(camera_positions, dtype=np.float64) - centre, axis=-1)
    return max(float(dist.min()) - radius, 0.05), float(dist.max()) + radius


def parse_aabb(value, where: str) -> np.ndarray:
    """[[xmin, ymin, zmin], [xmax, ymax, zmax]] (or 6 numbers) -> float64 [2, 3], finite, max > min."""
    try:
        box = np.asarray(value, dtype=np.float64).reshape(2, 3)
    except (TypeError, ValueError):
        box = None
    if box is None or not np.all(np.isfinite(box)):
        raise fail(f"{where}: the scene box must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] of finite numbers")
    if not np.all(box[1] > box[0]):
        raise fail(f"{where}: the scene box's max corner must exceed its min corner, got {box.tolist()}")
    return box
