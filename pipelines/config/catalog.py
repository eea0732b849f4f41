"""What exists: the config tree's options, the built-in scenes, the expert families."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

# Where the config tree lives: the project's ``conf/`` next to this package.  A deployment
# that installs the package elsewhere points MOENERF_CONF_DIR at its copy.
CONF_DIR = Path(os.environ.get("MOENERF_CONF_DIR", Path(__file__).resolve().parents[2] / "conf"))
DATASET_SCENE_OPTION = "folder"


def list_options(group: str, config_dir: str | Path | None = None) -> list[str]:
    """Options of a config group: its YAML files plus the structured ones (``scene=folder``)."""
    root = Path(config_dir or CONF_DIR) / group
    names = sorted(p.stem for p in root.glob("*.yaml")) if root.is_dir() else []
    if group == "scene":
        names.append(DATASET_SCENE_OPTION)
    return names


def list_builtin_scenes(config_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """The built-in simulated scenes: ``[{"name", "option", "description"}]`` from conf/scene/*.yaml."""
    import yaml

    out = []
    for path in sorted((Path(config_dir or CONF_DIR) / "scene").glob("*.yaml")):
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError:
            continue
        if isinstance(doc, dict) and doc.get("kind", "simulated") == "simulated":
            out.append({"option": path.stem, "name": doc.get("name", path.stem), "description": doc.get("description")})
    return out


def known_families() -> list[str]:
    """The expert families the core ships (:mod:`moenerf.registry`, torch-free)."""
    from moenerf.registry import family_names

    return family_names()
