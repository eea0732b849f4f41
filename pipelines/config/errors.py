"""Errors of the pipeline's configuration: :class:`ConfigValidationError` (a field and a
one-line reason) and the translation of Hydra / OmegaConf / core-config errors into it."""

from __future__ import annotations

import re
from pathlib import Path


class ConfigValidationError(ValueError):
    """A request or override that does not describe a valid pipeline.

    ``field``: dotted config path (``moe.top_k``, ``scene``, ``scene.path``) or ``overrides``;
    ``reason``: one line saying what is wrong."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


_FULL_KEY = re.compile(r"full_key:\s*(\S+)")
_OVERRIDE_KEY = re.compile(r"override '([^']+)'")
_MISSING_GROUP = re.compile(r"Could not find '([^'/]+)/([^']+)'")
_NOT_IN_DEFAULTS = re.compile(r"Could not override '([^']+)'. No match in the defaults list")
_MISSING_VALUE = re.compile(r"Missing mandatory value: (\S+)")


def translate_error(exc: BaseException, overrides: list[str], config_dir: str | Path | None = None) -> ConfigValidationError:
    """Turn a Hydra/OmegaConf composition error into (field, one-line reason)."""
    from pipelines.config.catalog import list_options

    text = str(exc)
    for e in _chain(exc):
        full_key = getattr(e, "full_key", None)
        if full_key:
            return ConfigValidationError(str(full_key), _reason(e))
    m = _MISSING_GROUP.search(text)
    if m:
        group, option = m.group(1), m.group(2)
        known = list_options(group, config_dir)
        hint = f"; known: {', '.join(known)}" if known else ""
        what = "scene" if group == "scene" else f"{group} option"
        return ConfigValidationError(group, f"unknown {what} {option!r}{hint}")
    m = _NOT_IN_DEFAULTS.search(text)
    if m:
        return ConfigValidationError(m.group(1), "is not a config group of the pipeline")
    m = _MISSING_VALUE.search(text)
    if m:
        return ConfigValidationError(m.group(1), "is required but has no value")
    m = _FULL_KEY.search(text) or _OVERRIDE_KEY.search(text)
    if m:
        return ConfigValidationError(m.group(1), _reason(exc))
    return ConfigValidationError("overrides", _reason(exc))


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def _reason(exc: BaseException) -> str:
    # OmegaConf messages carry a "full_key: ..." trailer; the first line is the reason
    for e in _chain(exc):
        if getattr(e, "full_key", None):
            msg = getattr(e, "msg", None) or str(e)
            return _one_line(msg)
    return _one_line(str(exc))


def _one_line(text: str) -> str:
    """The informative line of a Hydra/OmegaConf message: without the ``full_key:`` trailers, and
    past Hydra's "Error merging override ..." preamble, which only repeats the override."""
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    lines = [ln for ln in lines if not ln.startswith(("full_key:", "object_type=", "reference_type="))]
    if not lines:
        return "invalid configuration"
    if len(lines) > 1 and lines[0].startswith(("Error merging override", "Could not override")):
        return lines[-1]
    return lines[0]
