"""The built-in scene specs are package data, found without a repository around the package."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import yaml

from moenerf import registry
from moenerf.data.simulate import builtin_scenes, load_spec, scene_dirs

BUILTIN = {"diffuse", "glossy", "tabletop", "translucent"}
REPO_CONF = Path(__file__).resolve().parents[1] / "conf"


def test_specs_are_read_through_importlib_resources_inside_the_package():
    package = Path(str(importlib.resources.files("moenerf")))
    files = registry.builtin_scene_files()
    assert BUILTIN <= set(files)
    for name in BUILTIN:
        path = Path(str(files[name]))
        assert path.is_relative_to(package) and not path.is_relative_to(REPO_CONF)
        doc = registry.builtin_scene_doc(name)
        assert doc["name"] == name and doc["kind"] == "simulated"
        assert registry.builtin_scene_simulator(name) == doc["simulator"]


def test_the_simulator_finds_the_packaged_specs_and_no_repository_folder(monkeypatch):
    monkeypatch.delenv("MOENERF_SCENE_DIR", raising=False)
    assert all(Path(d).is_relative_to(Path(str(importlib.resources.files("moenerf")))) for d in scene_dirs())
    found = builtin_scenes()
    assert BUILTIN <= set(found)
    for name in BUILTIN:
        assert Path(found[name]) == Path(str(registry.builtin_scene_files()[name]))
        assert load_spec(name).name == name


def test_unknown_builtin_scene_is_named():
    import pytest

    with pytest.raises(ValueError, match="unknown built-in scene 'nope'; built-in: diffuse, forward, glossy, tabletop, translucent"):
        registry.builtin_scene_doc("nope")


def test_conf_scene_options_select_the_packaged_spec_by_name():
    from pipelines.config import compose_config

    for name in BUILTIN:
        # the Hydra option names the packaged spec instead of copying it
        option = yaml.safe_load((REPO_CONF / "scene" / f"{name}.yaml").read_text())
        assert option == {"name": name, "kind": "simulated", "simulator": f"${{moenerf_scene:{name}}}"}
        composed = compose_config([f"scene={name}"])["scene"]
        assert composed["simulator"] == registry.builtin_scene_simulator(name)
