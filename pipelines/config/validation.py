"""What composition cannot say: ranges, consistency, and what exists on disk.

OmegaConf rejects unknown keys and wrong types while composing (the schema); :func:`validate`
then builds the core's own configs from the composed values -- so every range the core
states (``TrainConfig.steps >= 1``, ``EvalConfig.split`` one of train/val/test, ...) is
checked here exactly as the trainer checks it -- and checks the rest (k <= M, a dataset
folder exists, a known expert family).  Everything raises :class:`ConfigValidationError`."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from moenerf.config import ConfigError, EvalConfig, MoEConfig, TrainConfig
from pipelines.config.catalog import known_families
from pipelines.config.errors import ConfigValidationError, translate_error
from pipelines.config.schema import CONTROLS, PipelineConf

SCENE_KINDS = ("simulated", "dataset")


_SCALARS = (str, int, float, bool, type(None))


def plain_copy(value: Any) -> Any:
    """A deep copy of JSON-like data (dicts, lists, tuples, scalars) without ``copy.deepcopy``'s
    memo and dispatch (several times faster); any other object is deep-copied."""
    kind = type(value)
    if kind is dict:
        return {k: plain_copy(v) for k, v in value.items()}
    if kind is list:
        return [plain_copy(v) for v in value]
    if kind in _SCALARS:
        return value
    if kind is tuple:
        return tuple(plain_copy(v) for v in value)
    return copy.deepcopy(value)


def validate(cfg: dict, *, schema_checked: bool = False) -> dict:
    """Check a composed config and return a normalised copy: ``moe.top_k`` as a sorted list of
    ints, ``expert.capacity_factors`` as the M factors in use, the dataset path absolute,
    ``workdir`` absolute.  Raises :class:`ConfigValidationError`."""
    cfg = plain_copy(cfg)
    if not schema_checked:  # True: ``cfg`` comes from a config typed by the schema (OmegaConf checked it)
        _check_schema(cfg)
    _validate_scene(cfg)
    moe = cfg["moe"]
    M = moe["num_experts"]
    if M < 1:
        raise ConfigValidationError("moe.num_experts", f"must be >= 1, got {M}")
    ks = moe["top_k"]
    if isinstance(ks, bool) or not isinstance(ks, (int, list, tuple)):
        raise ConfigValidationError("moe.top_k", f"must be an int or a list of ints, got {ks!r}")
    ks = [ks] if isinstance(ks, int) else list(ks)
    for k in ks:
        if isinstance(k, bool) or not isinstance(k, int):
            raise ConfigValidationError("moe.top_k", f"must hold ints, got {k!r}")
        if not 1 <= k <= M:
            raise ConfigValidationError("moe.top_k", f"k={k} is outside 1..M (M={M})")
    moe["top_k"] = sorted(set(ks))
    _check_core(MoEConfig, "moe", {k: v for k, v in moe.items() if k in _fields(MoEConfig) and k not in ("top_k", "ensemble")})
    for stage in ("pretrain", "finetune"):
        _check_core(TrainConfig, f"train.{stage}", cfg["train"][stage])
    _check_core(EvalConfig, "eval", {k: v for k, v in cfg["eval"].items() if k != "experts"})

    expert = cfg["expert"]
    known = known_families()
    if known and expert["family"] not in known:
        raise ConfigValidationError("expert.family", f"unknown expert family {expert['family']!r}; known: {', '.join(known)}")
    factors = expert.get("capacity_factors")
    if factors is None:
        factors = [2.0**i for i in range(M)]
    if len(factors) < M:
        raise ConfigValidationError("expert.capacity_factors", f"lists {len(factors)} factors for M={M} experts")
    factors = [float(f) for f in factors[:M]]
    if any(f <= 0 for f in factors) or any(b <= a for a, b in zip(factors, factors[1:])):
        raise ConfigValidationError("expert.capacity_factors", f"must be positive and increasing, got {factors}")
    expert["capacity_factors"] = factors
    if "aabb" in expert["kwargs"]:
        raise ConfigValidationError("expert.kwargs.aabb", "the scene box is set by train.pretrain.aabb (or found as train.pretrain.box says)")

    if cfg["data"]["background"] not in ("white", "black"):
        raise ConfigValidationError("data.background", f"must be white or black, got {cfg['data']['background']!r}")
    if cfg["data"]["downscale"] < 1:
        raise ConfigValidationError("data.downscale", f"must be >= 1, got {cfg['data']['downscale']}")
    if cfg["threads"] < 0:
        raise ConfigValidationError("threads", f"must be >= 0, got {cfg['threads']}")
    _validate_protocol(cfg)
    cfg["workdir"] = str(Path(cfg["workdir"]).expanduser().resolve())
    return cfg


def _validate_protocol(cfg: dict) -> None:
    controls = list(CONTROLS) if cfg.get("controls") is None else list(cfg["controls"])
    unknown = [c for c in controls if c not in CONTROLS]
    if unknown:
        raise ConfigValidationError("controls", f"unknown control {unknown[0]!r}; known: {', '.join(CONTROLS)}")
    if not cfg.get("baseline", True):  # the older switch: no extended baseline, hence no equal-time run either
        controls = [c for c in controls if c not in ("baseline", "equal_time")]
    if "equal_time" in controls and "baseline" not in controls:
        raise ConfigValidationError("controls", "equal_time continues the baseline's run: list baseline too")
    cfg["controls"] = [c for c in CONTROLS if c in controls]
    if cfg.get("scratch") and cfg["controls"]:
        raise ConfigValidationError("controls", "scratch=true trains the experts inside the mixture, but the controls "
                                                "extend a pretrained expert: set controls=[]")
    if int(cfg.get("jobs") or 1) < 1:
        raise ConfigValidationError("jobs", f"must be >= 1, got {cfg.get('jobs')}")
    every = cfg.get("equal_time_eval_steps")
    if every is not None and every < 1:
        raise ConfigValidationError("equal_time_eval_steps", f"must be >= 1, got {every}")
    seeds = cfg.get("seeds")
    if seeds is not None and (not seeds or len(set(seeds)) != len(seeds)):
        raise ConfigValidationError("seeds", f"must be a non-empty list of distinct seeds, got {seeds}")


def _fields(cls: type) -> set[str]:
    import dataclasses

    return {f.name for f in dataclasses.fields(cls)}


def _check_core(cls: type, prefix: str, values: dict[str, Any]) -> None:
    """Build the core config from the values set (None: the core's default), so its checks run;
    its error names the field under ``prefix``."""
    try:
        cls(**{k: v for k, v in values.items() if v is not None})
    except ConfigError as exc:
        raise ConfigValidationError(f"{prefix}.{exc.field}", exc.reason) from None


def _check_schema(cfg: dict) -> None:
    """Unknown keys and wrong types against the dataclasses, for dicts that did not come through
    Hydra (a JSON request) or that gained keys with ``+key=value``."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    # the simulator spec is free-form (typed Any) and large: checking it here would only cost time
    light = {**cfg, "scene": {**cfg["scene"], "simulator": None}} if isinstance(cfg.get("scene"), dict) else cfg
    try:
        OmegaConf.merge(OmegaConf.structured(PipelineConf), light)
    except OmegaConfBaseException as exc:
        raise translate_error(exc, []) from None


def _validate_scene(cfg: dict) -> None:
    scene = cfg["scene"]
    if scene.get("path"):
        # ``scene.path=DIR`` turns whatever scene was selected into a dataset folder
        if scene["kind"] != "dataset":
            scene.update(kind="dataset", simulator=None, description=None, name=Path(scene["path"]).name or "dataset")
        elif scene["name"] == "folder":
            scene["name"] = Path(scene["path"]).name or "dataset"
    kind = scene["kind"]
    if kind not in SCENE_KINDS:
        raise ConfigValidationError("scene.kind", f"must be one of {', '.join(SCENE_KINDS)}, got {kind!r}")
    if kind == "dataset":
        if not scene.get("path"):
            raise ConfigValidationError("scene.path", "a dataset scene needs scene.path=DIR (a Blender-format folder)")
        path = Path(scene["path"]).expanduser().resolve()
        if not path.is_dir():
            raise ConfigValidationError("scene.path", f"dataset folder {scene['path']!r} does not exist")
        from moenerf.data.formats import DatasetError, detect_format  # torch-free

        try:
            detect_format(path)
        except DatasetError as exc:
            raise ConfigValidationError("scene.path", str(exc)) from None
        scene["path"] = str(path)
        scene["simulator"] = None
    elif scene.get("simulator") is None:
        raise ConfigValidationError("scene.simulator", f"simulated scene {scene['name']!r} has no simulator spec")
