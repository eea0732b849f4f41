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


def expert_options(family: str) -> dict[str, Any]:
    """The constructor arguments a family takes, with their defaults (read from its signature,
    so a new argument is known the day it is added; ``inspect.Parameter.empty``: required)."""
    import inspect

    known = families()
    if family not in known:
        raise ValueError(f"unknown expert family {family!r}; known: {', '.join(sorted(known))}")
    params = inspect.signature(known[family].__init__).parameters
    return {n: p.default for n, p in params.items() if n != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}


def build_field(family: str, **kwargs: Any) -> Field:
    """A field of ``family``; an argument the family does not take is an error naming it and
    listing the ones it takes (the constructor checks the values)."""
    options = expert_options(family)
    unknown = sorted(set(kwargs) - set(options))
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown argument of the {family!r} expert family; "
                         f"known: {', '.join(k for k in sorted(options) if k != 'aabb')}")
    return families()[family](**kwargs)


__all__ = ["Field", "register", "families", "build_field", "expert_options"]
