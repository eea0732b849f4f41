"""Field families.  Each family is one module in this package that defines a
:class:`~moenerf.fields.base.Field` subclass decorated with :func:`register`;
modules are discovered automatically, so a new family touches nothing else."""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

from moenerf.fields.base import Field

_REGISTRY: dict[str, type[Field]] = {}
_NOT_FAMILIES = {"base", "encoding", "checkpoint"}


def register(name: str):
    def deco(cls: type[Field]) -> type[Field]:
        cls.family = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _discover() -> None:
    for info in pkgutil.iter_modules(__path__):
        if info.name not in _NOT_FAMILIES and not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")


def families() -> dict[str, type[Field]]:
    _discover()
    return dict(_REGISTRY)


def build_field(family: str, **kwargs: Any) -> Field:
    known = families()
    if family not in known:
        raise ValueError(f"unknown expert family {family!r}; known: {', '.join(sorted(known))}")
    return known[family](**kwargs)


__all__ = ["Field", "register", "families", "build_field"]
