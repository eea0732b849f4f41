"""Ground truth by exact ray casting, front-to-back compositing and supersampling.

A ray collects every surface crossing of every object (``geometry``), sorted by
distance, and composites them front to back: crossing i adds
``T_i * opacity_i * colour_i`` and leaves ``T_{i+1} = T_i (1 - opacity_i)``.
An opaque crossing ends the ray; a semi-transparent one lets it go on to the
next crossing (up to ``max_layers``).  The pixel's alpha is ``1 - T`` =
``1 - prod(1 - opacity_i)``; nothing behind the last crossing (the transparent
background) adds colour.

Supersampling: ``s x s`` rays per pixel on a regular subpixel grid (the
centres of an ``s``-times finer image), averaged with a box filter in
premultiplied colour, then un-premultiplied: the result is straight-alpha RGBA
that composites onto any background exactly like the supersampled image would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moenerf.data.simulate import shading
from moenerf.data.simulate.geometry import Body, make_body, slab_interval
from moenerf.data.simulate.spec import Lights, Material, SceneSpec

_CHUNK_RAYS = 1 << 17
_AABB_PADDING = 0.05  # world units around the objects' bounds


@dataclass
class CompiledScene:
    bodies: list[Body]
    materials: dict[str, Material]
    lights: Lights
    max_layers: int
    aabb: np.ndarray  # [2, 3]


@dataclass
class TraceResult:
    """Per ray: premultiplied colour [P, 3], alpha [P], first-crossing t [P] (inf: miss), its body [P] (-1),
    and the t of the last crossing that still adds colour [P] (inf: miss) -- the farthest visible surface."""

    premultiplied: np.ndarray
    alpha: np.ndarray
    first_t: np.ndarray
    first_body: np.ndarray
    last_t: np.ndarray


def compile_scene(spec: SceneSpec) -> CompiledScene:
    bodies = [make_body(obj) for obj in spec.objects]
    if spec.aabb is not None:
        aabb = np.asarray(spec.aabb, dtype=np.float64)
    else:
        lo = np.min([b.world_bounds[0] for b in bodies], axis=0) - _AABB_PADDING
        hi = np.max([b.world_bounds[1] for b in bodies], axis=0) + _AABB_PADDING
        aabb = np.stack([lo, hi])
    return CompiledScene(bodies, dict(spec.materials), spec.lights, spec.max_layers, aabb)


def _all_crossings(scene: CompiledScene, origins, dirs) -> tuple[np.ndarray, np.ndarray]:
    """Every crossing of every body: t [P, K] and the body index of each column [K]."""
    columns, owners = [], []
    for index, body in enumerate(scene.bodies):
        k = body.primitive.max_crossings
        t = np.full((len(origins), k), np.inf)
        tn, tf = slab_interval(origins, dirs, *body.world_bounds)
        rows = np.nonzero((tn <= tf) & (tf > 0.0))[0]  # only rays that reach the body's box
        if rows.size:
            t[rows] = body.crossings(origins[rows], dirs[rows])
        columns.append(t)
        owners.append(np.full(k, index))
    return np.concatenate(columns, axis=1), np.concatenate(owners)


def trace(scene: CompiledScene, origins: np.ndarray, dirs: np.ndarray) -> TraceResult:
    """Shade rays: origins, dirs [P, 3] world (dirs unit).  See the module docstring."""
    origins = np.asarray(origins, dtype=np.float64)
    dirs = np.asarray(dirs, dtype=np.float64)
    count = len(origins)
    colour = np.zeros((count, 3))
    transmittance = np.ones(count)
    first_t = np.full(count, np.inf)
    first_body = np.full(count, -1)
    last_t = np.full(count, np.inf)
    # Only rays that reach some body's box do any work (most background rays do not).
    lo = np.min([b.world_bounds[0] for b in scene.bodies], axis=0)
    hi = np.max([b.world_bounds[1] for b in scene.bodies], axis=0)
    tn, tf = slab_interval(origins, dirs, lo, hi)
    rows = np.nonzero((tn <= tf) & (tf > 0.0))[0]
    if rows.size:
        c, a, t, b, last = _trace_hitting(scene, origins[rows], dirs[rows])
        colour[rows], transmittance[rows], first_t[rows], first_body[rows], last_t[rows] = c, a, t, b, last
    return TraceResult(colour, 1.0 - transmittance, first_t, first_body, last_t)


def _trace_hitting(scene: CompiledScene, origins, dirs):
    count = len(origins)
    t_all, owners = _all_crossings(scene, origins, dirs)
    layers = min(scene.max_layers, t_all.shape[1])
    order = np.argsort(t_all, axis=1, kind="stable")[:, :layers]
    t_sorted = np.take_along_axis(t_all, order, axis=1)
    body_sorted = owners[order]
    colour = np.zeros((count, 3))
    transmittance = np.ones(count)
    last = np.full(count, np.inf)
    for layer in range(layers):
        t = t_sorted[:, layer]
        live = np.isfinite(t) & (transmittance > 0.0)
        if not live.any():
            break
        last[live] = t[live]
        for index, body in enumerate(scene.bodies):
            rows = np.nonzero(live & (body_sorted[:, layer] == index))[0]
            if rows.size == 0:
                continue
            d = dirs[rows]
            points = origins[rows] + t[rows, None] * d
            normals = body.normal(points)
            facing = np.where((np.einsum("pi,pi->p", normals, d) > 0.0)[:, None], -normals, normals)
            ctx = shading.ShadeContext(points=points, normals=facing, view=-d,
                                       coords=body.frame_coordinates(points), lights=scene.lights)
            shading.shade(scene.materials[body.material], ctx)
            weight = transmittance[rows] * ctx.opacity
            colour[rows] += weight[:, None] * np.clip(ctx.radiance, 0.0, 1.0)
            transmittance[rows] *= 1.0 - ctx.opacity
    first = t_sorted[:, 0]
    return colour, transmittance, first, np.where(np.isfinite(first), body_sorted[:, 0], -1), last


def camera_rays(c2w: np.ndarray, width: int, height: int, focal: float) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixel centres (OpenGL camera, as ``moenerf.cameras``): origins, unit dirs [H*W, 3]."""
    j, i = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    cam = np.stack([(i - 0.5 * width) / focal, -(j - 0.5 * height) / focal, -np.ones_like(i)], axis=-1)
    dirs = cam.reshape(-1, 3) @ np.asarray(c2w)[:3, :3].T
    dirs /= np.sqrt(np.einsum("pi,pi->p", dirs, dirs))[:, None]
    origins = np.broadcast_to(np.asarray(c2w)[:3, 3], dirs.shape).copy()
    return origins, dirs


def render_view(scene: CompiledScene, c2w: np.ndarray, width: int, height: int, focal: float,
                supersample: int = 1, with_depth_bounds: bool = False):
    """One view as straight-alpha RGBA [H, W, 4] float32 (box-filtered ``s x s`` subpixel rays).

    ``with_depth_bounds``: also return the view's (nearest, farthest) visible depth along the
    optical axis over all its subpixel rays -- the first crossing nearest the camera and the
    farthest crossing that still adds colour -- or None when no ray hits anything."""
    s = int(supersample)
    origins, dirs = camera_rays(c2w, width * s, height * s, focal * s)
    premult = np.empty((len(origins), 3))
    alpha = np.empty(len(origins))
    first = np.empty(len(origins))
    last = np.empty(len(origins))
    for start in range(0, len(origins), _CHUNK_RAYS):
        part = slice(start, start + _CHUNK_RAYS)
        result = trace(scene, origins[part], dirs[part])
        premult[part], alpha[part] = result.premultiplied, result.alpha
        first[part], last[part] = result.first_t, result.last_t
    premult = premult.reshape(height, s, width, s, 3).mean(axis=(1, 3))
    alpha = alpha.reshape(height, s, width, s).mean(axis=(1, 3))
    straight = np.where(alpha[..., None] > 0.0, premult / np.maximum(alpha[..., None], 1e-12), 0.0)
    rgba = np.concatenate([np.clip(straight, 0.0, 1.0), alpha[..., None]], axis=-1).astype(np.float32)
    if not with_depth_bounds:
        return rgba
    hit = np.isfinite(first)
    if not hit.any():
        return rgba, None
    depth_per_t = dirs @ -np.asarray(c2w)[:3, 2]  # unit dirs: depth gained per unit of t
    return rgba, (float((first * depth_per_t)[hit].min()), float((last * depth_per_t)[hit].max()))


def near_far(aabb: np.ndarray, camera_positions: np.ndarray) -> tuple[float, float]:
    """Ray-depth bounds enclosing the box from every camera (a sphere around the box, conservative)."""
    centre = 0.5 * (aabb[0] + aabb[1])
    radius = 0.5 * float(np.linalg.norm(aabb[1] - aabb[0]))
    dist = np.linalg.norm(np.asarray(camera_positions) - centre, axis=-1)
    near = max(float(dist.min()) - radius, 0.05)
    return near, float(dist.max()) + radius
