"""The torch-free registry of families and scenes, and the core's @register that obeys it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from moenerf import registry
from moenerf.fields import Field, families, register


def test_families_are_exactly_the_registry_entries():
    found = families()
    assert sorted(found) == registry.family_names() == ["dense", "hash", "tensorf"]
    for name, cls in found.items():
        assert (cls.__module__, cls.__qualname__) == registry.family_target(name) and cls.family == name


def test_register_refuses_a_family_the_registry_does_not_list():
    with pytest.raises(ValueError, match="unknown expert family 'nope'; known: dense, hash, tensorf"):
        register("nope")(type("Nope", (Field,), {}))
    with pytest.raises(ValueError, match="family 'dense' is moenerf.fields.dense_grid:DenseGridField"):
        register("dense")(type("Impostor", (Field,), {}))
    assert families()["dense"].__name__ == "DenseGridField"  # the real one is untouched


def test_the_registry_imports_without_torch():
    code = ("import sys; from moenerf import registry; registry.builtin_scene_doc('diffuse'); "
            "from pipelines.config import known_families; known_families(); "
            "assert 'torch' not in sys.modules, 'torch imported'; print('ok')")
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
