"""Composition: CLI-style overrides -> the validated config dict, and sweep expansion.

Thread-safe (Hydra's GlobalHydra is process-wide; the API composes from threads) and
memoised: Hydra takes 0.3-1 s to compose a config that holds the scene specs, and the API
composes the same requests again and again."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

from pipelines.config.catalog import CONF_DIR
from pipelines.config.errors import ConfigValidationError, _one_line, translate_error
from pipelines.config.schema import free_form_paths, register_configs
from pipelines.config.validation import validate

PRIMARY_CONFIG = "config"
_COMPOSE_LOCK = threading.Lock()
_COMPOSED: dict[tuple, dict] = {}
_MEMO_SIZE = 256

register_configs()


def compose_config(overrides: list[str] | tuple[str, ...] = (), *, config_dir: str | Path | None = None) -> dict:
    """Compose the pipeline config from CLI-style overrides and validate it.

    Returns the resolved config as a plain dict (normalised: see :func:`validate`).  Raises
    :class:`ConfigValidationError` (``.field``, ``.reason``) for an unknown key, a wrong type,
    a value outside its range, an unknown scene or config option, a missing dataset folder, or
    an inconsistent setting.  Sweep syntax (``a=1,2``) is rejected here: expand it first with
    :func:`expand_sweep`."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    overrides = [str(o) for o in overrides]
    _reject_sweeps(overrides)
    overrides = force_free_form(overrides)
    conf_dir = str(Path(config_dir or CONF_DIR).resolve())
    # the composed (not yet validated) dict is memoised per overrides and state of the config
    # tree; validation, which looks at the disk, always runs
    memo_key = (tuple(overrides), conf_dir, _tree_signature(conf_dir))
    with _COMPOSE_LOCK:
        plain = _COMPOSED.get(memo_key)
    if plain is not None:
        return validate(plain)
    with _COMPOSE_LOCK:
        gh = GlobalHydra.instance()
        previous = gh.hydra if gh.is_initialized() else None
        gh.clear()
        try:
            with initialize_config_dir(config_dir=conf_dir, version_base="1.3", job_name="moenerf"):
                cfg = compose(config_name=PRIMARY_CONFIG, overrides=overrides)
            plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        except (HydraException, OmegaConfBaseException) as exc:
            raise translate_error(exc, overrides, conf_dir) from None
        finally:
            gh.clear()
            if previous is not None:
                gh.initialize(previous)
        _COMPOSED[memo_key] = plain
        while len(_COMPOSED) > _MEMO_SIZE:
            _COMPOSED.pop(next(iter(_COMPOSED)))
    return validate(plain)


def force_free_form(overrides: list[str]) -> list[str]:
    """``moe.gate.kind=linear`` as ``++moe.gate.kind=linear``: the free-form mappings hold keys
    the schema does not know, which Hydra's struct mode would refuse to add (their consumers
    check them: the gate spec, the expert's constructor)."""
    paths = free_form_paths()
    out = []
    for text in overrides:
        key = text.split("=", 1)[0].strip()
        if "=" in text and not key.startswith(("+", "~")) and any(key == p or key.startswith(p + ".") for p in paths):
            text = "++" + text.lstrip()
        out.append(text)
    return out


def _tree_signature(conf_dir: str) -> tuple:
    return tuple(sorted((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in Path(conf_dir).rglob("*.yaml")))


def _reject_sweeps(overrides: list[str]) -> None:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:  # the parser's own errors carry the bad token
        raise ConfigValidationError("overrides", _one_line(str(exc))) from None
    for o in parsed:
        if o.is_sweep_override():
            raise ConfigValidationError(o.get_key_element(), "is a sweep; expand it with expand_sweep() and compose each point")


def expand_sweep(overrides: list[str] | tuple[str, ...]) -> list[list[str]]:
    """Cartesian expansion of Hydra sweep syntax (``moe.lambda_aux=1e-4,1e-3 moe.num_experts=3,4``)
    into one override list per job, in Hydra's basic-sweeper order (later keys vary fastest)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides([str(o) for o in overrides])
    except Exception as exc:
        raise ConfigValidationError("overrides", _one_line(str(exc))) from None
    axes: list[list[str]] = []
    for o in parsed:
        key = o.get_key_element()
        if o.is_sweep_override():
            axes.append([f"{key}={v}" for v in o.sweep_string_iterator()])
        else:
            axes.append([f"{key}={o.get_value_element_as_str()}"])
    return [list(point) for point in itertools.product(*axes)]
