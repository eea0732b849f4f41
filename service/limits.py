"""What a shared server refuses before it queues anything, beyond what composition checks.

Three passes, each answering :class:`RequestInvalid` (-> 422) naming the field:

- :func:`check_body`, on the raw request (before anything else reads it): nesting depth,
  strings that cannot be stored (a lone surrogate, NUL and other control characters);
- :func:`check_config`, on the composed config: every number finite, every size and count
  within what one worker can run (the caps below), ``expert.kwargs`` keys that the expert
  family declares (``conf/expert/<family>.yaml``), a safe ``tracking.experiment`` name;
- :func:`sweep_size`, on a sweep request: the number of jobs computed from the axes'
  lengths, without expanding anything (a ``range`` axis is measured arithmetically), so a
  grid of 10^9 points is refused at once.

The caps are generous (a paper-scale job is far inside them); they exist so that a typo
(``moe.num_experts=1000000``) is a 422 and not a worker that allocates until it dies.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Iterator
from typing import Any

from service.errors import RequestInvalid

MAX_DEPTH = 12  # the config is at most 4 levels deep; lists of lists in a value add a few
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")

# (pattern on the dotted key, least, most): the first match applies; counts and sizes only.
CAPS: list[tuple[re.Pattern[str], int, int]] = [(re.compile(p), lo, hi) for p, lo, hi in [
    (r"(^|\.)num_experts$", 1, 64),
    (r"(^|\.)top_k$", 1, 64),
    (r"(^|\.)(steps|.*_steps)$", 0, 10_000_000),
    (r"(^|\.).*_every$", 0, 10_000_000),
    (r"(^|\.).*resolution$", 0, 4096),
    (r"(^|\.)(batch_rays|.*_rays|chunk|.*_chunk)$", 0, 1 << 22),
    (r"(^|\.)num_voxels(_init)?$", 0, 1 << 27),  # 512^3
    (r"(^|\.)log2_table_size$", 0, 24),
    (r"(^|\.)(levels|.*_layers|layers|.*_freqs|sh_degree)$", 0, 64),
    (r"(^|\.)(hidden|.*_hidden|.*_components|.*_dim|features_per_level|geo_features|feature_channels)$", 0, 4096),
    (r"(^|\.)(num_train|num_val|num_test|max_images|views|num_views)$", 0, 10_000),
    (r"(^|\.)(samples|.*_samples|num_samples|supersample)$", 0, 4096),
    (r"(^|\.)threads$", 0, 256),
]]
MAX_INT = 1 << 53  # any other integer: what JSON and float64 carry exactly


def _walk(value: Any, path: str, depth: int = 0) -> Iterator[tuple[str, Any]]:
    """(dotted path, leaf) pairs; iterative depth check first, so 400 nested lists cost nothing."""
    stack = [(value, path, depth)]
    while stack:
        item, where, level = stack.pop()
        if level > MAX_DEPTH:
            raise RequestInvalid(where or "body", f"nested more than {MAX_DEPTH} levels deep")
        if isinstance(item, dict):
            for key, sub in item.items():
                yield f"{where}.{key}" if where else str(key), key
                stack.append((sub, f"{where}.{key}" if where else str(key), level + 1))
        elif isinstance(item, (list, tuple)):
            for index, sub in enumerate(item):
                stack.append((sub, f"{where}[{index}]", level + 1))
        else:
            yield where, item


def check_string(text: str, field: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise RequestInvalid(field, "is not valid Unicode text (a lone surrogate)") from None
    if _CONTROL.search(text):
        raise RequestInvalid(field, "contains a control character (NUL, ...)")


def check_body(body: dict[str, Any]) -> None:
    """Depth and string sanitation of a request body, keys included."""
    for where, leaf in _walk(body, ""):
        if isinstance(leaf, str):
            check_string(leaf, where or "body")


@functools.lru_cache(maxsize=4096)
def _cap(key: str) -> tuple[int, int] | None:
    """The (least, most) of the first cap whose pattern matches ``key`` (an index ``[i]`` at
    its end dropped), or None; memoised, config keys are few."""
    key = re.sub(r"\[\d+\]$", "", key)
    for pattern, lo, hi in CAPS:
        if pattern.search(key):
            return lo, hi
    return None


def check_number(key: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise RequestInvalid(key, f"must be a finite number, not {value}")
    cap = _cap(key)
    if cap is not None:
        lo, hi = cap
        if not lo <= value <= hi:
            raise RequestInvalid(key, f"must be between {lo} and {hi} on this server (got {value})")
    elif abs(value) > MAX_INT:
        raise RequestInvalid(key, f"must be at most {MAX_INT:.0e} in magnitude")


def check_override_values(overrides: list[str]) -> None:
    """Caps and finiteness of the values a request sets, before composition (which would
    act on them: ``moe.num_experts=1000000`` overflows the capacity factors)."""
    from service.overrides import parse_overrides

    try:
        parsed = parse_overrides([str(o) for o in overrides])
    except Exception as exc:  # noqa: BLE001 - the parser names the bad token
        raise RequestInvalid("overrides", str(exc).strip().splitlines()[0]) from None
    for item in parsed:
        key = item.key_or_group
        if item.is_sweep_override() or item.value_type is None:
            continue
        for where, leaf in _walk(item.value(), key):
            check_number(where, leaf)


@functools.lru_cache(maxsize=16)
def family_kwargs(family: str) -> set[str] | None:
    """The constructor arguments of an expert family's class (its ``__init__`` signature, less
    ``self`` and the scene box the pipeline adds), or None for a family the core does not list.

    Read from the class's source with :mod:`ast` -- the API imports no torch, and importing
    the family's module would -- so it is the same set :func:`moenerf.fields.expert_options`
    reads from the live signature (``tests/test_service_validation.py`` compares them), and
    an option the constructor takes but ``conf/expert/<family>.yaml`` does not list
    (``sampling_resolution``, ``lr_table`` of the hash family) is allowed.  Read once a
    process, as the stage keys' code version is (``pipelines.code_version``)."""
    from importlib import resources

    from moenerf.registry import FAMILIES, family_target

    if family not in FAMILIES:
        return None
    module, qualname = family_target(family)
    parts = module.split(".")
    source = resources.files(parts[0]).joinpath(*parts[1:-1], parts[-1] + ".py").read_text(encoding="utf-8")
    return _init_arguments(source, qualname)


@functools.lru_cache(maxsize=16)
def _init_arguments(source: str, qualname: str) -> set[str] | None:
    """The ``__init__`` arguments of class ``qualname`` in ``source`` (parsed once per content)."""
    import ast

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ClassDef) and node.name == qualname:
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    a = item.args
                    names = [x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
                    return frozenset(n for n in names if n not in ("self", "aabb"))
    return None


def _set_by_request(key: str, overrides: list[str]) -> bool:
    """Whether one of the request's overrides sets ``key`` (``key=``, ``+key=``, ``++key=``)."""
    return any(str(o).lstrip("+~").split("=", 1)[0] == key for o in overrides)


_SERVER_OWNED = ("hydra", "workdir", "scene.")


def _too_deep(item: Any, level: int) -> bool:
    """Whether something in ``item`` (at nesting ``level``) lies deeper than MAX_DEPTH (the
    recursion stops there, so it is bounded whatever the input)."""
    if level > MAX_DEPTH:
        return True
    if isinstance(item, dict):
        return any(_too_deep(sub, level + 1) for sub in item.values())
    if isinstance(item, (list, tuple)):
        return any(_too_deep(sub, level + 1) for sub in item)
    return False


def _check_leaf(where: str, leaf: Any) -> None:
    """check_config's check of one leaf (or key) of the composed config, not under one of the
    server's own keys (a scene spec's numbers are the scene's)."""
    if isinstance(leaf, str):
        check_string(leaf, where)
    else:
        check_number(where, leaf)


def check_config(cfg: dict[str, Any], overrides: list[str] = ()) -> None:
    """Finite numbers, caps, known expert options and a safe experiment name; ``overrides``
    (what the request set) only word the message of an expert option a preset set."""
    # _walk's traversal (the same order, so the same field is named first), inlined: the
    # generator cost more than the checks on a composed config's ~430 nodes, half of them the
    # scene spec's, which only the depth bound applies to (``quiet``: a path under one of the
    # server's own keys, as every path below it is).  A quiet subtree within the bound holds
    # no refusal, so it is measured, not walked; one beyond it is walked to name the path.
    stack: list[tuple[Any, str, int, bool]] = [(cfg, "", 0, False)]
    while stack:
        item, where, level, quiet = stack.pop()
        if level > MAX_DEPTH:
            raise RequestInvalid(where or "body", f"nested more than {MAX_DEPTH} levels deep")
        if quiet and not _too_deep(item, level):
            continue
        if isinstance(item, dict):
            for key, sub in item.items():
                path = f"{where}.{key}" if where else str(key)
                below = quiet or path.startswith(_SERVER_OWNED)
                if not below:
                    _check_leaf(path, key)
                stack.append((sub, path, level + 1, below))
        elif isinstance(item, (list, tuple)):
            for index, sub in enumerate(item):
                stack.append((sub, f"{where}[{index}]", level + 1, quiet))
        elif not quiet:
            _check_leaf(where, item)
    expert = cfg.get("expert") or {}
    family = str(expert.get("family", ""))
    known = family_kwargs(family)
    if known is not None:
        unknown = sorted(set(expert.get("kwargs") or {}) - known)
        if unknown:
            key = f"expert.kwargs.{unknown[0]}"
            why = f"is not an option of the {family} family"
            if not _set_by_request(key, overrides):
                # experiment=quick expert=hash: the preset sizes dense experts (num_voxels,
                # mlp_hidden), which a hash expert does not take; the job could not run
                presets = [str(o).split("=", 1)[1] for o in overrides if str(o).startswith("experiment=")]
                source = f"experiment={presets[-1]}" if presets else "a preset"
                why += (f" ({source} sets it for another family: choose a preset made for {family} experts "
                        f"or set their options yourself)")
            raise RequestInvalid(key, f"{why}; known: {', '.join(sorted(known))}")
    experiment = ((cfg.get("tracking") or {}).get("experiment"))
    if experiment is not None and not (isinstance(experiment, str) and SAFE_NAME.match(experiment)):
        raise RequestInvalid("tracking.experiment", "must be 1-100 letters, digits, '_', '.', '-', starting with a "
                                                   "letter or digit")


def override_axis_length(override: Any) -> int:
    """How many values a parsed Hydra override takes (1 unless it is a sweep), without expanding it."""
    from hydra.core.override_parser.types import ChoiceSweep, Glob, IntervalSweep, RangeSweep

    key = override.get_key_element()
    value = override.value()
    if isinstance(value, Glob):
        raise RequestInvalid(key, "glob() sweeps are not supported by the service; list the options")
    if not override.is_sweep_override():
        return 1
    if isinstance(value, IntervalSweep):
        raise RequestInvalid(key, "interval() is a range of real numbers, not a list of jobs; use range() or a list")
    if isinstance(value, RangeSweep):
        start, stop, step = value.start, value.stop, value.step
        if not step:
            raise RequestInvalid(key, "range() step must not be 0")
        return max(0, math.ceil((stop - start) / step))
    if isinstance(value, ChoiceSweep):
        return len(value.list)
    raise RequestInvalid(key, "is a kind of sweep the service does not support")


def sweep_size(overrides: list[str], grid: dict[str, list[Any]], cap: int) -> int:
    """Jobs in the sweep: the product of the axes' lengths; 422 above ``cap`` (checked as the
    product grows, so no intermediate number is large either)."""
    from service.overrides import parse_overrides

    total = 1
    for key, values in grid.items():
        total *= len(values) if isinstance(values, list) else 1
        if total > cap:
            raise RequestInvalid("grid", f"more than {cap} jobs (at most {cap} per sweep)")
    try:
        parsed = parse_overrides([str(o) for o in overrides])
    except Exception as exc:  # noqa: BLE001 - the parser names the bad token
        raise RequestInvalid("overrides", str(exc).strip().splitlines()[0]) from None
    for item in parsed:
        total *= override_axis_length(item)
        if total > cap:
            raise RequestInvalid("grid", f"more than {cap} jobs (at most {cap} per sweep)")
    return total
