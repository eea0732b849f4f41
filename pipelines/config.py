"""The pipeline's configuration: typed Hydra structured configs, composition and validation.

Pure on purpose: this module imports Hydra and OmegaConf but never torch, mlflow or
``moenerf``'s model code, because the REST API process (torch-free) uses
:func:`compose_config` to validate a request before anything is queued.

Layout of a composed config (``conf/config.yaml`` lists the defaults)::

    scene:    a built-in simulated scene (conf/scene/NAME.yaml: name, kind: simulated, simulator)
              or a dataset folder: ``scene=folder scene.path=DIR`` (``scene.path=DIR`` alone works too)
    data:     how the scene is simulated (resolution, views) and loaded (background, downscale)
    expert:   family + constructor kwargs of the smallest expert + capacity factors (2^i by default)
    moe:      M, the k values, ensemble, lambda and the MoE options
    train:    pretrain / finetune TrainConfig fields
    eval:     EvalConfig fields (+ whether to evaluate each pretrained expert)
    tracking: MLflow store
    workdir, cache, seed, threads, progress, baseline, name, controls, equal_time_eval_steps, seeds, jobs

Validation happens in two places: OmegaConf rejects unknown keys and wrong types while
composing (the schema is the dataclasses below), and :func:`validate` checks what a type
cannot say (k <= M, a dataset folder exists, a known expert family, ...).  Both raise
:class:`ConfigValidationError` naming the field and the reason.
"""

from __future__ import annotations

import copy
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

from omegaconf import MISSING

# Where the config tree lives: the project's ``conf/`` next to this package.  A deployment
# that installs the package elsewhere points MOENERF_CONF_DIR at its copy.
CONF_DIR = Path(os.environ.get("MOENERF_CONF_DIR", Path(__file__).resolve().parents[1] / "conf"))
PRIMARY_CONFIG = "config"
FAMILIES_DIR = Path(__file__).resolve().parents[1] / "moenerf" / "fields"


class ConfigValidationError(ValueError):
    """A request or override that does not describe a valid pipeline.

    ``field``: dotted config path (``moe.top_k``, ``scene``, ``scene.path``) or ``overrides``;
    ``reason``: one line saying what is wrong."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


# ---- the schema ---------------------------------------------------------------------------------
@dataclass
class SceneConf:
    """A built-in simulated scene (``kind: simulated`` with its ``simulator`` spec, free-form and
    checked by the simulator) or a dataset folder in Blender format (``kind: dataset``, ``path``)."""

    name: str = MISSING
    kind: str = "simulated"
    description: Optional[str] = None
    simulator: Any = None
    path: Optional[str] = None


@dataclass
class DataConf:
    """Simulation size (None: the simulator's default) and how the folder is loaded."""

    resolution: Optional[int] = None
    num_train: Optional[int] = None
    num_val: Optional[int] = None
    num_test: Optional[int] = None
    supersample: Optional[int] = None
    background: str = "white"
    downscale: int = 1


@dataclass
class ExpertConf:
    """``kwargs``: constructor arguments of the smallest expert (the scene box is added by the
    pipeline).  Expert i gets ``capacity_factors[i]`` times its parameters via the family's
    ``scale_capacity``; None means 2^i (each ~2x the previous, as in the paper)."""

    family: str = "dense"
    kwargs: Dict[str, Any] = field(default_factory=dict)
    capacity_factors: Optional[List[float]] = None


@dataclass
class MoEConf:
    """``top_k``: one k or a list of k values, each finetuned as its own MoE.  None for an
    option means the core's default (``moenerf.moe.MoEConfig``)."""

    num_experts: int = 3
    top_k: Any = field(default_factory=lambda: [1, 2])
    ensemble: bool = True
    lambda_aux: float = 1e-3
    weights: Any = None
    normalizer: Optional[str] = None
    combine: Optional[str] = None
    renormalize: Optional[bool] = None
    gate: Dict[str, Any] = field(default_factory=dict)
    filter: Dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainStageConf:
    """Fields of ``moenerf.train.TrainConfig``; None keeps the core's default."""

    steps: int = 1000
    batch_rays: Optional[int] = None
    lr_decay: Optional[float] = None
    step_ratio: Optional[float] = None
    skip_threshold: Optional[float] = None
    occupancy_resolution: Optional[int] = None
    occupancy_every: Optional[int] = None
    occupancy_start: Optional[int] = None
    jitter: Optional[bool] = None
    checkpoint_every: Optional[int] = None
    log_every: Optional[int] = None
    seed: Optional[int] = None
    max_seconds: Optional[float] = None


@dataclass
class TrainConf:
    pretrain: TrainStageConf = field(default_factory=TrainStageConf)
    finetune: TrainStageConf = field(default_factory=TrainStageConf)


@dataclass
class EvalConf:
    """Fields of ``moenerf.evaluate.EvalConfig`` (None: core default), plus ``experts``: also
    evaluate each pretrained expert on its own."""

    experts: bool = True
    split: Optional[str] = None
    max_images: Optional[int] = None
    chunk: Optional[int] = None
    write_renders: Optional[bool] = None
    step_ratio: Optional[float] = None
    skip_threshold: Optional[float] = None
    occupancy_resolution: Optional[int] = None
    lpips_weights: Optional[str] = None
    extra_images_views: Optional[int] = None


@dataclass
class TrackingConf:
    """``uri`` None: ``MLFLOW_TRACKING_URI`` if set, else a SQLite store ``<workdir>/mlflow.db``
    with artifacts in ``<workdir>/mlartifacts``."""

    enabled: bool = True
    uri: Optional[str] = None
    experiment: str = "moenerf"
    artifact_location: Optional[str] = None
    log_checkpoints: bool = True


@dataclass
class PipelineConf:
    scene: SceneConf = MISSING
    data: DataConf = field(default_factory=DataConf)
    expert: ExpertConf = MISSING
    moe: MoEConf = MISSING
    train: TrainConf = MISSING
    eval: EvalConf = MISSING
    tracking: TrackingConf = MISSING
    # the work folder: stage outputs, the stage cache index and the default MLflow store
    workdir: str = "outputs"
    cache: bool = True
    baseline: bool = True
    seed: int = 0
    threads: int = 0
    progress: bool = False
    name: Optional[str] = None
    # the single-expert controls trained next to the mixtures (docs/moe.md, "The protocol")
    controls: List[str] = field(default_factory=lambda: ["baseline", "restart", "equal_time"])
    # steps between two validation points of the equal-time control (None: the finetune's steps / 2)
    equal_time_eval_steps: Optional[int] = None
    # repeat the whole pipeline once per seed (``seeds=[0,1,2]``); None: the one ``seed``
    seeds: Optional[List[int]] = None
    # stages run at once on worker processes (1: in this process, one after another)
    jobs: int = 1


CONTROLS = ("baseline", "restart", "equal_time")

SCHEMA_NAME = "pipeline_schema"
DATASET_SCENE_OPTION = "folder"


def register_configs() -> None:
    """Register the schema (the primary config's first default) and the ``scene=folder``
    option.  Idempotent."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name=SCHEMA_NAME, node=PipelineConf)
    cs.store(group="scene", name=DATASET_SCENE_OPTION,
             node=SceneConf(name="folder", kind="dataset", description="a Blender-format dataset folder: set scene.path"))


register_configs()


# ---- composition --------------------------------------------------------------------------------
_COMPOSE_LOCK = threading.Lock()  # Hydra's GlobalHydra is process-wide; the API composes from threads


def compose_config(overrides: list[str] | tuple[str, ...] = (), *, config_dir: str | Path | None = None) -> dict:
    """Compose the pipeline config from CLI-style overrides and validate it.

    Returns the resolved config as a plain dict (normalised: see :func:`validate`).  Raises
    :class:`ConfigValidationError` (``.field``, ``.reason``) for an unknown key, a wrong type,
    an unknown scene or config option, a missing dataset folder, or an inconsistent setting.
    Sweep syntax (``a=1,2``) is rejected here: expand it first with :func:`expand_sweep`."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    overrides = [str(o) for o in overrides]
    _reject_sweeps(overrides)
    conf_dir = str(Path(config_dir or CONF_DIR).resolve())
    # Hydra takes 0.3-1 s to compose a config that holds the scene specs; the API composes the
    # same requests again and again, so the composed (not yet validated) dict is memoised per
    # overrides and state of the config tree.  Validation, which looks at the disk, always runs.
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


_COMPOSED: dict[tuple, dict] = {}
_MEMO_SIZE = 256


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
    import itertools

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


_FULL_KEY = re.compile(r"full_key:\s*(\S+)")
_OVERRIDE_KEY = re.compile(r"override '([^']+)'")
_MISSING_GROUP = re.compile(r"Could not find '([^'/]+)/([^']+)'")
_NOT_IN_DEFAULTS = re.compile(r"Could not override '([^']+)'. No match in the defaults list")
_MISSING_VALUE = re.compile(r"Missing mandatory value: (\S+)")


def translate_error(exc: BaseException, overrides: list[str], config_dir: str | Path | None = None) -> ConfigValidationError:
    """Turn a Hydra/OmegaConf composition error into (field, one-line reason)."""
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


# ---- what composition cannot say ----------------------------------------------------------------
SCENE_KINDS = ("simulated", "dataset")


def validate(cfg: dict) -> dict:
    """Check a composed config and return a normalised copy: ``moe.top_k`` as a sorted list of
    ints, ``expert.capacity_factors`` as the M factors in use, the dataset path absolute,
    ``workdir`` absolute.  Raises :class:`ConfigValidationError`."""
    cfg = copy.deepcopy(cfg)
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
    if moe["lambda_aux"] < 0:
        raise ConfigValidationError("moe.lambda_aux", f"must be >= 0, got {moe['lambda_aux']}")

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
        raise ConfigValidationError("expert.kwargs.aabb", "the scene box comes from the scene; do not set it")

    for stage in ("pretrain", "finetune"):
        steps = cfg["train"][stage]["steps"]
        if steps < 1:
            raise ConfigValidationError(f"train.{stage}.steps", f"must be >= 1, got {steps}")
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
    if int(cfg.get("jobs") or 1) < 1:
        raise ConfigValidationError("jobs", f"must be >= 1, got {cfg.get('jobs')}")
    every = cfg.get("equal_time_eval_steps")
    if every is not None and every < 1:
        raise ConfigValidationError("equal_time_eval_steps", f"must be >= 1, got {every}")
    seeds = cfg.get("seeds")
    if seeds is not None:
        if not seeds or len(set(seeds)) != len(seeds):
            raise ConfigValidationError("seeds", f"must be a non-empty list of distinct seeds, got {seeds}")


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
        if not (path / "transforms_train.json").is_file():
            raise ConfigValidationError("scene.path", f"{scene['path']!r} is not a Blender-format dataset (no transforms_train.json)")
        scene["path"] = str(path)
        scene["simulator"] = None
    elif scene.get("simulator") is None:
        raise ConfigValidationError("scene.simulator", f"simulated scene {scene['name']!r} has no simulator spec")


# ---- what exists ----------------------------------------------------------------------------------
def list_options(group: str, config_dir: str | Path | None = None) -> list[str]:
    """Options of a config group: its YAML files plus the structured ones (``scene=folder``)."""
    root = Path(config_dir or CONF_DIR) / group
    names = sorted(p.stem for p in root.glob("*.yaml")) if root.is_dir() else []
    if group == "scene":
        names.append(DATASET_SCENE_OPTION)
    return names


def list_builtin_scenes(config_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """The built-in simulated scenes: ``[{"name", "option", "description"}]`` from conf/scene/*.yaml."""
    import yaml

    out = []
    for path in sorted((Path(config_dir or CONF_DIR) / "scene").glob("*.yaml")):
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError:
            continue
        if isinstance(doc, dict) and doc.get("kind", "simulated") == "simulated":
            out.append({"option": path.stem, "name": doc.get("name", path.stem), "description": doc.get("description")})
    return out


_REGISTER = re.compile(r"""@register\(\s*["']([^"']+)["']\s*\)""")


def known_families() -> list[str]:
    """Expert families declared in ``moenerf/fields/*.py`` (read from the source, not imported:
    importing would pull torch into the API process).  Empty if the sources are not found."""
    if not FAMILIES_DIR.is_dir():
        return []
    names = set()
    for path in FAMILIES_DIR.glob("*.py"):
        names.update(_REGISTER.findall(path.read_text(errors="replace")))
    return sorted(names)


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}} -> {"a.b": 1}``; lists stay values."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out
