"""The pipeline's Hydra schema: typed structured configs, one per config group.

The groups that configure a core component are *derived* from the core's dataclasses
(:mod:`moenerf.config`): every field of ``TrainConfig``, ``EvalConfig`` and ``MoEConfig``
is a field of ``train.pretrain`` / ``train.finetune``, ``eval`` and ``moe``, typed as in the
core and ``None`` by default (None: the core's default, and out of the stage's key), so a
field added to the core is settable from ``conf/``, the command line and REST at once.  A
field marked ``runtime`` in the core (``TrainConfig.progress``) is set from the top-level
setting of that name instead.  The pipeline adds its own fields (``moe.num_experts``,
``eval.experts``) and its own defaults where it has them (``moe.top_k`` is a list of k
values, ``moe.ensemble`` says whether the ensemble is trained too).

Layout of a composed config (``conf/config.yaml`` lists the defaults)::

    scene:    a built-in simulated scene (conf/scene/NAME.yaml: name, kind: simulated, simulator)
              or a dataset folder: ``scene=folder scene.path=DIR`` (``scene.path=DIR`` alone works too)
    data:     how the scene is simulated (resolution, views) and loaded (background, downscale)
    expert:   family + constructor kwargs of the smallest expert + capacity factors (2^i by default)
    moe:      M, the k values, ensemble, lambda and the MoE options
    train:    pretrain / finetune TrainConfig fields
    eval:     EvalConfig fields (+ whether to evaluate each pretrained expert)
    tracking: MLflow store
    workdir, cache, seed, threads, progress, baseline, name, controls, equal_time_eval_steps, seeds, jobs, scratch
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING

from moenerf.config import EvalConfig, MoEConfig, TrainConfig, field_type
from pipelines.config.catalog import DATASET_SCENE_OPTION

SCHEMA_NAME = "pipeline_schema"
_SCHEMA_TYPES = {int: int, float: float, bool: bool, str: str, dict: Dict[str, Any], list: List[Any]}


def derived_schema(core: type, name: str, doc: str, *, own: dict[str, tuple[Any, Any]] | None = None,
                   defaults: dict[str, tuple[Any, Any]] | None = None) -> type:
    """A structured-config dataclass with every field of the core dataclass ``core`` (except
    the ``runtime`` ones) as ``Optional[type] = None``; ``defaults`` replaces a field's
    (type, default) with the pipeline's own, ``own`` adds fields the core does not have (first)."""
    specs = []
    for fname, (typ, default) in (own or {}).items():
        specs.append((fname, typ, _default(default)))
    for f in dataclasses.fields(core):
        if f.metadata.get("runtime"):
            continue
        if defaults and f.name in defaults:
            typ, default = defaults[f.name]
            specs.append((f.name, typ, _default(default)))
            continue
        base, _ = field_type(core, f.name)
        specs.append((f.name, Optional[_SCHEMA_TYPES.get(base, Any)], field(default=None)))
    cls = dataclasses.make_dataclass(name, specs)
    cls.__module__ = __name__
    cls.__doc__ = doc
    return cls


def _default(value: Any) -> Any:
    if isinstance(value, (list, dict)):
        return field(default_factory=lambda v=value: type(v)(v))
    return field(default=value)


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


MoEConf = derived_schema(
    MoEConfig, "MoEConf",
    """``moenerf.config.MoEConfig``'s fields (None: the core's default) plus ``num_experts``.
    ``top_k``: one k or a list of k values, each finetuned as its own MoE; ``ensemble``: also
    finetune the ensemble (k = M, G_i = 1/M).""",
    own={"num_experts": (int, 3)},
    defaults={"top_k": (Any, [1, 2]), "ensemble": (bool, True), "lambda_aux": (float, 1e-3),
              "gate": (Dict[str, Any], {}), "filter": (Dict[str, Any], {})})

TrainStageConf = derived_schema(
    TrainConfig, "TrainStageConf", """``moenerf.config.TrainConfig``'s fields; None keeps the core's default.""",
    defaults={"steps": (int, 1000)})


@dataclass
class TrainConf:
    pretrain: TrainStageConf = field(default_factory=TrainStageConf)
    finetune: TrainStageConf = field(default_factory=TrainStageConf)


EvalConf = derived_schema(
    EvalConfig, "EvalConf",
    """``moenerf.config.EvalConfig``'s fields (None: core default), plus ``experts``: also
    evaluate each pretrained expert on its own.""",
    own={"experts": (bool, True)})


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
    # the single-expert controls trained next to the mixtures (docs/moe.md, "The comparison protocol")
    controls: List[str] = field(default_factory=lambda: ["baseline", "restart", "equal_time"])
    # steps between two validation points of the equal-time control (None: the finetune's steps / 2)
    equal_time_eval_steps: Optional[int] = None
    # repeat the whole pipeline once per seed (``seeds=[0,1,2]``); None: the one ``seed``
    seeds: Optional[List[int]] = None
    # stages run at once on worker processes (1: in this process, one after another)
    jobs: int = 1
    # train the experts inside the mixture from their initialisation (no pretraining): the finetune
    # then takes every step the pretrainings would have (M x pretrain.steps + finetune.steps).
    # The paper's Sec. 5 ablation; the controls need pretrained experts, so it takes controls=[]
    scratch: bool = False


CONTROLS = ("baseline", "restart", "equal_time")


# mixture options the plan sets itself (graph.build_plan): the k of each finetune, whether it is
# the ensemble, lambda (0 for the ensemble) and the gate / filter specs
PLANNED_MOE_OPTIONS = ("top_k", "ensemble", "lambda_aux", "gate", "filter")


def moe_stage_options(moe: dict[str, Any], ensemble: bool) -> dict[str, Any]:
    """The other ``MoEConfig`` options set in ``moe`` (None: the core's default, left out of the
    stage's config and key); for the ensemble only those that apply to it (it has no gate)."""
    out = {}
    for f in dataclasses.fields(MoEConfig):
        if f.name in PLANNED_MOE_OPTIONS or (ensemble and not f.metadata.get("ensemble", True)):
            continue
        if moe.get(f.name) is not None:
            out[f.name] = moe[f.name]
    return out


@functools.lru_cache(maxsize=None)  # the schema's classes do not change; validate() asks every time
def free_form_paths(cls: type = None, prefix: str = "") -> tuple[str, ...]:
    """Dotted paths of the schema's free-form mappings (``expert.kwargs``, ``moe.gate``, ...):
    their keys are the consumer's to check, not the schema's."""
    import typing

    cls = cls or PipelineConf
    out: list[str] = []
    for name, hint in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(hint):
            out += free_form_paths(hint, f"{prefix}{name}.")
        elif typing.get_origin(hint) is dict:
            out.append(prefix + name)
    return tuple(out)


_SCENE_SPECS: dict[tuple[str, str], Any] = {}


def _scene_simulator(name: str) -> Any:
    """:func:`moenerf.registry.builtin_scene_simulator`, parsed once per file content: every
    composition resolves the scene's spec, and parsing its YAML (~20 ms) was most of what an
    API submission of a new config cost.  A fresh copy each time (the caller may change it)."""
    import copy

    from moenerf.registry import builtin_scene_files, builtin_scene_simulator

    files = builtin_scene_files()
    text = files[name].read_text(encoding="utf-8") if name in files else ""
    key = (name, text)
    if key not in _SCENE_SPECS:
        if len(_SCENE_SPECS) > 64:  # edited scene files: old contents go
            _SCENE_SPECS.clear()
        _SCENE_SPECS[key] = builtin_scene_simulator(name)  # its errors (unknown scene) as they are
    return copy.deepcopy(_SCENE_SPECS[key])


def register_configs() -> None:
    """Register the schema (the primary config's first default), the ``scene=folder``
    option and the ``${moenerf_scene:NAME}`` resolver through which ``conf/scene/NAME.yaml``
    selects the spec the core ships (:mod:`moenerf.registry`).  Idempotent."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("moenerf_scene", _scene_simulator, replace=True)

    cs = ConfigStore.instance()
    cs.store(name=SCHEMA_NAME, node=PipelineConf)
    cs.store(group="scene", name=DATASET_SCENE_OPTION,
             node=SceneConf(name="folder", kind="dataset", description="a Blender-format dataset folder: set scene.path"))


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
