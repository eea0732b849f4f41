"""The scene simulator: YAML scene specs -> exact ray-cast ground truth in a dataset format.

``simulate("diffuse", out_dir)`` renders a built-in scene; a path to a YAML
file of the same schema (see ``spec``) or a mapping works too.  Built-in
scenes are package data, ``moenerf/data/simulate/scenes/<name>.yaml`` (found
through :mod:`moenerf.registry`, so an installed package has them), plus any
folder named by the environment variable ``MOENERF_SCENE_DIR`` (searched first).
Output is written through the format's writer -- Blender (``write_blender``, with
``aabb``, ``near`` and ``far`` metadata), NSVF (``write_nsvf``: the same cameras, OpenCV
poses, ``bbox.txt``) or LLFF (``write_llff``: a forward-facing rig, images composited on
white, per-view depth bounds of what each view sees; the built-in ``forward`` scene is
made for it: objects spread in depth before a far textured backdrop) -- so loading it exercises the same loader
as a real dataset.  NSVF and LLFF folders also get ``simulator.json`` (the spec and the
settings used).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import json

import numpy as np
import yaml
from threadpoolctl import threadpool_limits

from moenerf import registry
from moenerf.data.blender_writer import write_blender
from moenerf.data.compositing import BACKGROUNDS, composite_rgba
from moenerf.data.llff_writer import write_llff
from moenerf.data.nsvf_writer import write_nsvf
from moenerf.data.simulate.cameras import focal_length, forward_facing_poses, split_poses, view_depth_bounds
from moenerf.data.simulate.render import compile_scene, near_far, render_view
from moenerf.data.simulate.spec import SceneSpec, SpecError, parse_spec

__all__ = ["simulate", "simulated_poses", "load_spec", "builtin_scenes", "scene_dirs", "SceneSpec", "SpecError",
           "SIM_FORMATS"]

SPLITS = ("train", "val", "test")
SIM_FORMATS = ("blender", "nsvf", "llff")
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
SCENE_DIR_ENV = "MOENERF_SCENE_DIR"


def scene_dirs() -> list[Path]:
    """Folders searched for scene YAML files, in order: ``MOENERF_SCENE_DIR``, then the package's."""
    dirs = []
    if os.environ.get(SCENE_DIR_ENV):
        dirs.append(Path(os.environ[SCENE_DIR_ENV]))
    # an installed package is a folder on disk (wheels are unpacked), so the Traversable is a path
    dirs.append(Path(str(registry.scenes_dir())))
    return dirs


def builtin_scenes() -> dict[str, Path]:
    """Name -> YAML path of every simulated scene found in :func:`scene_dirs` (first wins)."""
    found: dict[str, Path] = {}
    for folder in scene_dirs():
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.yaml")):
            try:
                with open(path, encoding="utf-8") as f:
                    doc = yaml.load(f, Loader=_YAML_LOADER)
            except (OSError, yaml.YAMLError):
                continue
            if isinstance(doc, dict) and doc.get("kind") == "simulated" and "simulator" in doc:
                found.setdefault(str(doc.get("name", path.stem)), path)
    return found


def _read_yaml(path: Path) -> SceneSpec:
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.load(f, Loader=_YAML_LOADER)
    except OSError as e:
        raise SpecError(f"{path}: cannot read scene file: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise SpecError(f"{path}: invalid YAML: {' '.join(str(e).split())}") from None
    if not isinstance(doc, Mapping):
        raise SpecError(f"{path}: expected a YAML mapping with a 'simulator' key")
    try:
        return parse_spec(doc, default_name=path.stem)
    except SpecError as e:
        raise SpecError(f"{path}: {e}") from None


def load_spec(source: SceneSpec | Mapping | str | os.PathLike) -> SceneSpec:
    """A validated spec from a spec, a mapping, a built-in scene name or a YAML path."""
    if isinstance(source, SceneSpec):
        return source
    if isinstance(source, Mapping):
        return parse_spec(source)
    path = Path(source)
    if path.suffix.lower() in (".yaml", ".yml") or path.is_file():
        return _read_yaml(path)
    scenes = builtin_scenes()
    if str(source) in scenes:
        return _read_yaml(scenes[str(source)])
    raise SpecError(
        f"unknown scene {str(source)!r}: not a YAML file and not a built-in scene "
        f"(built-in: {', '.join(sorted(scenes)) or 'none found'}; searched {', '.join(map(str, scene_dirs()))})"
    )


def simulate(
    spec_or_name_or_path: SceneSpec | Mapping | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    num_train: int | None = None,
    num_val: int | None = None,
    num_test: int | None = None,
    resolution: int | tuple[int, int] | None = None,
    supersample: int | None = None,
    progress: bool = False,
    format: str = "blender",
    workers: int | None = None,
) -> Path:
    """Render a scene's views into a dataset folder of ``format``; returns ``out_dir``.

    Overrides replace the spec's camera counts, resolution (``N`` or ``(W, H)``)
    and supersampling.  Deterministic: the same spec gives the same bytes.  Blender and
    NSVF get the spec's train/val/test views on its spherical band; LLFF gets
    ``train + val + test`` forward-facing views in one sequence (its loader holds out every 8th
    for testing and the views halfway between for validation) and, as each view's depth bounds,
    the nearest and farthest depth its rays see -- what LLFF's bounds hold, from the scene's
    own surfaces instead of SfM points.

    ``workers``: how many views are rendered at once, in threads (None: the cores this process
    may use).  Each view is rendered on its own, with one BLAS thread, whatever the count: the
    bytes do not depend on it.
    """
    if format not in SIM_FORMATS:
        raise ValueError(f"format must be one of {', '.join(SIM_FORMATS)}, got {format!r}")
    spec = load_spec(spec_or_name_or_path)
    rig = spec.cameras
    overrides = {"train": num_train, "val": num_val, "test": num_test}
    for split, value in overrides.items():
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"num_{split} must be a non-negative integer, got {value!r}")
            rig = replace(rig, **{split: value})
    if resolution is not None:
        width, height = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
        if width < 1 or height < 1:
            raise ValueError(f"resolution must be positive, got {resolution!r}")
        rig = replace(rig, width=int(width), height=int(height))
    samples = spec.supersample if supersample is None else int(supersample)
    if samples < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")

    scene = compile_scene(spec)
    focal = focal_length(rig)
    poses = simulated_poses(rig, format)
    splits = {}
    views = [(split, pose) for split in poses for pose in poses[split]]
    images: dict[str, list[np.ndarray]] = {split: [] for split in poses}
    seen_depths: list[tuple[float, float] | None] = []  # LLFF: each view's visible depth range

    def render(view):
        return render_view(scene, view[1], rig.width, rig.height, focal, samples, with_depth_bounds=format == "llff")

    threads = _render_threads(workers, len(views))
    # numpy's products go to BLAS, whose own threads would compete with the view threads (and,
    # idle, spin on the other core): one BLAS thread per view, the same computation at any count
    with threadpool_limits(1, user_api="blas"), ThreadPoolExecutor(threads) as pool:
        rendered = pool.map(render, views) if threads > 1 else map(render, views)  # in order either way
        if progress:
            from tqdm import tqdm

            rendered = tqdm(rendered, total=len(views), desc=f"simulate {spec.name}", unit="view")
        for (split, _), out in zip(views, rendered):
            if format == "llff":
                image, depths = out
                seen_depths.append(depths)
            else:
                image = out
            images[split].append(image)
    for split in poses:
        stack = np.stack(images[split]) if images[split] else np.zeros((0, rig.height, rig.width, 4), np.float32)
        splits[split] = {"images_rgba": stack, "c2w": poses[split]}
    all_positions = np.concatenate([poses[s][:, :3, 3] for s in poses if len(poses[s])] or [np.zeros((1, 3))])
    near, far = near_far(scene.aabb, all_positions)
    used = {"train": rig.train, "val": rig.val, "test": rig.test, "width": rig.width, "height": rig.height,
            "supersample": samples, "format": format}
    meta = {"simulator": {"name": spec.name, "spec": spec.raw, "used": used}}
    if format == "blender":
        return write_blender(out_dir, splits, rig.camera_angle_x, aabb=scene.aabb, near=near, far=far, extra_meta=meta)
    if format == "nsvf":
        out = write_nsvf(out_dir, splits, focal, rig.width, rig.height, aabb=scene.aabb)
    else:
        views_rgba = splits["views"]
        rgb = np.stack([composite_rgba(v, BACKGROUNDS["white"])[0] for v in views_rgba["images_rgba"]])
        bounds = view_depth_bounds(views_rgba["c2w"], scene.aabb)  # a view that sees nothing keeps the box's
        for i, depths in enumerate(seen_depths):
            if depths is not None:
                bounds[i] = depths
        out = write_llff(out_dir, rgb, views_rgba["c2w"], focal, bounds)
    (Path(out) / "simulator.json").write_text(json.dumps(meta, indent=2) + "\n")
    return Path(out)


def _render_threads(workers: int | None, views: int) -> int:
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return max(1, min(workers, views))


def simulated_poses(rig, format: str = "blender") -> dict[str, np.ndarray]:
    """The simulator's cameras for ``format``: ``{split: [N, 4, 4]}`` OpenGL c2w (Blender, NSVF),
    or ``{"views": ...}`` -- all LLFF views in file order (``rig.train + rig.val + rig.test`` of them)."""
    if format == "llff":
        return {"views": forward_facing_poses(rig, rig.train + rig.val + rig.test)}
    return {split: split_poses(rig, split) for split in SPLITS}
