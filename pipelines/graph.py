"""The stage graph: which stages a pipeline config asks for, what each depends on, and its key.

Pure (no torch, no mlflow): the API process builds plans to show and dispatch them.

Stages of one pipeline (M experts, k values K)::

    scene                          simulate the scene (or point at the dataset folder)
    pretrain/expert{i}, i < M      expert i alone, capacity factor f_i (scratch=true: init/expert{i},
                                   the untrained expert, and the finetune takes every step)
    finetune/top{k}, k in K        gate + experts jointly, top-k routing
    finetune/ensemble              all experts jointly, G_i = 1/M
    baseline/extended              expert M-1 keeps training for finetune.steps more steps
    control/restart                expert M-1 through the finetune's optimizer and schedule (no gate)
    control/equal_time_lead        the baseline's run kept going to the pretrainings' CPU seconds (a
                                   lower bound of every mixture's), while the finetunes run
    control/equal_time             the lead run kept going to the costliest mixture's CPU seconds
    evaluate/{model}               every model above (experts optional)
    report                         the table, the plots, the cost of each dB

A stage's **key** is the SHA-256 of its kind, its resolved config, its inputs' keys (in
order) and the code version; two stages with the same key compute the same thing, so the
cache serves one for the other.  The pretrain config holds only that expert's own settings
(family, kwargs, its capacity factor, training) -- never M or lambda -- so a lambda sweep
pretrains each expert once and M=3 reuses the first three experts of M=5.

**Code version** (:func:`pipelines.code_version.code_version`): ``moenerf.__version__`` plus a
hash of the source of every module the stage runner imports (found by reading the sources, not a
list to remember).  Reports and tracking code are not part of it, so editing them does not
retrain anything.  ``MOENERF_CODE_VERSION`` overrides it (e.g. a deployment that pins one image tag).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from moenerf.metrics.lpips_weights import lpips_weights_fingerprint
from pipelines.code_version import code_version, report_code_version

SCENE, REPORT = "scene", "report"
BASELINE = "baseline/extended"
RESTART = "control/restart"
EQUAL_TIME = "control/equal_time"
EQUAL_TIME_LEAD = "control/equal_time_lead"


@dataclass
class StageSpec:
    """One stage, serialisable.  ``config`` is what the stage computes from (hashed);
    ``runtime`` holds settings that do not change its result (progress bars, threads)."""

    name: str
    kind: str
    config: dict[str, Any]
    deps: list[str]
    key: str
    runtime: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StageSpec":
        return cls(name=d["name"], kind=d["kind"], config=dict(d["config"]), deps=list(d["deps"]), key=d["key"],
                   runtime=dict(d.get("runtime") or {}))


@dataclass
class Plan:
    """Stages in dependency order (each stage after all of its deps)."""

    stages: list[StageSpec]
    meta: dict[str, Any] = field(default_factory=dict)

    def stage(self, name: str) -> StageSpec:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"plan has no stage {name!r}")

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    @property
    def key(self) -> str:
        """The pipeline's key: a hash of its stages' keys."""
        return _sha({"stages": [s.key for s in self.stages]})

    def to_dict(self) -> dict[str, Any]:
        return {"stages": [s.to_dict() for s in self.stages], "meta": dict(self.meta), "key": self.key}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Plan":
        return cls(stages=[StageSpec.from_dict(s) for s in d["stages"]], meta=dict(d.get("meta") or {}))

    def levels(self) -> list[list[str]]:
        """Stages grouped in waves whose members depend only on earlier waves (what a
        distributed runner can execute in parallel, e.g. the M pretrainings)."""
        depth: dict[str, int] = {}
        for s in self.stages:
            depth[s.name] = 1 + max((depth[d] for d in s.deps), default=-1)
        waves: list[list[str]] = [[] for _ in range(max(depth.values(), default=-1) + 1)]
        for s in self.stages:
            waves[depth[s.name]].append(s.name)
        return waves


# ---- keys -------------------------------------------------------------------------------------------
def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


# training settings that change how a stage reports, not what it computes: a stage run with
# another checkpoint or logging interval is the same stage (checked: a dense expert trained with
# checkpoints every 50 or every 1000 steps ends bit-identical)
KEY_NEUTRAL_TRAIN = ("checkpoint_every", "checkpoint_seconds", "checkpoint_fraction", "log_every", "progress")


def _key_config(config: dict[str, Any]) -> dict[str, Any]:
    train = config.get("train")
    if not isinstance(train, dict):
        return config
    return {**config, "train": {k: v for k, v in train.items() if k not in KEY_NEUTRAL_TRAIN}}


def stage_key(kind: str, config: dict[str, Any], dep_keys: list[str], version: str | None = None) -> str:
    return _sha({"kind": kind, "config": _key_config(config), "deps": list(dep_keys), "code": version or code_version()})


# ---- the plan --------------------------------------------------------------------------------------------
def _no_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


def dataset_fingerprint(path: str | Path) -> str:
    """Names, sizes and modification times of a dataset folder's files: the scene stage of a
    dataset folder must change key when the folder's contents change."""
    root = Path(path)
    entries = []
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            entries.append([p.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns])
    return _sha(entries)


def model_label_for_k(k: int) -> str:
    return f"top{k}"


def build_plan(cfg: dict[str, Any], *, validated: bool = False, lpips_key: dict[str, Any] | None = None) -> Plan:
    """The stages a composed config (``pipelines.config.compose_config``) asks for.  The config
    is validated and normalised first (idempotent), so a JSON request's dict works too;
    ``validated=True`` says ``cfg`` is already :func:`validate`'s result (what
    ``compose_config`` returns) and skips the second pass, which is most of a plan's cost.
    ``lpips_key``: ``lpips_weights_fingerprint(eval.lpips_weights)`` when the caller has it
    at hand (the API, which looks for the weights' files at most once a second)."""
    from pipelines.config import moe_stage_options, validate

    cfg = cfg if validated else validate(cfg)
    version = code_version()
    stages: list[StageSpec] = []
    by_name: dict[str, StageSpec] = {}
    runtime = {"progress": bool(cfg.get("progress", False)), "threads": int(cfg.get("threads", 0))}

    def add(name: str, kind: str, config: dict[str, Any], deps: list[str]) -> StageSpec:
        if name in by_name:
            raise ValueError(f"duplicate stage name {name!r}")
        spec = StageSpec(name, kind, config, deps, stage_key(kind, config, [by_name[d].key for d in deps], version), dict(runtime))
        stages.append(spec)
        by_name[name] = spec
        return spec

    scene, data = cfg["scene"], cfg["data"]
    if scene["kind"] == "dataset":
        scene_cfg = {"kind": "dataset", "name": scene["name"], "path": scene["path"], "fingerprint": dataset_fingerprint(scene["path"])}
    else:
        scene_cfg = {"kind": "simulated", "name": scene["name"], "simulator": scene["simulator"],
                     "simulate": _no_none({k: data.get(k) for k in ("resolution", "num_train", "num_val", "num_test", "supersample")})}
    add(SCENE, "scene", scene_cfg, [])
    load = {"background": data["background"], "downscale": data["downscale"]}

    expert, moe = cfg["expert"], cfg["moe"]
    M = int(moe["num_experts"])
    pre_train = _no_none(cfg["train"]["pretrain"])
    ft_train = _no_none(cfg["train"]["finetune"])
    scratch = bool(cfg.get("scratch"))
    experts = []
    for i, factor in enumerate(expert["capacity_factors"][:M]):
        ecfg = {"family": expert["family"], "kwargs": expert["kwargs"], "capacity_factor": float(factor),
                "train": pre_train, "load": load}
        if scratch:  # the expert as initialised (the box still from train.pretrain's settings), never trained
            spec = add(f"init/expert{i}", "pretrain", {**ecfg, "scratch": True}, [SCENE])
        else:
            spec = add(f"pretrain/expert{i}", "pretrain", ecfg, [SCENE])
        experts.append(spec.name)

    # every other MoEConfig option that is set (None: the core's default, out of the key)
    moe_common = moe_stage_options(moe, ensemble=False)
    trained: list[tuple[str, str, dict[str, Any]]] = []  # (label, training stage, budget)
    pre_steps = int(pre_train["steps"])
    ft_steps = int(ft_train["steps"])
    total_steps = M * pre_steps + ft_steps
    if scratch:
        # the same total steps, all of them joint: the finetune's schedule over every step, its
        # occupancy refreshes starting when the pretraining's would (an untrained density marks all
        # space empty); and no V_D: it is baked from a trained expert's density, which an untrained
        # one does not have (it would keep every point or none), unless the filter is set explicitly
        ft_train = {**ft_train, "steps": total_steps}
        ft_train.pop("occupancy_start", None)
        if "occupancy_start" in pre_train:
            ft_train["occupancy_start"] = pre_train["occupancy_start"]
        if "init" not in (moe.get("filter") or {}):
            moe = {**moe, "filter": {**(moe.get("filter") or {}), "init": "none"}}
        statement = (f"{M} experts trained from their initialisation inside the mixture for {total_steps} joint steps "
                     f"(= {M} x {pre_steps} + {ft_steps}), no pretraining")
    else:
        statement = f"{M} experts pretrained {pre_steps} steps each, then {ft_steps} joint finetune steps"
    moe_budget = {"pretrain_steps_per_expert": 0 if scratch else pre_steps, "num_experts": M,
                  "finetune_steps": int(ft_train["steps"]), "total_steps": total_steps, "statement": statement}
    for k in moe["top_k"]:
        mcfg = {"top_k": int(k), "ensemble": False, "lambda_aux": float(moe["lambda_aux"]), **moe_common,
                "gate": moe.get("gate") or {}, "filter": moe.get("filter") or {}}
        spec = add(f"finetune/{model_label_for_k(k)}", "finetune",
                   {"moe": mcfg, "num_experts": M, "train": ft_train, "load": load}, [SCENE, *experts])
        trained.append((model_label_for_k(k), spec.name, moe_budget))
    if moe.get("ensemble", True) and M > 1:
        # the ensemble has no gate: lambda, the gate and the aux-loss options do not apply, so they
        # stay out of its config (and key) -- a lambda sweep finetunes one ensemble
        mcfg = {"top_k": M, "ensemble": True, "lambda_aux": 0.0,
                **moe_stage_options(moe, ensemble=True), "filter": moe.get("filter") or {}}
        spec = add("finetune/ensemble", "finetune", {"moe": mcfg, "num_experts": M, "train": ft_train, "load": load},
                   [SCENE, *experts])
        trained.append(("ensemble", spec.name, moe_budget))
    controls = list(cfg.get("controls") or [])
    top = experts[-1]
    top_factor = float(expert["capacity_factors"][M - 1])
    control_rows: list[tuple[str, str, dict[str, Any], list[str]]] = []  # (label, stage, budget, training stages)
    if "baseline" in controls:
        spec = add(BASELINE, "baseline", {"extra_steps": ft_steps, "train": pre_train, "load": load}, [SCENE, top])
        control_rows.append(("baseline", spec.name,
                             {"pretrain_steps": pre_steps, "extra_steps": ft_steps, "total_steps": pre_steps + ft_steps,
                              "expert": M - 1, "capacity_factor": top_factor,
                              "statement": f"the highest-resolution expert (expert{M - 1}) trained {pre_steps} + {ft_steps} steps, "
                                           f"as many extra steps as the MoE finetune takes, continuing its pretraining run "
                                           f"(optimizer state kept)"}, [top, spec.name]))
    if "restart" in controls:
        # an M=1 "mixture" without a gate: the finetune's TrainConfig (fresh optimizer, LR from 1.0x,
        # the same steps, batch and seed), so a gain of the mixture over it is not the restart's
        spec = add(RESTART, "restart", {"train": ft_train, "load": load}, [SCENE, top])
        control_rows.append(("restart", spec.name,
                             {"pretrain_steps": pre_steps, "extra_steps": ft_steps, "total_steps": pre_steps + ft_steps,
                              "expert": M - 1, "capacity_factor": top_factor,
                              "statement": f"expert{M - 1} pretrained {pre_steps} steps, then {ft_steps} steps through the "
                                           f"finetune's optimizer and schedule (fresh optimizer, LR from 1.0x), no gate"},
                             [top, spec.name]))
    if "equal_time" in controls:
        moe_stages = [t for _, t, _ in trained]
        every = int(cfg.get("equal_time_eval_steps") or max(1, ft_steps // 2))
        et_cfg = {"train": pre_train, "load": load, "eval": _no_none({k: v for k, v in cfg["eval"].items() if k != "experts"}),
                  "eval_every_steps": every, "base_steps": pre_steps + ft_steps}
        # one run in two stages: the lead needs no mixture (every mixture's CPU budget is at least
        # the pretrainings' CPU seconds), so it trains while the finetunes do; the second stage
        # continues it to the costliest mixture's budget (and changes key with every finetune)
        add(EQUAL_TIME_LEAD, "equal_time", {**et_cfg, "lead": True}, [SCENE, BASELINE, *experts])
        spec = add(EQUAL_TIME, "equal_time", et_cfg, [SCENE, BASELINE, EQUAL_TIME_LEAD, *experts, *moe_stages])
        control_rows.append(("equal_time", spec.name,
                             {"expert": M - 1, "capacity_factor": top_factor, "pretrain_steps": pre_steps,
                              "statement": f"expert{M - 1}'s baseline run kept training until its training CPU seconds "
                                           f"equal the most expensive mixture's (pretraining of all {M} experts + finetune)"},
                             [top, BASELINE, spec.name]))

    eval_cfg = _no_none({k: v for k, v in cfg["eval"].items() if k != "experts"})
    # which LPIPS weights a score would use (or none): an evaluation recorded with lpips null
    # runs again once weights are installed, and other weights give another key
    if lpips_key is None:
        lpips_key = lpips_weights_fingerprint(eval_cfg.get("lpips_weights"))
    models: list[dict[str, Any]] = []
    if cfg["eval"].get("experts", True):
        for i, name in enumerate(experts):
            budget = {"pretrain_steps": pre_steps, "total_steps": pre_steps, "capacity_factor": float(expert["capacity_factors"][i])}
            ev = add(f"evaluate/expert{i}", "evaluate", {"model": f"expert{i}", "eval": eval_cfg, "load": load, "budget": budget,
                                                            "lpips": lpips_key}, [SCENE, name])
            models.append({"label": f"expert{i}", "role": "expert", "evaluate": ev.name, "train": [name]})
    for label, train_stage, budget, train_stages in control_rows:
        ev = add(f"evaluate/{label}", "evaluate", {"model": label, "eval": eval_cfg, "load": load, "budget": budget,
                                                   "lpips": lpips_key}, [SCENE, train_stage])
        models.append({"label": label, "role": "baseline" if label == "baseline" else "control", "evaluate": ev.name,
                       "train": train_stages})
    for label, train_stage, budget in trained:
        ev = add(f"evaluate/{label}", "evaluate", {"model": label, "eval": eval_cfg, "load": load, "budget": budget,
                                                               "lpips": lpips_key}, [SCENE, train_stage])
        models.append({"label": label, "role": "ensemble" if label == "ensemble" else "moe", "evaluate": ev.name,
                       "train": [*experts, train_stage]})

    meta = {"scene": scene["name"], "family": expert["family"], "num_experts": M, "lambda_aux": float(moe["lambda_aux"]),
            "top_k": list(moe["top_k"]), "code_version": version,
            "seed": int(cfg.get("seed", 0)), "controls": controls, "scratch": scratch, "name": cfg.get("name") or f"{scene['name']}-{expert['family']}-M{M}"}
    deps = [m["evaluate"] for m in models] + sorted({t for m in models for t in m["train"]})
    add(REPORT, "report", {"models": models, "meta": {k: v for k, v in meta.items() if k != "code_version"},
                           "report_code": report_code_version()}, deps)
    return Plan(stages, meta)
