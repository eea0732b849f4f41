"""Request -> Hydra override strings, and the checks on each: what a request may set.

- keys the server owns: ``workdir``, ``cache`` (a redelivered stage relies on it), the
  tracking store, ``hydra.*``, and every path-valued key (``scene.path``,
  ``eval.lpips_weights``) -- datasets are chosen by name, under the data root;
- values that reach outside the request: ``${...}`` interpolations (``${oc.env:...}``
  would copy the server's environment into the job record) and anything path-like;
- a dataset name that is absolute, has ``..``, or resolves (symlinks included) outside
  the data root.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path, PurePosixPath
from typing import Any

from service.errors import RequestInvalid

SERVER_KEYS = ("workdir", "cache", "hydra", "tracking.uri", "tracking.artifact_location", "tracking.enabled",
               "scene.path", "eval.lpips_weights")
SERVER_GROUPS = ("tracking", "hydra")  # config groups a request may not select
_KEY = re.compile(r"^(\+\+|\+)?[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*$")
_BARE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
_DATASET_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
MAX_OVERRIDES = 200
MAX_OVERRIDE_LEN = 500


# ---- structured JSON -> overrides ---------------------------------------------------------------


def render_value(value: Any, field: str) -> str:
    """A JSON value in Hydra's override grammar (strings quoted unless plainly bare)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise RequestInvalid(field, "must be a finite number")
        return repr(value)
    if isinstance(value, str):
        if _BARE.match(value) and value.lower() not in ("null", "true", "false", "nan", "inf"):
            return value
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(value, list):
        return "[" + ",".join(render_value(v, field) for v in value) + "]"
    if isinstance(value, dict):
        items = []
        for k, v in value.items():
            if not isinstance(k, str) or not _BARE.match(k):
                raise RequestInvalid(field, f"key {k!r} is not a plain name")
            items.append(f"{k}:{render_value(v, f'{field}.{k}')}")
        return "{" + ",".join(items) + "}"
    raise RequestInvalid(field, f"unsupported value type {type(value).__name__}")


def config_to_overrides(config: dict[str, Any], prefix: str = "") -> list[str]:
    """``{"moe": {"num_experts": 4}, "scene": "glossy"}`` -> ``["moe.num_experts=4", "scene=glossy"]``."""
    out: list[str] = []
    for key, value in config.items():
        if not isinstance(key, str) or not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", key):
            raise RequestInvalid(f"config.{prefix}{key}", "is not a plain config key")
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.extend(config_to_overrides(value, dotted + "."))
        else:
            out.append(f"{dotted}={render_value(value, dotted)}")
    return out


# ---- checks ---------------------------------------------------------------------------------------


def split_override(text: str, field: str = "overrides") -> tuple[str, str]:
    if not isinstance(text, str):
        raise RequestInvalid(field, "overrides are strings")
    if len(text) > MAX_OVERRIDE_LEN:
        raise RequestInvalid(field, f"override longer than {MAX_OVERRIDE_LEN} characters")
    if text.strip().startswith("~"):
        raise RequestInvalid(text.strip().lstrip("~").partition("=")[0], "deleting config keys is not allowed")
    if "=" not in text:
        raise RequestInvalid(field, f"{text[:80]!r} is not key=value")
    key, _, value = text.partition("=")
    key = key.strip()
    if "/" in key:
        raise RequestInvalid(key, "config group paths are not allowed")
    if not _KEY.match(key):
        raise RequestInvalid(key or field, "is not a valid config key")
    return key.lstrip("+"), value


def check_override(text: str) -> tuple[str, str]:
    key, value = split_override(text)
    for owned in SERVER_KEYS:
        if key == owned or key.startswith(owned + "."):
            hint = "; choose a dataset by name with scene=NAME or the dataset field" if owned == "scene.path" else ""
            raise RequestInvalid(key, f"is set by the server, not by a request{hint}")
    if key in SERVER_GROUPS:
        raise RequestInvalid(key, "is set by the server, not by a request")
    if "${" in value:
        raise RequestInvalid(key, "interpolations (${...}) are not allowed in a request")
    stripped = unquote(value)
    if "/" in stripped or "\\" in stripped or stripped.startswith("~"):
        raise RequestInvalid(key, "path-like values are not allowed; datasets are referenced by name")
    return key, value


def unquote(value: str) -> str:
    """The string a (possibly quoted) override value stands for."""
    v = value.strip()
    if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"":
        return re.sub(r"\\(.)", r"\1", v[1:-1])
    return v


def resolve_dataset(data_root: Path, name: str, field: str = "dataset") -> Path:
    """``name`` -> the dataset folder under ``data_root``; 422 for anything escaping it."""
    if not isinstance(name, str) or not name:
        raise RequestInvalid(field, "must be a non-empty dataset name")
    if name.startswith(("/", "\\", "~")) or re.match(r"^[A-Za-z]:", name):
        raise RequestInvalid(field, "must be a name under the data root, not an absolute path")
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if any(part == ".." for part in parts):
        raise RequestInvalid(field, "must not contain '..'")
    if not parts or not all(_DATASET_PART.match(part) for part in parts):
        raise RequestInvalid(field, "dataset names are letters, digits, '.', '_', '-' (and '/' between folders)")
    root = data_root.resolve()
    target = (root / Path(*parts)).resolve()  # follows symlinks
    if not target.is_relative_to(root) or target == root:
        raise RequestInvalid(field, f"dataset {name!r} resolves outside the data root")
    if not target.is_dir():
        raise RequestInvalid(field, f"unknown dataset {name!r} (no such folder under the data root)")
    from moenerf.data.formats import DatasetError, detect_format  # torch-free: Blender, NSVF or LLFF

    try:
        detect_format(target)
    except DatasetError:
        raise RequestInvalid(field, f"dataset {name!r} is not a dataset folder (Blender, NSVF or LLFF)") from None
    return target


# ---- parsing (Hydra's grammar, memoised) -----------------------------------------------------------

_SIMPLE_OVERRIDE = re.compile(r"^(\+\+|\+)?([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*)=(.+)$")
_INT = re.compile(r"^[+-]?(?:0|[1-9][0-9]*)$")
_FLOAT = re.compile(r"^[+-]?(?:(?:(?:0|[1-9][0-9]*)\.[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|(?:0|[1-9][0-9]*)[eE][+-]?[0-9]+)$")
_ID = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_WORDS = {"true": True, "false": False, "null": None}
_PARSED: dict[str, Any] = {}
_PARSED_SIZE = 4096


def _simple_override(text: str) -> Any:
    """The Override Hydra's parser makes of ``key=value`` with a plain int, float, bool, null or
    bare word as value (what nearly every request sends), built directly: the ANTLR parse is
    ~0.4 ms an override.  Anything else -> None (Hydra's parser decides).
    ``tests/test_service_composition.py`` compares the two on a varied list."""
    from hydra.core.override_parser.types import Override, OverrideType, ValueType

    m = _SIMPLE_OVERRIDE.match(text)
    if m is None:
        return None
    prefix, key, raw = m.groups()
    value: Any
    if _INT.match(raw):
        value = int(raw)
    elif _FLOAT.match(raw):
        value = float(raw)
    elif _ID.match(raw):
        lowered = raw.lower()
        if lowered in _WORDS:
            value = _WORDS[lowered]
        elif lowered in ("inf", "nan"):
            return None
        else:
            value = raw
    else:
        return None
    kind = {None: OverrideType.CHANGE, "+": OverrideType.ADD, "++": OverrideType.FORCE_ADD}[prefix]
    return Override(type=kind, key_or_group=key, value_type=ValueType.ELEMENT, _value=value, package=None,
                    input_line=text)


def parse_overrides(overrides: list[str]) -> list[Any]:
    """Hydra's ``OverridesParser.parse_overrides``, memoised per override string (a request's
    overrides are parsed by several checks, and ``experiment=tiny`` or the server's own
    overrides recur in every request).  The Override objects are shared: read them only.
    Raises what Hydra's parser raises for a bad override."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    out = []
    parser = None
    for text in overrides:
        text = str(text)
        hit = _PARSED.get(text)
        if hit is None:
            hit = _simple_override(text)
            if hit is None:
                parser = parser or OverridesParser.create()
                hit = parser.parse_overrides([text])[0]
            if len(_PARSED) >= _PARSED_SIZE:
                _PARSED.clear()  # a crude bound: misses only cost a parse
            _PARSED[text] = hit
        out.append(hit)
    return out


def reject_sweep_syntax(overrides: list[str]) -> None:
    try:
        parsed = parse_overrides(overrides)
    except Exception as exc:  # noqa: BLE001 - the parser names the bad token
        raise RequestInvalid("overrides", str(exc).strip().splitlines()[0]) from None
    for item in parsed:
        if item.is_sweep_override():
            raise RequestInvalid(item.get_key_element(), "is a sweep (several values); submit it to /sweeps")


def normalise(overrides: list[str]) -> list[str]:
    """One spelling per config: the last override of each key wins (as in Hydra), and keys are
    sorted (Hydra applies config-group choices before values, whatever their order)."""
    last: dict[str, str] = {}
    for text in overrides:
        key = text.partition("=")[0].strip()
        last.pop(key, None)
        last[key] = text.strip()
    return [last[key] for key in sorted(last)]


def fingerprint(kind: str, body: dict[str, Any]) -> str:
    blob = json.dumps({"kind": kind, "body": body}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()
