"""Shading composed from the effects a material declares.

``EFFECTS`` maps an effect name to the function that applies it.  For each
batch of surface hits :func:`shade` looks up, at call time, exactly the
effects the material lists (``Material.effects``) and runs those; an effect a
material does not declare is never evaluated (tests spy on the registry to
prove it).  The effects:

- ``transparency``: the hit's opacity (default 1 = opaque).  With
  ``thin_shell`` it is ``1 - (1 - opacity)^(1/|n.v|)``, the absorption of a thin
  shell of constant density crossed obliquely -- exactly what a volumetric
  field can reproduce.
- ``albedo``: diffuse reflectance (base colour, optionally mixed with a second
  colour by a procedural texture) times the irradiance: ambient plus Lambert
  from each light (``max(n.l, 0)``; ``|n.l|`` on a semi-transparent sheet, lit
  through from either side).  View-independent.
- ``specular``: a Blinn-Phong highlight per light, ``strength * (n.h)^shininess``.
  The only view-dependent effect.

No shadows: lights reach every surface (soft ambient + directional keeps the
ground truth within what a grid field resolves).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from moenerf.data.simulate.spec import Albedo, Lights, Material, Specular, Texture, Transparency

_MIN_COS = 0.05  # grazing limit for the thin-shell path length (a real shell's is finite too)


@dataclass
class ShadeContext:
    """The hits one material shades.  Shapes: points/normals/view/coords [n, 3].

    normals are unit and face the viewer; view points from the surface to the eye;
    coords are the points in the object's own frame (for textures).
    """

    points: np.ndarray
    normals: np.ndarray
    view: np.ndarray
    coords: np.ndarray
    lights: Lights
    # A semi-transparent surface is a thin diffusing sheet: lit from either side
    # (|n.l|), so a point looks the same from outside and, through the sheet, from
    # inside -- view-independent, as a volumetric field's colour would be.
    two_sided: bool = False
    radiance: np.ndarray = field(init=False)  # [n, 3], summed by the effects
    opacity: np.ndarray = field(init=False)  # [n]

    def __post_init__(self):
        self.radiance = np.zeros_like(self.points)
        self.opacity = np.ones(len(self.points))

    def light_directions(self):
        """Yield (unit direction to the light [n, 3] or [3], colour*intensity [n, 3] or [3])."""
        for light in self.lights.directional:
            yield np.asarray(light.direction), np.asarray(light.color) * light.intensity
        for light in self.lights.point:
            offset = np.asarray(light.position) - self.points
            dist2 = np.maximum(np.einsum("pi,pi->p", offset, offset), 1e-12)
            direction = offset / np.sqrt(dist2)[:, None]
            yield direction, (np.asarray(light.color) * light.intensity)[None, :] / dist2[:, None]


# ----------------------------------------------------------------------------- textures


def _smoothstep(lo, hi, x):
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _edge(wave: np.ndarray, softness: float) -> np.ndarray:
    """Square wave from a sine wave: 0/1, each transition spanning ``softness`` of a period."""
    if softness <= 0.0:
        return (wave > 0.0).astype(np.float64)
    e = np.sin(np.pi * softness)
    return _smoothstep(-e, e, wave)


def _hash01(ix, iy, iz, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B185EBCA87)
             ^ iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
             ^ iz.astype(np.uint64) * np.uint64(0x165667B19E3779F9)
             ^ np.uint64(seed) * np.uint64(0x27D4EB2F165667C5))
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth (C2, quintic fade) value noise with unit lattice spacing, in [0, 1]."""
    cell = np.floor(p)
    frac = p - cell
    fade = frac * frac * frac * (frac * (frac * 6.0 - 15.0) + 10.0)
    ci = cell.astype(np.int64)
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = fade[:, 0] if dx else 1.0 - fade[:, 0]
        for dy in (0, 1):
            wy = fade[:, 1] if dy else 1.0 - fade[:, 1]
            for dz in (0, 1):
                wz = fade[:, 2] if dz else 1.0 - fade[:, 2]
                out += wx * wy * wz * _hash01(ci[:, 0] + dx, ci[:, 1] + dy, ci[:, 2] + dz, seed)
    return out


def texture_weight(texture: Texture, coords: np.ndarray) -> np.ndarray:
    """Mix weight in [0, 1] of the texture's colour at object-frame points [n, 3] -> [n]."""
    f = texture.frequency
    if texture.kind == "checker":  # cells of 1/(2f): one dark + one light cell per period
        signs = [2.0 * _edge(np.sin(2.0 * np.pi * f * coords[:, i]), texture.softness) - 1.0 for i in range(3)]
        return 0.5 + 0.5 * signs[0] * signs[1] * signs[2]
    if texture.kind == "stripes":
        return _edge(np.sin(2.0 * np.pi * f * (coords @ np.asarray(texture.axis))), texture.softness)
    if texture.kind == "dots":  # spheres of radius `radius` periods on a cubic lattice of period 1/f
        local = f * coords
        dist = np.linalg.norm(local - np.round(local), axis=-1)
        half = 0.5 * texture.softness
        if half <= 0.0:
            return (dist <= texture.radius).astype(np.float64)
        return 1.0 - _smoothstep(texture.radius - half, texture.radius + half, dist)
    if texture.kind == "noise":  # fBm: octave k at f * 2^k, amplitude 2^-k, normalised to [0, 1]
        total, norm = np.zeros(len(coords)), 0.0
        for k in range(texture.octaves):
            amp = 0.5**k
            total += amp * _value_noise(coords * (f * 2.0**k), texture.seed + k)
            norm += amp
        return total / norm
    raise ValueError(f"unknown texture kind {texture.kind!r}")


# ----------------------------------------------------------------------------- effects


def transparency_effect(ctx: ShadeContext, params: Transparency) -> None:
    if params.thin_shell:
        cos = np.maximum(np.abs(np.einsum("pi,pi->p", ctx.normals, ctx.view)), _MIN_COS)
        ctx.opacity = 1.0 - (1.0 - params.opacity) ** (1.0 / cos)
    else:
        ctx.opacity = np.full(len(ctx.points), params.opacity)


def albedo_effect(ctx: ShadeContext, params: Albedo) -> None:
    base = np.broadcast_to(np.asarray(params.color), ctx.points.shape)
    if params.texture is not None:
        w = texture_weight(params.texture, ctx.coords)[:, None]
        base = base * (1.0 - w) + np.asarray(params.texture.color) * w
    irradiance = np.broadcast_to(np.asarray(ctx.lights.ambient), ctx.points.shape).copy()
    for direction, power in ctx.light_directions():
        cos = np.einsum("pi,pi->p", ctx.normals, np.broadcast_to(direction, ctx.normals.shape))
        cos = np.abs(cos) if ctx.two_sided else np.maximum(cos, 0.0)
        irradiance += cos[:, None] * power
    ctx.radiance = ctx.radiance + base * irradiance


def specular_effect(ctx: ShadeContext, params: Specular) -> None:
    for direction, power in ctx.light_directions():
        direction = np.broadcast_to(direction, ctx.normals.shape)
        half = direction + ctx.view
        half = half / np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
        lit = np.einsum("pi,pi->p", ctx.normals, direction) > 0.0
        cos_h = np.maximum(np.einsum("pi,pi->p", ctx.normals, half), 0.0)
        highlight = np.where(lit, cos_h**params.shininess, 0.0)
        ctx.radiance = ctx.radiance + params.strength * highlight[:, None] * np.asarray(params.color) * power


EFFECTS: dict[str, Callable[[ShadeContext, object], None]] = {
    "transparency": transparency_effect,
    "albedo": albedo_effect,
    "specular": specular_effect,
}


def shade(material: Material, ctx: ShadeContext) -> ShadeContext:
    """Apply exactly the material's declared effects to ``ctx`` (looked up in ``EFFECTS`` now)."""
    ctx.two_sided = material.transparency is not None
    for name in material.effects:
        EFFECTS[name](ctx, getattr(material, name))
    return ctx
