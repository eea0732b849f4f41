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

Anything unusual (an error on the fast path, a key Hydra would treat differently) falls
back to ``compose_config`` itself, so errors are the pipelines' own messages.
``tests/test_service_composition.py`` checks the two paths agree.
"""

from __future__ import annotations

import copy
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

_BASES_SIZE = 32
_FALLBACK_LOCK = threading.Lock()


class Composer:
    def __init__(self, conf_dir: Path):
        self.conf_dir = Path(conf_dir).resolve()
        self._bases: OrderedDict[tuple, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.fast = self.slow = 0  # how each composition went (the load bench prints them)

    def groups(self) -> set[str]:
        """Config groups: the folders of the config tree (and the pipelines' stored ones)."""
        found = {p.relative_to(self.conf_dir).as_posix() for p in self.conf_dir.rglob("*") if p.is_dir()}
        return found | {"scene"}

    def split(self, overrides: list[str]) -> tuple[list[str], list[str]]:
        groups = self.groups()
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
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from omegaconf import OmegaConf

        from pipelines.config import validate

        choice, values = self.split(overrides)
        import pipelines.config.compose as pcc

        if hasattr(pcc, "force_free_form"):  # free-form mappings take new keys, as compose_config allows
            values = pcc.force_free_form(values)
        parsed = OverridesParser.create().parse_overrides(values)
        if any(o.is_sweep_override() or o.package is not None or o.is_delete() for o in parsed):
            return None
        base = self._base(tuple(choice), signature)
        cfg = copy.deepcopy(base)
        ConfigLoaderImpl._apply_overrides_to_config(parsed, cfg)
        plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        # the base is typed by the structured schema (``pipeline_schema`` in the defaults), so
        # setting a value already checked its key and type (a wrong one raised above and the
        # full composition answers); the schema merge of validate() would repeat that.  An
        # added key (``+a.b=1``) is not checked by the setting: then validate() merges.
        added = any(o.is_add() or o.is_force_add() for o in parsed)
        return validate(plain, schema_checked=not added)

    def _base(self, choice: tuple[str, ...], signature: tuple) -> Any:
        key = (choice, signature)
        with self._lock:
            hit = self._bases.get(key)
            if hit is not None:
                self._bases.move_to_end(key)
                return hit
        base = self._compose_choices(list(choice))
        with self._lock:
            self._bases[key] = base
            while len(self._bases) > _BASES_SIZE:
                self._bases.popitem(last=False)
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
