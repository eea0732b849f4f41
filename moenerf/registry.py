"""What the core ships, readable without importing torch: the expert families and the
built-in simulated scenes.

The layers above (``pipelines`` validating a config in the API process, ``service`` listing
scenes) import this module, never the torch-heavy ones, to learn what exists.  The core
uses the same tables: :func:`moenerf.fields.register` refuses a family that is not listed
here, and :func:`moenerf.data.simulate.builtin_scenes` reads the scene files found here.

Adding a family: write its module under ``moenerf/fields/``, decorate the class with
``@register("name")`` and add ``"name": "moenerf.fields.module:Class"`` to :data:`FAMILIES`.
The paths are plain string literals on purpose: the stage-key hash of ``pipelines``
follows dotted module paths written in the sources it walks, so a family listed here is
part of every stage's code version.

Built-in scenes are package data, ``moenerf/data/simulate/scenes/<name>.yaml`` (declared in
``pyproject.toml``), found through :mod:`importlib.resources` so an installed package has
them wherever it lives.  Reaching them does not import ``moenerf.data``: ``files("moenerf")``
only imports this torch-free top-level package, and joining a path imports nothing.
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable
from typing import Any

FAMILIES: dict[str, str] = {
    "dense": "moenerf.fields.dense_grid:DenseGridField",
    "tensorf": "moenerf.fields.tensorf:TensoRFField",
    "hash": "moenerf.fields.hash_grid:HashGridField",
}

SCENES_PACKAGE_DIR = ("data", "simulate", "scenes")


def family_names() -> list[str]:
    """The expert families the core ships, sorted."""
    return sorted(FAMILIES)


def family_target(name: str) -> tuple[str, str]:
    """(module, class name) of family ``name``; ValueError naming the known ones otherwise."""
    if name not in FAMILIES:
        raise ValueError(f"unknown expert family {name!r}; known: {', '.join(family_names())}")
    module, _, cls = FAMILIES[name].partition(":")
    return module, cls


def scenes_dir() -> Traversable:
    """The folder of the packaged scene specs."""
    return resources.files("moenerf").joinpath(*SCENES_PACKAGE_DIR)


def builtin_scene_files() -> dict[str, Traversable]:
    """Scene name (the file's stem) -> its packaged YAML file, sorted by name."""
    folder = scenes_dir()
    if not folder.is_dir():
        return {}
    files = [f for f in folder.iterdir() if f.is_file() and f.name.endswith(".yaml")]
    return {f.name[: -len(".yaml")]: f for f in sorted(files, key=lambda f: f.name)}


def builtin_scene_doc(name: str) -> dict[str, Any]:
    """The packaged spec of scene ``name`` as a plain mapping (``name``, ``kind``, ``simulator``)."""
    import yaml

    files = builtin_scene_files()
    if name not in files:
        raise ValueError(f"unknown built-in scene {name!r}; built-in: {', '.join(files) or 'none'}")
    doc = yaml.safe_load(files[name].read_text(encoding="utf-8"))
    if not isinstance(doc, dict) or "simulator" not in doc:
        raise ValueError(f"built-in scene {name!r}: the packaged file has no 'simulator' mapping")
    return doc


def builtin_scene_simulator(name: str) -> dict[str, Any]:
    """The ``simulator`` block of built-in scene ``name`` (what ``conf/scene/<name>.yaml`` selects)."""
    return builtin_scene_doc(name)["simulator"]
