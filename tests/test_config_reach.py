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
LIST_EXAMPLES = {(TrainConfig, "aabb"): [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]}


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
    elif base is list:
        value = LIST_EXAMPLES[(cls, f.name)]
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
    from pipelines.train_stages import pretrain_stage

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
    import pipelines.train_stages
    from pipelines.train_stages import finetune_stage

    _stop_training(monkeypatch)
    seen: dict[str, Any] = {}

    def fake_build_moe(experts, cfg, **kwargs):
        seen["moe"] = cfg
        return SimpleNamespace(set_filter_step=lambda step: None)

    monkeypatch.setattr(moenerf.moe, "build_moe", fake_build_moe)
    monkeypatch.setattr(moenerf.train, "render_settings_for", lambda *a, **k: SimpleNamespace(step_size=0.1))
    monkeypatch.setattr(pipelines.train_stages, "_experts", lambda ctx: (["e0", "e1"], [None, None]))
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
    from pipelines.eval_stages import evaluate_stage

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


# ---- the package CLI (--train-set / --eval-set / --moe-set, and the dedicated options) -------------
def _cli_value(v: Any) -> str:
    import json

    return json.dumps(v)


def test_every_train_and_eval_field_is_a_cli_key_that_reaches_the_trainer_and_evaluator(monkeypatch, tmp_path):
    import moenerf.evaluate
    import moenerf.train
    from moenerf.cli import main
    from moenerf.train import TrainResult

    train, evaluate = values_for(TrainConfig), values_for(EvalConfig)
    seen: dict[str, Any] = {}

    def fake_train_field(field, scene, cfg, out_dir=None, on_log=None):
        seen["train"], seen["field"] = cfg, field
        return TrainResult(field, 0, 0, 0, 0.0, 0.0, [], None)

    def fake_evaluate(field, scene, cfg=None, out_dir=None, extra=None, occupancy=None):
        raise Captured(eval=cfg)

    monkeypatch.setattr(moenerf.train, "train_field", fake_train_field)
    monkeypatch.setattr(moenerf.evaluate, "evaluate_field", fake_evaluate)
    argv = ["fit", str(FIXTURE), "--out", str(tmp_path / "run"), "--no-progress", "--set", "num_voxels=512", "--set", "mlp_hidden=8"]
    argv += [a for k, v in train.items() for a in ("--train-set", f"{k}={_cli_value(v)}")]
    argv += [a for k, v in evaluate.items() for a in ("--eval-set", f"{k}={_cli_value(v)}")]
    with pytest.raises(Captured) as got:
        main(argv)
    assert isinstance(seen["train"], TrainConfig) and arrived(seen["train"], train) == train
    assert seen["train"].progress is False  # --no-progress: the CLI's own spelling of the runtime field
    assert seen["field"].init_kwargs()["mlp_hidden"] == 8
    received = got.value.objects["eval"]
    assert isinstance(received, EvalConfig) and arrived(received, evaluate) == evaluate


def _expert_runs(tmp_path) -> list[Path]:
    from moenerf.fields import build_field
    from moenerf.fields.checkpoint import save_checkpoint

    runs = []
    for i, voxels in enumerate((512, 1000)):
        run = tmp_path / f"expert{i}"
        run.mkdir()
        save_checkpoint(run / "field.pt", build_field("dense", aabb=[[-1, -1, -1], [1, 1, 1]], num_voxels=voxels,
                                                      mlp_hidden=8, upsample_steps=[]))
        runs.append(run)
    return runs


def test_every_moe_field_is_a_cli_key_that_reaches_the_mixture(monkeypatch, tmp_path):
    import moenerf.moe
    from moenerf.cli import main

    def fake_build_moe(experts, cfg, **kwargs):
        raise Captured(moe=cfg, experts=experts)

    monkeypatch.setattr(moenerf.moe, "build_moe", fake_build_moe)
    runs = ",".join(str(r) for r in _expert_runs(tmp_path))
    base = ["fit", str(FIXTURE), "--out", str(tmp_path / "moe"), "--no-progress", "--moe", runs]

    values = values_for(MoEConfig)
    with pytest.raises(Captured) as got:
        main(base + [a for k, v in values.items() for a in ("--moe-set", f"{k}={_cli_value(v)}")])
    received = got.value.objects["moe"]
    assert isinstance(received, MoEConfig) and arrived(received, values) == values
    assert len(got.value.objects["experts"]) == 2

    # the dedicated options are the same fields, and win over --moe-set
    with pytest.raises(Captured) as got:
        main(base + ["--moe-set", "top_k=2", "--top-k", "1", "--lambda-aux", "0.5", "--ensemble"])
    received = got.value.objects["moe"]
    assert (received.top_k, received.lambda_aux, received.ensemble) == (1, 0.5, True)


def test_the_core_choices_are_the_implementations_choices():
    from moenerf.config import MOE_COMBINE_MODES, MOE_NORMALIZERS, MOE_WEIGHT_SCHEMES
    from moenerf.moe.losses import NORMALIZERS, WEIGHT_SCHEMES
    from moenerf.moe.router import COMBINE_MODES

    assert (MOE_WEIGHT_SCHEMES, MOE_NORMALIZERS, MOE_COMBINE_MODES) == (WEIGHT_SCHEMES, NORMALIZERS, COMBINE_MODES)


@pytest.mark.parametrize("cls, values, field, words", [
    (TrainConfig, {"steps": 0}, "steps", "integer >= 1"),
    (TrainConfig, {"lr_decay": float("nan")}, "lr_decay", "> 0"),
    (TrainConfig, {"jitter": 1}, "jitter", "true or false"),
    (TrainConfig, {"batch_rays": 2.5}, "batch_rays", "integer"),
    (EvalConfig, {"split": "dev"}, "split", "train, val, test"),
    (MoEConfig, {"combine": "sum"}, "combine", "density, alpha"),
])
def test_a_core_config_refuses_a_value_outside_its_range(cls, values, field, words):
    from moenerf.config import ConfigError

    with pytest.raises(ConfigError) as info:
        cls(**values)
    assert info.value.field == field and words in info.value.reason and "\n" not in str(info.value)
    cls()  # while its defaults pass its own checks
