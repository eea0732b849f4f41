"""Every field of every core config dataclass (moenerf.config) can be set from every entry point
and arrives in the object the stage or the trainer receives: a Hydra override through the
pipelines' composition (which the REST API uses too), and the package CLI's --train-set /
--eval-set / --moe-set.  The fields are walked, not listed, so a field added to the core is
covered the day it is added -- and fails here if some layer drops it."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from moenerf.config import CORE_CONFIGS, EvalConfig, MoEConfig, TrainConfig, check_value, field_type

FIXTURE = Path(__file__).parent / "fixtures" / "handmade_blender"

# dict-valued fields need a value their consumer accepts (gate / filter spec keys)
DICT_EXAMPLES = {(MoEConfig, "gate"): {"hidden": 8}, (MoEConfig, "filter"): {"threshold": 0.001}}
STR_EXAMPLES = {(EvalConfig, "lpips_weights"): "alexnet.pth"}


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def other_value(cls: type, f: dataclasses.Field) -> Any:
    """A valid value of field ``f`` that differs from its default."""
    base, _ = field_type(cls, f.name)
    default, meta = _default(f), f.metadata
    if meta.get("choices"):
        value = next(c for c in meta["choices"] if c != default)
    elif base is bool:
        value = not default
    elif base is int:
        value = default + 1
    elif base is float:
        value = default * 2 if default else 0.5
    elif base is dict:
        value = DICT_EXAMPLES[(cls, f.name)]
    elif base is str:
        value = STR_EXAMPLES[(cls, f.name)]
    else:
        raise AssertionError(f"{cls.__name__}.{f.name}: no example value for type {base}")
    assert value != default
    return check_value(cls, f.name, value)


def hydra_value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{hydra_value(x)}" for k, x in v.items()) + "}"
    return repr(v) if isinstance(v, float) else str(v)


def values_for(cls: type, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    return {f.name: other_value(cls, f) for f in dataclasses.fields(cls) if f.name not in skip and not f.metadata.get("runtime")}


def arrived(received: Any, values: dict[str, Any]) -> dict[str, Any]:
    """The fields of ``received`` named in ``values``; a mapping override merges into the preset's
    mapping, so only the keys it sets are compared."""
    out = {}
    for k, v in values.items():
        got = getattr(received, k)
        out[k] = {key: got.get(key) for key in v} if isinstance(v, dict) and isinstance(got, dict) else got
    return out


def test_every_core_config_is_walked():
    # if a component gains a config dataclass, it must be added to CORE_CONFIGS and walked here
    assert set(CORE_CONFIGS.values()) == {TrainConfig, EvalConfig, MoEConfig}
    for cls in CORE_CONFIGS.values():
        for f in dataclasses.fields(cls):
            if not f.metadata.get("runtime"):
                other_value(cls, f)  # every field has a valid non-default example


# ---- pipelines (Hydra overrides; the REST API composes through the same function) ------------------
class Captured(Exception):
    def __init__(self, **objects):
        self.objects = objects


def _context(spec, inputs, tmp_path):
    from pipelines.stages import StageContext

    return StageContext(spec, inputs, tmp_path / "stage", tmp_path, log_metrics=lambda *a, **k: None,
                        log_artifact=lambda *a, **k: None)


def _plan(overrides):
    from pipelines.config import compose_config
    from pipelines.graph import build_plan

    base = ["experiment=tiny", "scene=folder", f"scene.path={FIXTURE}", "moe.num_experts=2"]
    return build_plan(compose_config(base + overrides))


SCENE_INPUT = {"scene": {"kind": "scene", "key": "s", "files": {"dataset": str(FIXTURE)}}}


def _stop_training(monkeypatch):
    import moenerf.train

    def fake_train_field(field, scene, cfg, out_dir=None, on_log=None):
        raise Captured(field=field, train=cfg)

    monkeypatch.setattr(moenerf.train, "train_field", fake_train_field)


def test_every_train_field_is_a_hydra_override_that_reaches_the_trainer(monkeypatch, tmp_path):
    from pipelines.stages import pretrain_stage

    _stop_training(monkeypatch)
    pre, fine = values_for(TrainConfig), values_for(TrainConfig)
    fine = {k: (v + 1 if isinstance(v, int) and not isinstance(v, bool) else v) for k, v in fine.items()}  # not the pretrain's
    overrides = [f"train.pretrain.{k}={hydra_value(v)}" for k, v in pre.items()]
    overrides += [f"train.finetune.{k}={hydra_value(v)}" for k, v in fine.items()]
    plan = _plan(overrides + ["progress=true"])  # TrainConfig.progress is the top-level runtime setting

    spec = plan.stage("pretrain/expert0")
    with pytest.raises(Captured) as got:
        pretrain_stage(_context(spec, SCENE_INPUT, tmp_path))
    received = got.value.objects["train"]
    assert isinstance(received, TrainConfig)
    assert arrived(received, pre) == pre
    assert received.progress is True

    received = _finetune(plan.stage("finetune/top1"), monkeypatch, tmp_path)["train"]
    assert arrived(received, fine) == fine


def _finetune(spec, monkeypatch, tmp_path) -> dict[str, Any]:
    """Run the finetune stage up to the trainer, with stand-in experts and mixture."""
    import moenerf.moe
    import moenerf.train
    import pipelines.stages
    from pipelines.stages import finetune_stage

    _stop_training(monkeypatch)
    seen: dict[str, Any] = {}

    def fake_build_moe(experts, cfg, **kwargs):
        seen["moe"] = cfg
        return SimpleNamespace(set_filter_step=lambda step: None)

    monkeypatch.setattr(moenerf.moe, "build_moe", fake_build_moe)
    monkeypatch.setattr(moenerf.train, "render_settings_for", lambda *a, **k: SimpleNamespace(step_size=0.1))
    monkeypatch.setattr(pipelines.stages, "_experts", lambda ctx: (["e0", "e1"], [None, None]))
    inputs = {**SCENE_INPUT, **{d: {"kind": "pretrain", "key": d, "files": {}} for d in spec.deps if d != "scene"}}
    with pytest.raises(Captured) as got:
        finetune_stage(_context(spec, inputs, tmp_path))
    return {**seen, **got.value.objects}


def test_every_moe_field_is_a_hydra_override_that_reaches_the_mixture(monkeypatch, tmp_path):
    # top_k, ensemble and lambda_aux are planned: the pipeline's top_k is a list of k values (one
    # finetune each), its ensemble says whether the ensemble is finetuned too (with lambda 0)
    planned = ("top_k", "ensemble", "lambda_aux")
    values = values_for(MoEConfig, skip=planned)
    overrides = [f"moe.{k}={hydra_value(v)}" for k, v in values.items()]
    plan = _plan(overrides + ["moe.top_k=[2]", "moe.ensemble=true", "moe.lambda_aux=0.25"])

    moe = _finetune(plan.stage("finetune/top2"), monkeypatch, tmp_path)["moe"]
    received = MoEConfig.from_any(moe)  # what build_moe does first with the config it is given
    assert arrived(received, values) == values
    assert (received.top_k, received.ensemble, received.lambda_aux) == (2, False, 0.25)

    ens = MoEConfig.from_any(_finetune(plan.stage("finetune/ensemble"), monkeypatch, tmp_path)["moe"])
    assert ens.ensemble is True and ens.lambda_aux == 0.0
    applies = [f.name for f in dataclasses.fields(MoEConfig) if f.metadata["ensemble"] and f.name not in planned]
    assert applies and arrived(ens, {k: values[k] for k in applies}) == {k: values[k] for k in applies}
    # options of the gate and the aux loss stay out of the ensemble's config (and its key)
    assert all(getattr(ens, k) == _default(f) for f in dataclasses.fields(MoEConfig)
               if not f.metadata["ensemble"] and (k := f.name) not in planned)


def test_every_eval_field_is_a_hydra_override_that_reaches_the_evaluator(monkeypatch, tmp_path):
    import moenerf.evaluate
    import moenerf.fields.checkpoint
    from pipelines.stages import evaluate_stage

    values = values_for(EvalConfig)
    plan = _plan([f"eval.{k}={hydra_value(v)}" for k, v in values.items()])
    spec = plan.stage("evaluate/top1")

    def fake_evaluate(field, scene, cfg=None, out_dir=None, extra=None, occupancy=None):
        raise Captured(eval=cfg)

    monkeypatch.setattr(moenerf.fields.checkpoint, "load_checkpoint", lambda path, *a, **k: (SimpleNamespace(), {}))
    monkeypatch.setattr(moenerf.evaluate, "evaluate_field", fake_evaluate)
    model = next(d for d in spec.deps if d != "scene")
    inputs = {**SCENE_INPUT, model: {"kind": "finetune", "key": "m", "files": {"checkpoint": "field.pt"}}}
    with pytest.raises(Captured) as got:
        evaluate_stage(_context(spec, inputs, tmp_path))
    received = got.value.objects["eval"]
    assert isinstance(received, EvalConfig) and arrived(received, values) == values
