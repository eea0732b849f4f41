"""Pinhole cameras and rays.

Convention (kept from the Blender/NeRF-synthetic format, as DVGO does): a camera
pose is a 4x4 camera-to-world matrix in OpenGL axes -- x right, y up, the camera
looks along -z.  Rays go through pixel *centres*: pixel (i, j) (column i, row j)
has image coordinates (i + 0.5, j + 0.5).  The principal point is the image centre
unless given (``principal=(cx, cy)`` in pixels, as NSVF's intrinsics may set it).

Forward-facing scenes (LLFF) are rendered in normalised device coordinates: :func:`ndc_rays`
maps world rays of cameras looking down -z to rays in the NDC box, where depth from the
near plane to infinity becomes z in [-1, 1] (the NeRF paper's appendix C).
"""

from __future__ import annotations

import torch
from torch import Tensor


def pixel_directions_camera(height: int, width: int, focal: float, *, dtype=torch.float32, device=None,
                            principal: tuple[float, float] | None = None) -> Tensor:
    """Unnormalised ray directions in camera axes for every pixel centre: [H, W, 3]."""
    cx, cy = (0.5 * width, 0.5 * height) if principal is None else principal
    j, i = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    x = (i - cx) / focal
    y = -(j - cy) / focal  # image rows grow downwards, camera y points up
    z = -torch.ones_like(x)
    return torch.stack([x, y, z], dim=-1)


def rays_from_pose(c2w: Tensor, height: int, width: int, focal: float) -> tuple[Tensor, Tensor]:
    """Rays of one camera.  c2w: [4, 4] (or [3, 4]).  Returns origins, unit directions: [H*W, 3] each."""
    dirs_cam = pixel_directions_camera(height, width, focal, dtype=c2w.dtype, device=c2w.device)
    rot = c2w[:3, :3]
    dirs = dirs_cam.reshape(-1, 3) @ rot.T
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = c2w[:3, 3].expand_as(dirs).contiguous()
    return origins, dirs


def rays_from_poses(c2w: Tensor, height: int, width: int, focal: float,
                    principal: tuple[float, float] | None = None) -> tuple[Tensor, Tensor]:
    """Rays of N cameras.  c2w: [N, 4, 4].  Returns origins, directions: [N, H*W, 3] each."""
    dirs_cam = pixel_directions_camera(height, width, focal, dtype=c2w.dtype, device=c2w.device,
                                       principal=principal).reshape(-1, 3)
    dirs = torch.einsum("pk,nck->npc", dirs_cam, c2w[:, :3, :3])
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = c2w[:, None, :3, 3].expand_as(dirs).contiguous()
    return origins, dirs


def ndc_rays(origins: Tensor, dirs: Tensor, height: int, width: int, focal: float, near: float = 1.0,
             normalize: bool = True) -> tuple[Tensor, Tensor]:
    """World rays [..., 3] of cameras looking down -z -> rays in NDC [..., 3].

    The projection takes the frustum from the plane z = -near to z = -inf to the box
    x, y in [-1, 1] (for the reference camera's field of view), z in [-1, 1]; a ray's
    origin is first moved onto the near plane.  With ``normalize=False`` the direction is
    the NeRF/DVGO one, ``o + 1 * d`` reaching z = +1 (infinity); by default it is made
    unit length, which the renderer expects (t is then distance in NDC units, at most
    the box diagonal).  Pixel centres and a centred principal point, as everywhere here.
    """
    t = -(near + origins[..., 2]) / dirs[..., 2]
    o = origins + t[..., None] * dirs
    ax, ay = -2.0 * focal / width, -2.0 * focal / height
    oz = o[..., 2]
    o_ndc = torch.stack([ax * o[..., 0] / oz, ay * o[..., 1] / oz, 1.0 + 2.0 * near / oz], dim=-1)
    d_ndc = torch.stack([ax * (dirs[..., 0] / dirs[..., 2] - o[..., 0] / oz),
                         ay * (dirs[..., 1] / dirs[..., 2] - o[..., 1] / oz),
                         -2.0 * near / oz], dim=-1)
    if normalize:
        d_ndc = d_ndc / d_ndc.norm(dim=-1, keepdim=True)
    return o_ndc, d_ndc


def ray_aabb_intersect(origins: Tensor, dirs: Tensor, aabb: Tensor) -> tuple[Tensor, Tensor]:
    """Slab test.  Returns (t_near, t_far) per ray; a ray that misses has t_far <= t_near.

    Directions with a zero component are handled by giving that slab an infinite
    extent (the ray is parallel to it), rather than by dividing by zero.
    """
    tiny = torch.finfo(dirs.dtype).tiny
    safe = torch.where(dirs.abs() < tiny, torch.full_like(dirs, tiny), dirs)
    inv = 1.0 / safe
    t0 = (aabb[0] - origins) * inv
    t1 = (aabb[1] - origins) * inv
    t_min = torch.minimum(t0, t1).amax(dim=-1)
    t_max = torch.maximum(t0, t1).amin(dim=-1)
    return t_min, t_max
