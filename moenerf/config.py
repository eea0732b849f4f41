"""The core's configuration: one dataclass per component, torch-free.

:class:`TrainConfig` (the optimisation loop), :class:`EvalConfig` (evaluation and
``results.json``) and :class:`MoEConfig` (the mixture) are the single source of truth for
their fields: the torch modules import them from here (``moenerf.train.TrainConfig`` etc.
stay importable), the pipelines derive their Hydra schema from them, and the command line
derives its ``--train-set`` / ``--eval-set`` / ``--moe-set`` keys and their help from them.
A field added here is settable everywhere the day it is added.

Each field states its allowed values in its metadata (:func:`option`): a type, an optional
range and an optional list of choices.  Construction checks them (``__post_init__``), so a
config that exists is a valid one, and the error is a :class:`ConfigError` naming the field
and the allowed range in one line.  Front ends re-label ``field`` with their own spelling
(``--steps``, ``train.pretrain.steps``).

Pure on purpose: this module imports nothing heavier than the standard library, because the
REST API process (which never loads torch) validates requests with it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Optional, Union

# choices of the mixture's options; the modules that implement them keep their own tuples
# (moenerf.moe.losses / router), and a test checks the two agree
MOE_WEIGHT_SCHEMES = ("paper", "authors", "uniform")
MOE_NORMALIZERS = ("batch", "k_batch")
MOE_COMBINE_MODES = ("density", "alpha")
EVAL_SPLITS = ("train", "val", "test")
# how a field's scene box is found (moenerf.scenebox): the training views' visual hull, the
# data folder's own box, or the cube around what the training cameras frame
BOX_MODES = ("carve", "data", "cube")


class ConfigError(ValueError):
    """A config value outside what its field allows.  ``field``: the field's name (or dotted
    path); ``reason``: one line, e.g. "must be an integer >= 1, got 0"."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


def option(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, doc: str = "",
           ge: float | None = None, gt: float | None = None, le: float | None = None, lt: float | None = None,
           choices: Sequence[Any] | None = None, ensemble: bool = True, runtime: str | None = None) -> Any:
    """A dataclass field with its allowed values.

    ``ge`` / ``gt`` / ``le`` / ``lt``: bounds; ``choices``: the allowed values; ``doc``: one
    line for ``--help``.  Two flags for the pipelines: ``ensemble=False`` marks a mixture
    option that does not apply to the ensemble (it has no gate); ``runtime`` names the
    top-level pipeline setting that sets the field (it is then not part of a stage's config)."""
    meta = {"doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": tuple(choices) if choices else None,
            "ensemble": ensemble, "runtime": runtime}
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


# ---- checking ------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _type_hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints`` of a config class, once: it compiles every string annotation
    anew on each call, and a config check asks for each field's type."""
    return typing.get_type_hints(cls)


@functools.lru_cache(maxsize=None)
def _fields_by_name(cls: type) -> dict[str, dataclasses.Field]:
    """A config class's fields by name, once (``check_fields`` looks up each field's metadata)."""
    return {f.name: f for f in fields(cls)}


@functools.lru_cache(maxsize=None)
def field_type(cls: type, name: str) -> tuple[type, bool]:
    """(base type, whether None is allowed) of a config field: ``int | None`` -> (int, True)."""
    hint = _type_hints(cls)[name]
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else Any), True
    return (typing.get_origin(hint) or hint), False


def describe(cls: type, name: str) -> str:
    """What a field allows, in words: "an integer >= 1", "a number in (0, 1]", "one of a, b"."""
    f = _fields_by_name(cls)[name]
    meta = f.metadata
    base, nullable = field_type(cls, name)
    if meta.get("choices"):
        text = "one of " + ", ".join(str(c) for c in meta["choices"])
    else:
        text = {int: "an integer", float: "a number", bool: "true or false", str: "a string",
                dict: "a mapping", list: "a list"}.get(base, "a value")
        lo = ("[", meta["ge"]) if meta.get("ge") is not None else ("(", meta["gt"]) if meta.get("gt") is not None else None
        hi = ("]", meta["le"]) if meta.get("le") is not None else (")", meta["lt"]) if meta.get("lt") is not None else None
        if lo and hi:
            text += f" in {lo[0]}{_num(lo[1])}, {_num(hi[1])}{hi[0]}"
        elif lo:
            text += f" {'>=' if lo[0] == '[' else '>'} {_num(lo[1])}"
        elif hi:
            text += f" {'<=' if hi[0] == ']' else '<'} {_num(hi[1])}"
    return text + (" (or null)" if nullable else "")


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else repr(v)


def check_value(cls: type, name: str, value: Any) -> Any:
    """``value`` checked against field ``name`` of ``cls``; returns it normalised (an int
    given for a float field becomes a float).  Raises :class:`ConfigError`."""
    f = _fields_by_name(cls)[name]
    meta = f.metadata
    base, nullable = field_type(cls, name)

    def bad() -> ConfigError:
        return ConfigError(name, f"must be {describe(cls, name)}, got {value!r}")

    if value is None:
        if nullable:
            return None
        raise bad()
    if base is bool:
        if not isinstance(value, bool):
            raise bad()
    elif base is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
    elif base is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        value = float(value)
        if not math.isfinite(value):
            raise bad()
    elif base is str:
        if not isinstance(value, str):
            raise bad()
    elif base is dict:
        if not isinstance(value, Mapping):
            raise bad()
        value = _plain(value)
    elif base is list:
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise bad()
        value = _plain(value)
    if meta.get("choices") and value not in meta["choices"]:
        raise bad()
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if (meta.get("ge") is not None and not value >= meta["ge"]) or (meta.get("gt") is not None and not value > meta["gt"]) \
                or (meta.get("le") is not None and not value <= meta["le"]) or (meta.get("lt") is not None and not value < meta["lt"]):
            raise bad()
    return value


def check_fields(obj: Any) -> None:
    """Check (and normalise in place) every field of a config dataclass instance."""
    for f in fields(obj):
        object.__setattr__(obj, f.name, check_value(type(obj), f.name, getattr(obj, f.name)))


def from_mapping(cls: type, values: Mapping[str, Any] | None, what: str) -> Any:
    """``cls(**values)`` with an unknown key reported by name, with the known ones.  A None
    value keeps the field's default (a config file's null)."""
    values = dict(values or {})
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(unknown[0], f"unknown {what} option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return cls(**{k: v for k, v in values.items() if v is not None})


def check_aabb(name: str, value: Any) -> list[list[float]]:
    """A scene box ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` (or 6 numbers) of finite numbers
    with max > min, as nested lists; :class:`ConfigError` naming ``name`` otherwise."""
    flat = _plain(value)
    if isinstance(flat, list) and len(flat) == 2 and all(isinstance(c, list) for c in flat):
        flat = [*flat[0], *flat[1]]
    ok = (isinstance(flat, list) and len(flat) == 6
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in flat))
    if not ok:
        raise ConfigError(name, f"must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] of finite numbers, got {value!r}")
    lo, hi = [float(v) for v in flat[:3]], [float(v) for v in flat[3:]]
    if not all(b > a for a, b in zip(lo, hi)):
        raise ConfigError(name, f"the max corner must exceed the min corner on every axis, got {[lo, hi]}")
    return [lo, hi]


def _plain(value: Any) -> Any:
    """Nested mappings / sequences (e.g. OmegaConf's) as plain dicts and lists."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        return [_plain(v) for v in value]
    return value


# ---- the components ------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    """steps: optimisation steps; batch_rays: rays per step; lr_decay: the factor every group's
    learning rate is multiplied by over the whole run (exponential); step_ratio: sample step in
    voxels of the field's finest grid; skip_threshold: see RenderSettings; occupancy_every /
    occupancy_start: refresh period / first refresh of the empty-space grid (0 disables);
    checkpoint_every: period of resumable checkpoints in steps (0: none by step count);
    checkpoint_seconds: also one whenever this much training time passed since the last (0: off);
    checkpoint_fraction: also one every this fraction of ``steps`` (0: off) -- with the defaults
    a run killed at any point past its first tenth or first minute leaves a checkpoint to resume;
    max_seconds: stop early after this much training time (0: no limit); nonfinite: what a
    non-finite loss or gradient does, "stop" (raise ``moenerf.guards.NonFiniteError`` naming the
    step, the loss terms and the tensor) or "skip" (drop that step's update, count it in
    ``TrainResult.skipped_steps``, go on); opacity_entropy_weight: weight of the binary entropy
    of each ray's opacity (DVGO's ``weight_entropy_last``), which drives the density of empty
    space towards zero so the occupancy grid can skip it."""

    steps: int = option(2000, ge=1, doc="optimisation steps")
    batch_rays: int = option(1024, ge=1, doc="rays per step")
    lr_decay: float = option(0.1, gt=0, doc="learning-rate factor over the whole run (exponential decay)")
    step_ratio: float = option(0.5, gt=0, doc="sample step in voxels of the field's finest grid")
    skip_threshold: float = option(1e-4, ge=0, lt=1, doc="alpha below which a sample is skipped")
    occupancy_resolution: int = option(64, ge=0, doc="voxels per axis of the empty-space grid (0: none)")
    occupancy_every: int = option(200, ge=0, doc="steps between empty-space grid refreshes (0: never)")
    occupancy_start: int = option(200, ge=0, doc="step of the first empty-space grid refresh")
    jitter: bool = option(True, doc="jitter the first sample of each ray")
    carve: bool = option(True, doc="carve the empty-space grid from the training views' alpha")
    carve_threshold: float = option(0.02, ge=0, le=1, doc="alpha at or below which a pixel carves space")
    box: str = option("carve", choices=BOX_MODES,
                      doc="the scene box an expert is built over: the training views' visual hull (carve), "
                          "the data folder's box (data) or the training cameras' cube (cube)")
    box_padding: float = option(0.05, ge=0, doc="carve: fraction of each axis' hull extent added on each side")
    box_resolution: int = option(64, ge=8, doc="carve: voxels per axis of the carving grid over the data box")
    aabb: Optional[list] = option(None, doc="the scene box [[xmin, ymin, zmin], [xmax, ymax, zmax]] (overrides box)")
    opacity_entropy_weight: float = option(1e-3, ge=0, doc="weight of the ray-opacity entropy loss")
    checkpoint_every: int = option(1000, ge=0, doc="steps between resumable checkpoints (0: none by step count)")
    checkpoint_seconds: float = option(60.0, ge=0, doc="training seconds between resumable checkpoints (0: none by time)")
    checkpoint_fraction: float = option(0.1, ge=0, le=1, doc="a resumable checkpoint every this fraction of the steps (0: none)")
    nonfinite: str = option("stop", choices=("stop", "skip"),
                            doc="a NaN/inf loss or gradient: stop training, or skip that step's update (counted)")
    log_every: int = option(50, ge=1, doc="steps between logged records")
    seed: int = option(0, ge=0, doc="seed of the ray sampler and the initialisation")
    progress: bool = option(True, runtime="progress", doc="show a progress bar")
    max_seconds: float = option(0.0, ge=0, doc="stop after this much training time (0: no limit)")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.aabb is not None:
            object.__setattr__(self, "aabb", check_aabb("aabb", self.aabb))


@dataclass
class EvalConfig:
    """split: which split to evaluate; max_images: evaluate only the first N views (0: all);
    chunk: rays per render call; write_renders: save PNGs; step_ratio / skip_threshold: as in
    training (the same values give the same sampling); occupancy_resolution: the empty-space grid
    rebuilt from the field before rendering (0: none); lpips_weights: path of the torchvision
    AlexNet checkpoint (None: the MOENERF_ALEXNET_WEIGHTS variable or the torch hub cache);
    check_views: how many of the evaluated views a field re-renders to check its own report
    (a mixture's pruned ||w||_0): a spot check, since a second render of every view costs as
    much as the evaluation's own."""

    split: str = option("test", choices=EVAL_SPLITS, doc="the split to evaluate")
    max_images: int = option(0, ge=0, doc="evaluate only the first N views (0: all)")
    chunk: int = option(8192, ge=1, doc="rays per render call")
    write_renders: bool = option(True, doc="write the rendered views as PNGs")
    step_ratio: float = option(0.5, gt=0, doc="sample step in voxels of the field's finest grid")
    skip_threshold: float = option(1e-4, ge=0, lt=1, doc="alpha below which a sample is skipped")
    occupancy_resolution: int = option(64, ge=0, doc="voxels per axis of the empty-space grid rebuilt for rendering (0: none)")
    lpips_weights: Optional[str] = option(None, doc="torchvision AlexNet checkpoint for LPIPS")
    extra_images_views: int = option(1, ge=0, doc="views for which the field's extra images are written")
    check_views: int = option(4, ge=0, doc="evaluated views, spread evenly, that a field renders again to check what it "
                              "reports (a mixture: its pruned copy must render them identically); 0: no check")

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass
class MoEConfig:
    """How the mixture routes, mixes and is regularised (paper defaults; authors' choices as options).

    top_k:        experts per point, 1..M (ignored by the ensemble, which uses all M)
    ensemble:     the paper's "Ens": k = M, G_i = 1/M, no gate, no aux loss
    lambda_aux:   lambda of Eq. 13
    weights:      "paper" (Eq. 12, M^(i/(M-1))), "authors" ([1, 1.5, 2.23, 3, 35][:M]), "uniform" (Eq. 10)
    normalizer:   "batch" (M/|B|^2, paper) | "k_batch" (M/(k|B|)^2, authors)
    combine:      "density" (Eq. 9 on activated density and colour, paper) | "alpha" (authors)
    renormalize:  divide the top-k probabilities by their sum (authors; applied for k > 1 only)
    gate:         see :mod:`moenerf.moe.gate` (kind, grid, resolution, channels, hidden, layers, use_dirs, ...)
    filter:       see :mod:`moenerf.moe.density_filter` (init, threshold, learned, resolution, ...)
    expert_regularization: pass the experts' own regularisers (TV, L1) on to the trainer
    """

    top_k: int = option(2, ge=1, ensemble=False, doc="experts per point (at most the number of experts)")
    ensemble: bool = option(False, doc="the ensemble baseline: k = M, G_i = 1/M, no gate")
    lambda_aux: float = option(1e-3, ge=0, ensemble=False, doc="weight of the load-balancing loss (Eq. 13)")
    weights: str = option("paper", choices=MOE_WEIGHT_SCHEMES, ensemble=False, doc="per-expert weights of the aux loss")
    normalizer: str = option("batch", choices=MOE_NORMALIZERS, ensemble=False, doc="normalisation of the aux loss")
    combine: str = option("density", choices=MOE_COMBINE_MODES, doc="what the gate mixes: densities or alphas")
    renormalize: bool = option(False, ensemble=False, doc="renormalise the top-k probabilities (k > 1)")
    gate: dict = option(factory=dict, ensemble=False, doc="gate spec (see moenerf.moe.gate)")
    filter: dict = option(factory=dict, doc="density-filter spec (see moenerf.moe.density_filter)")
    expert_regularization: bool = option(True, doc="pass the experts' own regularisers on to the trainer")

    def __post_init__(self) -> None:
        check_fields(self)

    @classmethod
    def from_any(cls, cfg: "MoEConfig | Mapping | None") -> "MoEConfig":
        if cfg is None:
            return cls()
        if isinstance(cfg, cls):
            return cls(**asdict(cfg))
        if not isinstance(cfg, Mapping):
            raise TypeError(f"MoE config must be a MoEConfig or a mapping, got {type(cfg).__name__}")
        return from_mapping(cls, cfg, "MoE")

    def validated(self, num_experts: int) -> "MoEConfig":
        """A copy with the gate and filter specs completed; raises on any bad value.  (The gate
        and filter specs are checked by the modules that build them, which load torch.)"""
        from moenerf.moe.density_filter import filter_spec
        from moenerf.moe.gate import gate_spec
        from moenerf.moe.losses import resolution_weights

        m = int(num_experts)
        if m < 1:
            raise ValueError("a mixture needs at least one expert")
        if not self.ensemble and not 1 <= int(self.top_k) <= m:
            raise ConfigError("top_k", f"top_k must be between 1 and the number of experts ({m}), got {self.top_k}")
        resolution_weights(m, self.weights)  # raises for the authors' list beyond 5 experts
        out = MoEConfig.from_any(self)
        out.top_k = m if self.ensemble else int(self.top_k)
        out.gate = gate_spec(self.gate)
        out.filter = filter_spec(self.filter)
        return out


CORE_CONFIGS: dict[str, type] = {"train": TrainConfig, "eval": EvalConfig, "moe": MoEConfig}

__all__ = ["BOX_MODES", "check_aabb", "ConfigError", "TrainConfig", "EvalConfig", "MoEConfig", "CORE_CONFIGS", "option", "describe", "check_value",
           "check_fields", "from_mapping", "field_type"]
