"""The scene-spec schema: parse a YAML scene file (or a mapping) into validated dataclasses.

A scene file has three top-level keys (so that a Hydra config group ``scene``
can hold it as is)::

    name: diffuse          # the scene's name
    kind: simulated        # what the pipelines dispatch on
    simulator:             # what this module reads
      supersample: 3       # s x s subpixel rays per pixel, box filter
      aabb: [[...], [...]] # optional; default: the objects' bounds, padded
      max_layers: 8        # surface crossings followed per ray (semi-transparency)
      cameras: {train: 100, val: 20, test: 50, resolution: 100, camera_angle_x: 0.6911,
                radius: 4.0, elevation: [10, 75], target: [0, 0, 0]}
      lights: {ambient: 0.3, directional: [{direction: [1, -1, 2], intensity: 0.7, color: [1, 1, 1]}],
               point: [{position: [..], intensity: .., color: ..}]}
      materials:
        <name>:            # a material lists the effects it has, and only those are evaluated
          albedo: {color: [r, g, b], texture: {kind: checker|stripes|dots|noise, frequency: 4,
                   color: [r, g, b], softness: 0.1, axis: [0, 0, 1], radius: 0.3, octaves: 1, seed: 0}}
          specular: {strength: 0.5, shininess: 40, color: [1, 1, 1]}
          transparency: {opacity: 0.4, thin_shell: true}
      objects:
        - {shape: sphere|box|torus|cylinder|capsule|disc, material: <name>, <shape parameters>,
           position: [x, y, z], rotation: [rx, ry, rz] (degrees, applied x then y then z), scale: s | [sx, sy, sz]}

World axes follow Blender: z is up.  Texture ``frequency`` is in cycles per
world unit, measured in the object's frame (rotation and translation follow the
object; scale does not stretch the texture).  Every error names the offending
key, e.g. ``simulator.materials.red.specular.shine: unknown key``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class SpecError(ValueError):
    """An invalid scene spec; the message names the key."""


# ----------------------------------------------------------------------------- shapes and defaults

# shape -> {parameter: default}; parameters are in the object's local, unscaled frame.
SHAPE_PARAMS: dict[str, dict[str, Any]] = {
    "sphere": {"radius": 0.5},
    "box": {"size": [1.0, 1.0, 1.0], "rounding": 0.0},
    "torus": {"major_radius": 0.5, "minor_radius": 0.15},
    "cylinder": {"radius": 0.3, "height": 1.0},
    "capsule": {"radius": 0.2, "height": 0.6},
    "disc": {"radius": 1.0},
}
TEXTURE_KINDS = ("checker", "stripes", "dots", "noise")
# The order effects run in: transparency sets the opacity, the others add radiance.
EFFECT_ORDER = ("transparency", "albedo", "specular")

DEFAULT_CAMERAS = {
    "train": 100,
    "val": 20,
    "test": 50,
    "resolution": [100, 100],
    "camera_angle_x": 0.6911112070083618,  # the NeRF-synthetic lego value
    "radius": 4.0,
    "elevation": [10.0, 75.0],
    "target": [0.0, 0.0, 0.0],
}
DEFAULT_LIGHTS = {
    "ambient": 0.3,
    "directional": [{"direction": [1.0, -1.0, 2.0], "intensity": 0.7, "color": [1.0, 1.0, 1.0]}],
    "point": [],
}


# ----------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Texture:
    kind: str
    frequency: float  # cycles per world unit
    color: tuple[float, float, float]  # the second colour, mixed in with the texture's weight
    softness: float = 0.1  # each edge's transition, as a fraction of a period (0 = hard)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)  # stripes
    radius: float = 0.3  # dots, as a fraction of the lattice period
    octaves: int = 1  # noise: octave k has frequency * 2**k
    seed: int = 0  # noise


@dataclass(frozen=True)
class Albedo:
    color: tuple[float, float, float]
    texture: Texture | None = None


@dataclass(frozen=True)
class Specular:
    strength: float = 0.5
    shininess: float = 32.0
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Transparency:
    opacity: float  # at normal incidence
    # A thin shell of constant density: a ray crossing at angle theta to the normal
    # travels 1/|cos theta| as far through it, so it sees 1 - (1 - opacity)^(1/|cos|).
    # That is what a volumetric field can represent exactly.
    thin_shell: bool = True


@dataclass(frozen=True)
class Material:
    name: str
    albedo: Albedo | None = None
    specular: Specular | None = None
    transparency: Transparency | None = None

    @property
    def effects(self) -> tuple[str, ...]:
        """The effects this material declares, in evaluation order."""
        return tuple(name for name in EFFECT_ORDER if getattr(self, name) is not None)


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    shape: str
    params: dict[str, Any]
    material: str
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # degrees, x then y then z
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class DirectionalLight:
    direction: tuple[float, float, float]  # unit, pointing towards the light
    color: tuple[float, float, float]
    intensity: float


@dataclass(frozen=True)
class PointLight:
    position: tuple[float, float, float]
    color: tuple[float, float, float]
    intensity: float  # radiance scale at distance 1 (falls off as 1/d^2)


@dataclass(frozen=True)
class Lights:
    ambient: tuple[float, float, float]
    directional: tuple[DirectionalLight, ...] = ()
    point: tuple[PointLight, ...] = ()


@dataclass(frozen=True)
class CameraRig:
    train: int
    val: int
    test: int
    width: int
    height: int
    camera_angle_x: float
    radius: float
    elevation: tuple[float, float]  # degrees above the xy plane
    target: tuple[float, float, float]

    def count(self, split: str) -> int:
        return int(getattr(self, split))


@dataclass(frozen=True)
class SceneSpec:
    name: str
    objects: tuple[ObjectSpec, ...]
    materials: dict[str, Material]
    lights: Lights
    cameras: CameraRig
    supersample: int = 3
    max_layers: int = 8
    aabb: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    raw: dict = field(default_factory=dict, compare=False)  # the simulator mapping as given


# ----------------------------------------------------------------------------- checkers


def _fail(path: str, message: str) -> SpecError:
    return SpecError(f"{path}: {message}")


def _mapping(value, path: str, allowed: Sequence[str], required: Sequence[str] = ()) -> Mapping:
    if not isinstance(value, Mapping):
        raise _fail(path, f"expected a mapping, got {type(value).__name__}")
    for key in value:
        if key not in allowed:
            raise _fail(f"{path}.{key}", f"unknown key (allowed: {', '.join(allowed)})")
    for key in required:
        if key not in value:
            raise _fail(f"{path}.{key}", "required key is missing")
    return value


def _number(value, path: str, *, low=None, high=None, low_open=False, integer=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(path, f"expected a finite number, got {value!r}")
    if integer and value != int(value):
        raise _fail(path, f"expected an integer, got {value!r}")
    if low is not None and (value <= low if low_open else value < low):
        raise _fail(path, f"must be {'>' if low_open else '>='} {low}, got {value!r}")
    if high is not None and value > high:
        raise _fail(path, f"must be <= {high}, got {value!r}")
    return int(value) if integer else float(value)


def _vector(value, path: str, n: int = 3, **bounds) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != n:
        raise _fail(path, f"expected a list of {n} numbers, got {value!r}")
    return tuple(_number(v, f"{path}[{i}]", **bounds) for i, v in enumerate(value))


def _color(value, path: str) -> tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        v = _number(value, path, low=0.0)
        return (v, v, v)
    return _vector(value, path, 3, low=0.0)


def _unit(value, path: str) -> tuple[float, float, float]:
    v = np.asarray(_vector(value, path), dtype=np.float64)
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise _fail(path, "must be a non-zero vector")
    return tuple(float(x) for x in v / norm)


# ----------------------------------------------------------------------------- parsers


def _texture(value, path: str) -> Texture:
    m = _mapping(value, path, ("kind", "frequency", "color", "softness", "axis", "radius", "octaves", "seed"),
                 ("kind", "frequency", "color"))
    kind = m["kind"]
    if kind not in TEXTURE_KINDS:
        raise _fail(f"{path}.kind", f"unknown texture {kind!r} (known: {', '.join(TEXTURE_KINDS)})")
    return Texture(
        kind=kind,
        frequency=_number(m["frequency"], f"{path}.frequency", low=0.0, low_open=True),
        color=_color(m["color"], f"{path}.color"),
        softness=_number(m.get("softness", 0.1), f"{path}.softness", low=0.0, high=0.5),
        axis=_unit(m.get("axis", [0.0, 0.0, 1.0]), f"{path}.axis"),
        radius=_number(m.get("radius", 0.3), f"{path}.radius", low=0.0, low_open=True, high=0.5),
        octaves=_number(m.get("octaves", 1), f"{path}.octaves", low=1, high=6, integer=True),
        seed=_number(m.get("seed", 0), f"{path}.seed", low=0, integer=True),
    )


def _material(name: str, value, path: str) -> Material:
    m = _mapping(value, path, ("albedo", "specular", "transparency"))
    if not m:
        raise _fail(path, "a material needs at least one effect (albedo, specular, transparency)")
    albedo = specular = transparency = None
    if "albedo" in m:
        a = _mapping(m["albedo"], f"{path}.albedo", ("color", "texture"), ("color",))
        texture = _texture(a["texture"], f"{path}.albedo.texture") if a.get("texture") is not None else None
        albedo = Albedo(color=_color(a["color"], f"{path}.albedo.color"), texture=texture)
    if "specular" in m:
        s = _mapping(m["specular"], f"{path}.specular", ("strength", "shininess", "color"))
        specular = Specular(
            strength=_number(s.get("strength", 0.5), f"{path}.specular.strength", low=0.0),
            shininess=_number(s.get("shininess", 32.0), f"{path}.specular.shininess", low=1.0, high=1e4),
            color=_color(s.get("color", [1.0, 1.0, 1.0]), f"{path}.specular.color"),
        )
    if "transparency" in m:
        t = _mapping(m["transparency"], f"{path}.transparency", ("opacity", "thin_shell"), ("opacity",))
        thin = t.get("thin_shell", True)
        if not isinstance(thin, bool):
            raise _fail(f"{path}.transparency.thin_shell", f"expected true or false, got {thin!r}")
        transparency = Transparency(
            opacity=_number(t["opacity"], f"{path}.transparency.opacity", low=0.0, low_open=True, high=1.0),
            thin_shell=thin,
        )
    return Material(name=name, albedo=albedo, specular=specular, transparency=transparency)


def _shape_params(shape: str, m: Mapping, path: str) -> dict[str, Any]:
    params = {}
    for key, default in SHAPE_PARAMS[shape].items():
        value = m.get(key, default)
        if key == "size":
            params[key] = _vector(value, f"{path}.{key}", low=0.0, low_open=True)
        elif key == "rounding":
            params[key] = _number(value, f"{path}.{key}", low=0.0)
        else:
            params[key] = _number(value, f"{path}.{key}", low=0.0, low_open=True)
    if shape == "box" and params["rounding"] * 2 > min(params["size"]):
        raise _fail(f"{path}.rounding", f"must be at most half the smallest size ({min(params['size']) / 2})")
    if shape == "torus" and params["minor_radius"] >= params["major_radius"]:
        raise _fail(f"{path}.minor_radius", "must be smaller than major_radius (a ring torus)")
    return params


def _object(index: int, value, path: str, materials: Mapping[str, Material]) -> ObjectSpec:
    common = ("name", "shape", "material", "position", "rotation", "scale")
    if not isinstance(value, Mapping):
        raise _fail(path, f"expected a mapping, got {type(value).__name__}")
    shape = value.get("shape")
    if shape not in SHAPE_PARAMS:
        raise _fail(f"{path}.shape", f"unknown or missing shape {shape!r} (known: {', '.join(SHAPE_PARAMS)})")
    m = _mapping(value, path, common + tuple(SHAPE_PARAMS[shape]), ("shape", "material"))
    material = m["material"]
    if material not in materials:
        raise _fail(f"{path}.material", f"unknown material {material!r} (declared: {', '.join(materials)})")
    scale = m.get("scale", 1.0)
    if isinstance(scale, (int, float)) and not isinstance(scale, bool):
        s = _number(scale, f"{path}.scale", low=0.0, low_open=True)
        scale = (s, s, s)
    else:
        scale = _vector(scale, f"{path}.scale", low=0.0, low_open=True)
    return ObjectSpec(
        name=str(m.get("name", f"{shape}_{index}")),
        shape=shape,
        params=_shape_params(shape, m, path),
        material=material,
        position=_vector(m.get("position", [0.0, 0.0, 0.0]), f"{path}.position"),
        rotation=_vector(m.get("rotation", [0.0, 0.0, 0.0]), f"{path}.rotation"),
        scale=scale,
    )


def _lights(value, path: str) -> Lights:
    m = _mapping(value, path, ("ambient", "directional", "point"))
    directional, point = [], []
    for kind, out in (("directional", directional), ("point", point)):
        items = m.get(kind, [])
        if not isinstance(items, Sequence) or isinstance(items, (str, bytes)):
            raise _fail(f"{path}.{kind}", "expected a list of lights")
        for i, item in enumerate(items):
            p = f"{path}.{kind}[{i}]"
            key = "direction" if kind == "directional" else "position"
            light = _mapping(item, p, (key, "color", "intensity"), (key,))
            color = _color(light.get("color", [1.0, 1.0, 1.0]), f"{p}.color")
            intensity = _number(light.get("intensity", 1.0), f"{p}.intensity", low=0.0)
            if kind == "directional":
                out.append(DirectionalLight(_unit(light[key], f"{p}.{key}"), color, intensity))
            else:
                out.append(PointLight(_vector(light[key], f"{p}.{key}"), color, intensity))
    return Lights(ambient=_color(m.get("ambient", 0.0), f"{path}.ambient"),
                  directional=tuple(directional), point=tuple(point))


def _cameras(value, path: str) -> CameraRig:
    m = _mapping(value, path, tuple(DEFAULT_CAMERAS))
    c = {**DEFAULT_CAMERAS, **m}
    res = c["resolution"]
    if isinstance(res, (int, float)) and not isinstance(res, bool):
        width = height = _number(res, f"{path}.resolution", low=1, integer=True)
    else:
        width, height = (int(v) for v in _vector(res, f"{path}.resolution", 2, low=1, integer=True))
    elevation = _vector(c["elevation"], f"{path}.elevation", 2, low=-89.0, high=89.0)
    if elevation[0] > elevation[1]:
        raise _fail(f"{path}.elevation", f"expected [low, high] degrees with low <= high, got {list(elevation)}")
    return CameraRig(
        train=_number(c["train"], f"{path}.train", low=0, integer=True),
        val=_number(c["val"], f"{path}.val", low=0, integer=True),
        test=_number(c["test"], f"{path}.test", low=0, integer=True),
        width=int(width),
        height=int(height),
        camera_angle_x=_number(c["camera_angle_x"], f"{path}.camera_angle_x", low=0.0, low_open=True, high=3.0),
        radius=_number(c["radius"], f"{path}.radius", low=0.0, low_open=True),
        elevation=elevation,
        target=_vector(c["target"], f"{path}.target"),
    )


def _plain(value):
    """Mappings and sequences (e.g. an OmegaConf container) -> dicts and lists."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        return [_plain(v) for v in value]
    return value


def parse_spec(document: Mapping, *, default_name: str = "scene") -> SceneSpec:
    """Validate a scene document (``{name, kind, simulator}``, or a bare simulator mapping)."""
    document = _plain(document)
    if not isinstance(document, dict):
        raise SpecError(f"scene spec: expected a mapping, got {type(document).__name__}")
    if "simulator" in document:
        top = _mapping(document, "scene", ("name", "kind", "simulator", "description"), ("simulator",))
        kind = top.get("kind", "simulated")
        if kind != "simulated":
            raise _fail("kind", f"expected 'simulated' for a simulator spec, got {kind!r}")
        name = str(top.get("name", default_name))
        sim, path = top["simulator"], "simulator"
    else:
        name, sim, path = default_name, document, "simulator"
    allowed = ("objects", "materials", "lights", "cameras", "supersample", "max_layers", "aabb")
    m = _mapping(sim, path, allowed, ("objects", "materials"))
    raw_materials = m["materials"]
    if not isinstance(raw_materials, Mapping) or not raw_materials:
        raise _fail(f"{path}.materials", "expected a mapping of at least one named material")
    materials = {str(k): _material(str(k), v, f"{path}.materials.{k}") for k, v in raw_materials.items()}
    objects_raw = m["objects"]
    if not isinstance(objects_raw, Sequence) or isinstance(objects_raw, (str, bytes)) or not objects_raw:
        raise _fail(f"{path}.objects", "expected a non-empty list of objects")
    objects = tuple(_object(i, o, f"{path}.objects[{i}]", materials) for i, o in enumerate(objects_raw))
    aabb = None
    if m.get("aabb") is not None:
        a = m["aabb"]
        if not isinstance(a, Sequence) or len(a) != 2:
            raise _fail(f"{path}.aabb", "expected [[xmin, ymin, zmin], [xmax, ymax, zmax]]")
        lo, hi = _vector(a[0], f"{path}.aabb[0]"), _vector(a[1], f"{path}.aabb[1]")
        if not all(h > l for l, h in zip(lo, hi)):
            raise _fail(f"{path}.aabb", "the max corner must exceed the min corner")
        aabb = (lo, hi)
    return SceneSpec(
        name=name,
        objects=objects,
        materials=materials,
        lights=_lights(m.get("lights", DEFAULT_LIGHTS), f"{path}.lights"),
        cameras=_cameras(m.get("cameras", {}), f"{path}.cameras"),
        supersample=_number(m.get("supersample", 3), f"{path}.supersample", low=1, high=16, integer=True),
        max_layers=_number(m.get("max_layers", 8), f"{path}.max_layers", low=1, high=64, integer=True),
        aabb=aabb,
        raw=sim,
    )
