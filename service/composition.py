"""Composition of a request's config: ``pipelines.config.compose_config``'s result, fast.

Hydra spends about a second on a composition (the defaults tree, YAML loading, merging the
scene specs), serialised by a process-wide lock; an API that composes every new request
from scratch answers in seconds under load.  Most requests differ only in values
(``seed=3``, ``moe.lambda_aux=1e-3``), not in the config groups they select.  So the
composition is split the way Hydra itself splits it: the config-group choices
(``experiment=tiny``, ``scene=glossy``) build the defaults tree and the merged config --
memoised per set of choices, here -- and the value overrides are then applied to a copy
of that (unresolved, schema-typed) config by Hydra's own
``ConfigLoaderImpl._apply_overrides_to_config``, the step Hydra runs after the merge.  The
result is resolved and validated by ``pipelines.config.validate``, as ``compose_config``
does.  Interpolations (``train.pretrain.seed: ${seed}``) therefore follow a value override
exactly as in a full composition.

That step still deep-copies the OmegaConf tree (~6 ms) and resolves it (~4 ms) per request.
The **plain path** skips both for the common request, plain values set on keys the base
already has (``seed=3``, ``moe.lambda_aux=1e-3``): each base is analysed once (its resolved
plain dict, its leaf nodes, and its interpolations, which must be plain references
``${a.b}`` or the scene resolver, whose value depends on the config files alone), and a
request's values are converted by the very OmegaConf node they would be set on
(``ValueNode.validate_and_convert``: the type check and conversion ``OmegaConf.update``
runs), written into a copy of the resolved dict, and every interpolation that points at
them is re-resolved the way OmegaConf resolves it (converted by the interpolating node's
type).  Anything else -- an added (``+``) or deleted key, a list or dict value, a key the
base lacks, a value the node refuses, an interpolation of another kind -- takes the
OmegaConf step above or the full composition.

Anything unusual (an error on the fast path, a key Hydra would treat differently) falls
back to ``compose_config`` itself, so errors are the pipelines' own messages.
``tests/test_service_composition.py`` checks the paths agree.
"""

from __future__ import annotations

import copy
import re
import threading
from collections import OrderedDict
from concurrent.futures import Future
from pathlib import Path
from typing import Any


_BASES_SIZE = 32
_FALLBACK_LOCK = threading.Lock()
_REF = re.compile(r"^\$\{([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*)\}$")
# resolvers whose value depends only on the config files (part of the base's key): the scene spec
_CONSTANT = re.compile(r"^\$\{moenerf_scene:[A-Za-z0-9_.-]*\}$")
_SCALARS = (str, int, float, bool, type(None))


class _Unsupported(Exception):
    """A base config the plain path cannot stand in for (its requests take the OmegaConf step)."""


class Prepared:
    """A composed base config and what the plain path needs of it: its resolved plain dict
    (None: the plain path is off for this base), its leaf value nodes by dotted key, and the
    leaves that are plain references (``train.pretrain.seed`` -> ``seed``)."""

    def __init__(self, cfg: Any):
        from omegaconf import OmegaConf

        self.cfg = cfg
        self.leaves: dict[str, Any] = {}
        self.refs: dict[str, str] = {}
        self.plain: dict[str, Any] | None = None
        try:
            self._walk(cfg, "", in_list=False)
            for path, target in self.refs.items():
                if target not in self.leaves:
                    raise _Unsupported(f"{path} points at {target}, not at a value")
                seen = {path}
                while target in self.refs:  # a chain of references must end
                    if target in seen:
                        raise _Unsupported(f"{path}: a cycle of references")
                    seen.add(target)
                    target = self.refs[target]
            self.plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        except Exception:  # noqa: BLE001 - the OmegaConf step handles this base, as before
            self.plain = None

    def _walk(self, node: Any, path: str, in_list: bool) -> None:
        from omegaconf import DictConfig, ListConfig

        if node._is_interpolation():
            text = node._value()
            if isinstance(text, str) and _CONSTANT.match(text):
                return  # the scene spec: resolved once with the base, never set by the plain path
            match = _REF.match(text) if isinstance(text, str) else None
            if match is None or in_list or isinstance(node, (DictConfig, ListConfig)):
                raise _Unsupported(f"{path}: interpolation {text!r}")
            self.refs[path] = match.group(1)
            self.leaves[path] = node
            return
        if isinstance(node, DictConfig):
            if node._is_none() or node._is_missing():
                return
            for key in node.keys():
                self._walk(node._get_node(key), f"{path}.{key}" if path else str(key), in_list)
        elif isinstance(node, ListConfig):
            if node._is_none() or node._is_missing():
                return
            for index in range(len(node)):
                self._walk(node._get_node(index), f"{path}[{index}]", True)
        elif not in_list:
            self.leaves[path] = node

    def apply(self, parsed: list[Any]) -> dict[str, Any] | None:
        """The resolved plain config with ``parsed`` (Hydra Override objects) applied, exactly
        as Hydra's override step and OmegaConf's resolution give it; None when one of them is
        not a plain value set on an existing leaf (the caller takes the OmegaConf step).  The
        result shares what it did not change with the base: copy it before changing it."""
        from hydra.core.override_parser.types import OverrideType, ValueType
        from omegaconf import AnyNode
        from omegaconf._utils import ValueKind, get_value_kind

        if self.plain is None:
            return None
        sets: dict[str, Any] = {}
        for o in parsed:
            if o.type not in (OverrideType.CHANGE, OverrideType.FORCE_ADD) or o.value_type is not ValueType.ELEMENT \
                    or o.package is not None:
                return None
            value = o.value()
            if type(value) not in _SCALARS:
                return None
            if isinstance(value, str) and get_value_kind(value, strict_interpolation_validation=True) is not ValueKind.VALUE:
                return None
            node = self.leaves.get(o.key_or_group)
            if node is None or node._get_flag("readonly"):
                return None
            try:
                sets[o.key_or_group] = node.validate_and_convert(value)  # what ValueNode._set_value stores
            except Exception:  # noqa: BLE001 - the full composition words the error
                return None
        # copied along the paths written only, the rest shared with the base: the result goes
        # to validate(), which copies it whole before it normalises anything
        plain = dict(self.plain)
        copied = {id(plain)}

        def put(path: str, value: Any) -> None:
            node = plain
            *parents, last = path.split(".")
            for part in parents:
                child = node[part]
                if id(child) not in copied:
                    child = node[part] = dict(child)
                    copied.add(id(child))
                node = child
            node[last] = value

        for key, value in sets.items():
            put(key, value)
        memo: dict[str, Any] = {}

        def final(path: str) -> Any:
            """The value of leaf ``path`` once the request's values are set."""
            if path in sets:
                return sets[path]
            if path in memo:
                return memo[path]
            target = self.refs.get(path)
            if target is None:
                value = _get(self.plain, path)
            else:
                value = final(target)
                node = self.leaves[path]
                if not isinstance(node, AnyNode):  # OmegaConf converts an interpolation's result by the node's type
                    value = node.validate_and_convert(value)
            memo[path] = value
            return value

        try:
            for path in self.refs:
                if path not in sets:
                    put(path, final(path))
        except Exception:  # noqa: BLE001 - a result the node refuses: the full composition words it
            return None
        return plain


def _get(plain: dict[str, Any], path: str) -> Any:
    for part in path.split("."):
        plain = plain[part]
    return plain




class Composer:
    def __init__(self, conf_dir: Path):
        self.conf_dir = Path(conf_dir).resolve()
        self._bases: OrderedDict[tuple, Prepared] = OrderedDict()
        self._composing: dict[tuple, Future] = {}
        self._lock = threading.Lock()
        self._groups: tuple[tuple, set[str]] | None = None
        # how each composition went: plain path, OmegaConf step, full composition
        self.plain = self.fast = self.slow = 0

    def groups(self, signature: tuple | None = None) -> set[str]:
        """Config groups: the folders of the config tree (and the pipelines' stored ones);
        walked once per ``signature`` (the state of the config files) when one is given."""
        cached = self._groups
        if signature is not None and cached is not None and cached[0] == signature:
            return cached[1]
        found = {p.relative_to(self.conf_dir).as_posix() for p in self.conf_dir.rglob("*") if p.is_dir()}
        found |= {"scene"}
        if signature is not None:
            self._groups = (signature, found)
        return found

    def split(self, overrides: list[str], signature: tuple | None = None) -> tuple[list[str], list[str]]:
        groups = self.groups(signature)
        choice, values = [], []
        for text in overrides:
            key = text.partition("=")[0].strip().lstrip("+~")
            (choice if key.partition("@")[0] in groups else values).append(text)
        return choice, values

    def compose(self, overrides: list[str], signature: tuple) -> dict[str, Any]:
        from pipelines.config import compose_config

        try:
            plain = self._fast(overrides, signature)
        except Exception:  # noqa: BLE001 - the full composition decides, with its own error message
            plain = None
        if plain is None:
            self.slow += 1
            return compose_config(overrides, config_dir=self.conf_dir)
        self.fast += 1
        return plain

    def _fast(self, overrides: list[str], signature: tuple) -> dict[str, Any] | None:
        from hydra._internal.config_loader_impl import ConfigLoaderImpl
        from omegaconf import OmegaConf

        from pipelines.config import validate
        from service.overrides import parse_overrides

        choice, values = self.split(overrides, signature)
        import pipelines.config.compose as pcc

        if hasattr(pcc, "force_free_form"):  # free-form mappings take new keys, as compose_config allows
            values = pcc.force_free_form(values)
        parsed = parse_overrides(values)
        if any(o.is_sweep_override() or o.package is not None or o.is_delete() for o in parsed):
            return None
        prepared = self._base(tuple(choice), signature)
        plain = prepared.apply(parsed)
        if plain is not None:
            result = validate(plain, schema_checked=True)  # no key added: the nodes checked each value
            self.plain += 1
            return result
        cfg = copy.deepcopy(prepared.cfg)
        ConfigLoaderImpl._apply_overrides_to_config(parsed, cfg)
        plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        # the base is typed by the structured schema (``pipeline_schema`` in the defaults), so
        # setting a value already checked its key and type (a wrong one raised above and the
        # full composition answers); the schema merge of validate() would repeat that.  An
        # added key (``+a.b=1``) is not checked by the setting: then validate() merges.
        added = any(o.is_add() or o.is_force_add() for o in parsed)
        return validate(plain, schema_checked=not added)

    def _base(self, choice: tuple[str, ...], signature: tuple) -> Prepared:
        """The composed base of these group choices: composed once, however many requests ask
        for it at once (the first composes, the others wait for its result)."""
        key = (choice, signature)
        with self._lock:
            hit = self._bases.get(key)
            if hit is not None:
                self._bases.move_to_end(key)
                return hit
            pending = self._composing.get(key)
            owner = pending is None
            if owner:
                pending = self._composing[key] = Future()
        if not owner:
            return pending.result()
        try:
            base = Prepared(self._compose_choices(list(choice)))
        except BaseException as exc:
            with self._lock:
                del self._composing[key]
            pending.set_exception(exc)
            raise
        with self._lock:
            del self._composing[key]
            self._bases[key] = base
            while len(self._bases) > _BASES_SIZE:
                self._bases.popitem(last=False)
        pending.set_result(base)
        return base

    def _compose_choices(self, choice: list[str]) -> Any:
        """Hydra's composition of the config-group choices alone (no value override yet)."""
        import pipelines.config as pc
        from hydra import compose, initialize_config_dir
        from hydra.core.global_hydra import GlobalHydra

        # GlobalHydra is process-wide: share the pipelines' composition lock
        import pipelines.config.compose as pcc

        lock = getattr(pcc, "_COMPOSE_LOCK", None) or getattr(pc, "_COMPOSE_LOCK", None) or _FALLBACK_LOCK
        with lock:
            gh = GlobalHydra.instance()
            previous = gh.hydra if gh.is_initialized() else None
            gh.clear()
            try:
                with initialize_config_dir(config_dir=str(self.conf_dir), version_base="1.3", job_name="moenerf"):
                    return compose(config_name=getattr(pc, "PRIMARY_CONFIG", "config"), overrides=choice)
            finally:
                gh.clear()
                if previous is not None:
                    gh.initialize(previous)
