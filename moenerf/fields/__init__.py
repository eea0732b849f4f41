"""Field families.  Each family is one module in this package that defines a
:class:`~moenerf.fields.base.Field` subclass decorated with :func:`register`, and one line
in :data:`moenerf.registry.FAMILIES` (module and class by name, readable without torch by
the layers above); :func:`register` refuses a family the registry does not list there."""

from __future__ import annotations

import importlib
from typing import Any

from moenerf import registry
from moenerf.fields.base import Field

_REGISTRY: dict[str, type[Field]] = {}


def register(name: str):
    def deco(cls: type[Field]) -> type[Field]:
        module, qualname = registry.family_target(name)  # ValueError for a family not listed
        if (cls.__module__, cls.__qualname__) != (module, qualname):
            raise ValueError(
                f"family {name!r} is {module}:{qualname} in moenerf.registry.FAMILIES, "
                f"not {cls.__module__}:{cls.__qualname__}"
            )
        cls.family = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _discover() -> None:
    for name in registry.family_names():
        if name not in _REGISTRY:
            importlib.import_module(registry.family_target(name)[0])


def families() -> dict[str, type[Field]]:
    _discover()
    return dict(_REGISTRY)


def build_field(family: str, **kwargs: Any) -> Field:
    known = families()
    if family not in known:
        raise ValueError(f"unknown expert family {family!r}; known: {', '.join(sorted(known))}")
    return known[family](**kwargs)


__all__ = ["Field", "register", "families", "build_field"]
