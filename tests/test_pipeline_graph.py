"""The stage graph: names, dependencies, serialisation, and keys that make a sweep reuse
what it can (experts across lambda and across M, the baseline and the ensemble across lambda)."""

import copy
import json

import pytest

from pipelines.config import compose_config
from pipelines.graph import Plan, StageSpec, build_plan, code_version, dataset_fingerprint


@pytest.fixture(scope="module")
def tiny():
    return compose_config(["experiment=tiny", "moe.num_experts=3", "moe.top_k=[1,2]"])


def _variant(cfg, **moe):
    out = copy.deepcopy(cfg)
    out["moe"].update(moe)
    M = out["moe"]["num_experts"]
    out["expert"]["capacity_factors"] = [2.0**i for i in range(M)]
    out["moe"]["top_k"] = [k for k in out["moe"]["top_k"] if k <= M]
    return out


def _keys(plan):
    return {s.name: s.key for s in plan.stages}


def test_plan_has_every_stage_after_its_dependencies(tiny):
    plan = build_plan(tiny)
    names = plan.names
    assert names[0] == "scene" and names[-1] == "report"
    assert {"pretrain/expert0", "pretrain/expert1", "pretrain/expert2", "finetune/top1", "finetune/top2",
            "finetune/ensemble", "baseline/extended", "evaluate/top1", "evaluate/top2", "evaluate/ensemble",
            "evaluate/baseline", "evaluate/expert2"} <= set(names)
    assert len(names) == len(set(names))
    seen = set()
    for s in plan.stages:
        assert set(s.deps) <= seen, f"{s.name} runs before one of {s.deps}"
        seen.add(s.name)
    assert plan.stage("finetune/top2").deps == ["scene", "pretrain/expert0", "pretrain/expert1", "pretrain/expert2"]
    assert plan.stage("baseline/extended").deps == ["scene", "pretrain/expert2"]
    assert plan.levels()[1] == ["pretrain/expert0", "pretrain/expert1", "pretrain/expert2"]  # parallel pretraining


def test_budget_is_stated_for_the_baseline_and_the_moe(tiny):
    plan = build_plan(tiny)
    base = plan.stage("evaluate/baseline").config["budget"]
    moe = plan.stage("evaluate/top2").config["budget"]
    assert base["total_steps"] == tiny["train"]["pretrain"]["steps"] + tiny["train"]["finetune"]["steps"]
    assert base["extra_steps"] == moe["finetune_steps"] == tiny["train"]["finetune"]["steps"]
    assert plan.stage("baseline/extended").config["extra_steps"] == tiny["train"]["finetune"]["steps"]


def test_plan_round_trips_through_json(tiny):
    plan = build_plan(tiny)
    again = Plan.from_dict(json.loads(json.dumps(plan.to_dict())))
    assert again.to_dict() == plan.to_dict()
    spec = plan.stage("finetune/top1")
    assert StageSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec


def test_keys_are_stable_and_change_with_config_and_code(tiny, monkeypatch):
    a, b = _keys(build_plan(tiny)), _keys(build_plan(copy.deepcopy(tiny)))
    assert a == b
    more = copy.deepcopy(tiny)
    more["train"]["pretrain"]["steps"] += 1
    c = _keys(build_plan(more))
    assert all(c[n] != a[n] for n in a if n != "scene")  # everything downstream of pretraining moves
    assert c["scene"] == a["scene"]
    monkeypatch.setenv("MOENERF_CODE_VERSION", "another-version")
    assert code_version() == "another-version"
    assert all(v != a[n] for n, v in _keys(build_plan(tiny)).items())


def test_checkpoint_and_log_intervals_do_not_change_keys(tiny):
    a = _keys(build_plan(tiny))
    chatty = copy.deepcopy(tiny)
    for stage in ("pretrain", "finetune"):
        chatty["train"][stage]["checkpoint_every"] = 7
        chatty["train"][stage]["log_every"] = 1
    assert _keys(build_plan(chatty)) == a
    # ... while what training computes still does
    other = copy.deepcopy(tiny)
    other["train"]["finetune"]["batch_rays"] += 1
    b = _keys(build_plan(other))
    assert b["pretrain/expert0"] == a["pretrain/expert0"] and b["finetune/top1"] != a["finetune/top1"]


def test_a_lambda_sweep_shares_experts_baseline_and_ensemble(tiny):
    lo, hi = _keys(build_plan(_variant(tiny, lambda_aux=1e-4))), _keys(build_plan(_variant(tiny, lambda_aux=1e-2)))
    shared = {"scene", "pretrain/expert0", "pretrain/expert1", "pretrain/expert2", "baseline/extended",
              "finetune/ensemble", "evaluate/baseline", "evaluate/ensemble", "evaluate/expert0"}
    for name in shared:
        assert lo[name] == hi[name], name
    for name in ("finetune/top1", "finetune/top2", "evaluate/top2", "report"):
        assert lo[name] != hi[name], name


def test_fewer_experts_reuse_the_first_experts_of_more(tiny):
    m5 = _keys(build_plan(_variant(tiny, num_experts=5)))
    m3 = _keys(build_plan(_variant(tiny, num_experts=3)))
    for i in range(3):
        assert m3[f"pretrain/expert{i}"] == m5[f"pretrain/expert{i}"]
        assert m3[f"evaluate/expert{i}"] == m5[f"evaluate/expert{i}"]
    assert m3["finetune/top1"] != m5["finetune/top1"]
    assert m3["baseline/extended"] != m5["baseline/extended"]  # a different top expert


def test_pretrain_config_does_not_mention_m_or_lambda(tiny):
    spec = build_plan(tiny).stage("pretrain/expert1")
    assert set(spec.config) == {"family", "kwargs", "capacity_factor", "train", "load"}
    assert spec.config["capacity_factor"] == 2.0


def test_a_dataset_folder_scene_is_keyed_by_its_contents(tmp_path):
    (tmp_path / "transforms_train.json").write_text("{}")
    cfg = compose_config(["experiment=tiny", "scene=folder", f"scene.path={tmp_path}"])
    key = build_plan(cfg).stage("scene").key
    fp = dataset_fingerprint(tmp_path)
    (tmp_path / "transforms_train.json").write_text('{"frames": []}')
    assert dataset_fingerprint(tmp_path) != fp
    assert build_plan(cfg).stage("scene").key != key


def test_the_report_stage_is_keyed_by_the_report_code(tiny, monkeypatch, tmp_path):
    import pipelines.graph as graph

    plan = build_plan(tiny)
    assert plan.stage("report").config["report_code"] == graph.report_code_version()
    # the hash follows the report module's contents (tests/test_code_version.py edits it)
    # another report module rewrites the report only: training and evaluation stay cached
    monkeypatch.setattr(graph, "report_code_version", lambda: "another-report")
    a, b = _keys(plan), _keys(build_plan(tiny))
    assert b["report"] != a["report"]
    assert all(b[n] == a[n] for n in a if n != "report")
