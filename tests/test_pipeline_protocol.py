"""The comparison protocol: the controls (what their optimizers and learning rates really do),
selection on validation views only, and the statistics on hand-computed examples."""

import copy
import json
import math

import pytest
from pipeline_support import fake_stages  # noqa: F401  (fixture)

from pipelines import stats
from pipelines.config import ConfigValidationError, compose_config
from pipelines.graph import BASELINE, EQUAL_TIME, EQUAL_TIME_LEAD, RESTART, build_plan
from pipelines.compare import best_control, best_single, comparisons, marginal_costs, reference, time_to_match
from pipelines.run import objective


# ---- statistics on a hand-computed example ---------------------------------------------------------------
def test_mean_and_ci_by_hand():
    # values 1, 2, 3, 4: mean 2.5, sample variance (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5/3,
    # t_{0.975, 3} = 3.182 (any t table), half width 3.182 * sqrt(5/3) / 2 = 2.054
    ci = stats.mean_ci([1.0, 2.0, 3.0, 4.0])
    assert ci["n"] == 4 and ci["mean"] == pytest.approx(2.5)
    assert ci["std"] == pytest.approx(math.sqrt(5 / 3))
    # the table gives t to 3 decimals: 1e-3 covers its rounding
    assert ci["half_width"] == pytest.approx(2.054, abs=1e-3)
    assert ci["ci_low"] == pytest.approx(2.5 - 2.054, abs=1e-3) and ci["ci_high"] == pytest.approx(2.5 + 2.054, abs=1e-3)
    assert stats.mean_ci([3.0])["ci_low"] is None  # one view has no interval
    # t quantiles of a table (3 decimals): 2 degrees of freedom (3 seeds), 49 (50 test views)
    assert stats.t_quantile(2) == pytest.approx(4.303, abs=1e-3) and stats.t_quantile(49) == pytest.approx(2.010, abs=1e-3)
    assert stats.t_quantile(9, 0.99) == pytest.approx(3.250, abs=1e-3)
    assert stats.mean_ci([None, float("nan")])["n"] == 0


def test_paired_difference_by_hand():
    a = [30.0, 31.0, 29.0, 32.0]
    b = [29.5, 30.0, 29.5, 31.0]
    # d = 0.5, 1.0, -0.5, 1.0: mean 0.5, sample variance (0 + 0.25 + 1 + 0.25) / 3 = 0.5,
    # half width 3.182 * sqrt(0.5) / 2 = 1.125: CI [-0.625, 1.625] includes 0; 3 of 4 views won
    d = stats.paired_difference(a, b)
    assert d["mean"] == pytest.approx(0.5) and d["std"] == pytest.approx(math.sqrt(0.5))
    assert d["ci_low"] == pytest.approx(-0.625, abs=1e-3) and d["ci_high"] == pytest.approx(1.625, abs=1e-3)
    assert d["wins"] == 3 and d["n"] == 4
    assert d["significant"] is False and stats.verdict(d) == "not significant"
    assert "not significant" in stats.format_diff(d) and "won 3/4 views" in stats.format_diff(d)
    # the same differences on twice as... many consistent views: d = 0.5, 1.0, 0.75, 1.0 -> CI above 0
    sure = stats.paired_difference([30.5, 31.0, 30.75, 31.0], [30.0, 30.0, 30.0, 30.0])
    assert sure["significant"] and stats.verdict(sure) == "significant gain" and sure["wins"] == 4
    assert stats.verdict(stats.paired_difference([30.0, 30.0, 30.0, 30.0], [30.5, 31.0, 30.75, 31.0])) == "significant loss"
    with pytest.raises(ValueError, match="same views"):
        stats.paired_difference([1.0, 2.0], [1.0])


def test_across_seeds_spread():
    s = stats.across_seeds([38.0, 38.5, 39.0])
    assert s["mean"] == pytest.approx(38.5) and s["std"] == pytest.approx(0.5)
    assert (s["min"], s["max"]) == (38.0, 39.0)


# ---- selection reads validation only ---------------------------------------------------------------------------
def _m(label, role, test, val, views_offset=0.0, cpu=None):
    """A model whose 4 test views are test + (-0.3, -0.1, 0.1, 0.3) (+ an offset per view set)."""
    spread = [-0.3, -0.1, 0.1, 0.3]
    return {"label": label, "role": role, "psnr": test, "val_psnr": val, "ssim": 0.9, "lpips": None,
            "test_psnr_per_view": [test + s + views_offset for s in spread],
            "val_psnr_per_view": [val + s for s in spread], "gflops_per_image": 1.0, "nonzero_parameters": 1000,
            "train_seconds": 10.0, "total_train_seconds": 100.0, "total_cpu_seconds": cpu, "render_seconds_per_image": 0.1}


# expert1 is the best single model on validation, the baseline the best on the test views
DISAGREE = [
    _m("expert0", "expert", 29.0, 29.0),
    _m("expert1", "expert", 29.5, 31.0),
    _m("baseline", "baseline", 30.5, 30.0),
    _m("restart", "control", 30.0, 30.2),
    _m("top2", "moe", 30.2, 30.8, cpu=200.0),
]


def test_best_single_model_is_chosen_on_validation_when_test_disagrees():
    assert best_single(DISAGREE)["label"] == "expert1"  # not the baseline, the best on test
    assert best_control(DISAGREE)["label"] == "restart"  # not the baseline either
    assert reference(DISAGREE)["label"] == "expert1"
    # ... and the gains are then reported on the test views against that choice
    (row,) = marginal_costs(DISAGREE)
    assert row["reference"] == "expert1" and row["gain_db"] == pytest.approx(30.2 - 29.5)
    (comp,) = comparisons(DISAGREE)
    assert comp["best_single"] == "expert1" and comp["best_control"] == "restart"
    assert comp["vs_best_control"]["mean"] == pytest.approx(0.2)
    assert comp["vs"]["baseline"]["mean"] == pytest.approx(-0.3)
    # swapping every test figure changes no choice
    swapped = [dict(m, psnr=-m["psnr"], test_psnr_per_view=[-v for v in m["test_psnr_per_view"]]) for m in DISAGREE]
    assert best_single(swapped)["label"] == "expert1" and best_control(swapped)["label"] == "restart"


def test_the_sweep_objective_is_validation_psnr():
    models = [_m("top1", "moe", 35.0, 30.0), _m("top2", "moe", 30.0, 31.0), _m("baseline", "baseline", 40.0, 29.0)]
    assert objective(models) == 31.0  # top2's validation, not top1's test or the baseline's anything
    assert objective([dict(m, val_psnr=None) for m in models]) is None


def test_time_to_match_reads_the_equal_time_curve():
    curve = [{"step": 10, "cpu_seconds": 50.0, "wall_seconds": 40.0, "val_psnr": 30.0},
             {"step": 20, "cpu_seconds": 150.0, "wall_seconds": 120.0, "val_psnr": 30.5},
             {"step": 30, "cpu_seconds": 250.0, "wall_seconds": 200.0, "val_psnr": 31.0}]
    control = dict(_m("equal_time", "control", 30.9, 31.0), curve=curve)
    t = time_to_match(_m("top2", "moe", 30.6, 30.8, cpu=200.0), [control])
    assert t["matched"] and t["cpu_seconds"] == 250.0 and t["ratio"] == pytest.approx(1.25)
    assert t["single_val_psnr_at_same_cpu"] == pytest.approx(30.75)  # halfway between 150 s and 250 s
    never = time_to_match(_m("ens", "ensemble", 31.0, 31.5, cpu=240.0), [control])
    assert never["matched"] is False and never["budget_cpu_seconds"] == 250.0


def test_the_equal_time_runs_last_chunk_aims_a_little_past_the_budget():
    from pipelines.train_stages import LAST_CHUNK_MARGIN, next_chunk

    curve = [{"step": 0, "cpu_seconds": 100.0}, {"step": 100, "cpu_seconds": 110.0}]  # 0.1 s a step
    assert next_chunk(curve[:1], 500.0, 100) == 100  # no cost per step known yet: a whole chunk
    assert next_chunk(curve, 500.0, 100) == 100  # far from the budget: a whole chunk
    # 4.1 s left: 41 steps at the last chunk's cost, 10% more to spare (a step's cost varies), never past a chunk
    assert next_chunk(curve, 114.1, 100) == math.ceil(LAST_CHUNK_MARGIN * 41) == 46
    assert next_chunk(curve, 119.5, 100) == 100
    assert next_chunk(curve, 110.0, 100) == 1  # at the budget already: the loop stops before asking


# ---- the plan -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    return compose_config(["experiment=tiny", "tracking=off", "moe.num_experts=3", "moe.top_k=[1,2]"])


def test_every_pipeline_has_the_three_controls(tiny):
    plan = build_plan(tiny)
    assert {BASELINE, RESTART, EQUAL_TIME, "evaluate/baseline", "evaluate/restart", "evaluate/equal_time"} <= set(plan.names)
    restart, finetune = plan.stage(RESTART), plan.stage("finetune/top2")
    # the restart control trains through exactly the finetune's TrainConfig
    assert restart.config["train"] == finetune.config["train"]
    assert restart.deps == ["scene", "pretrain/expert2"]
    equal = plan.stage(EQUAL_TIME)
    assert set(equal.deps) == {"scene", BASELINE, EQUAL_TIME_LEAD, "pretrain/expert0", "pretrain/expert1", "pretrain/expert2",
                               "finetune/top1", "finetune/top2", "finetune/ensemble"}
    # its lead needs no mixture: it trains while the finetunes run
    assert set(plan.stage(EQUAL_TIME_LEAD).deps) == {"scene", BASELINE, "pretrain/expert0", "pretrain/expert1", "pretrain/expert2"}
    assert equal.config["base_steps"] == tiny["train"]["pretrain"]["steps"] + tiny["train"]["finetune"]["steps"]
    roles = {m["label"]: m["role"] for m in plan.stage("report").config["models"]}
    assert roles["baseline"] == "baseline" and roles["restart"] == roles["equal_time"] == "control"


def test_a_finetune_change_changes_the_equal_time_key_but_not_its_lead(tiny):
    other = copy.deepcopy(tiny)
    other["train"]["finetune"]["batch_rays"] = int(tiny["train"]["finetune"]["batch_rays"]) + 1
    a, b = build_plan(tiny), build_plan(other)
    assert a.stage("finetune/top1").key != b.stage("finetune/top1").key
    assert a.stage(EQUAL_TIME).key != b.stage(EQUAL_TIME).key
    assert a.stage(EQUAL_TIME_LEAD).key == b.stage(EQUAL_TIME_LEAD).key


def test_controls_can_be_chosen_and_are_validated(tiny):
    cfg = copy.deepcopy(tiny)
    cfg["controls"] = ["restart"]
    names = build_plan(cfg).names
    assert RESTART in names and BASELINE not in names and EQUAL_TIME not in names
    old = compose_config(["experiment=tiny", "baseline=false"])  # the older switch drops what needs the baseline
    assert old["controls"] == ["restart"]
    with pytest.raises(ConfigValidationError, match="controls: unknown control 'longer'"):
        compose_config(["experiment=tiny", "controls=[longer]"])
    with pytest.raises(ConfigValidationError, match="continues the baseline"):
        compose_config(["experiment=tiny", "controls=[equal_time]"])
    with pytest.raises(ConfigValidationError, match="seeds"):
        compose_config(["experiment=tiny", "seeds=[1,1]"])


def test_the_quick_preset_has_validation_views_and_every_test_view():
    cfg = compose_config(["experiment=quick"])
    assert cfg["data"]["num_val"] == 20 and cfg["data"]["num_test"] == 50 and cfg["eval"]["max_images"] == 0
    sim = build_plan(cfg).stage("scene").config["simulate"]
    assert sim["num_val"] == 20 and sim["num_test"] == 50


# ---- the real stages: what the controls' optimizers and learning rates do ------------------------------------------
@pytest.mark.slow
def test_controls_optimizer_and_lr_state(tiny, tmp_path, monkeypatch):
    """restart really restarts (fresh Adam, LR from 1.0x), the baseline really resumes (Adam's step
    count and the LR continue), the equal-time run continues the baseline's to the mixtures' CPU."""
    import torch

    import moenerf.train as train
    from pipelines.stages import run_stage

    lrs: list[tuple[int, float]] = []
    real_set_lr = train._set_lr

    def recording_set_lr(optimizer, step, cfg):
        real_set_lr(optimizer, step, cfg)
        g = optimizer.param_groups[0]
        lrs.append((step, g["lr"] / g["initial_lr"]))

    monkeypatch.setattr(train, "_set_lr", recording_set_lr)
    cfg = copy.deepcopy(tiny)
    cfg["workdir"] = str(tmp_path)
    cfg["moe"]["num_experts"], cfg["moe"]["top_k"], cfg["expert"]["capacity_factors"] = 2, [1], [1.0, 2.0]
    plan = build_plan(cfg)
    pre, ft = cfg["train"]["pretrain"]["steps"], cfg["train"]["finetune"]["steps"]
    outputs, seen = {}, {}
    for spec in plan.stages:
        lrs.clear()
        outputs[spec.name] = run_stage(spec, {d: outputs[d] for d in spec.deps}, tmp_path)
        seen[spec.name] = list(lrs)

    def adam_steps(name):
        state = torch.load(tmp_path / outputs[name]["files"]["training_state"], weights_only=False)["optimizer"]["state"]
        return {int(s["step"]) for s in state.values()}

    # restart: the finetune's schedule from step 0 at 1.0x, a fresh Adam that has taken ft steps
    assert seen[RESTART][0] == (0, 1.0) and [s for s, _ in seen[RESTART]] == [s for s, _ in seen["finetune/top1"]]
    assert adam_steps(RESTART) == {ft}
    # baseline: resumes at step pre, Adam has taken pre + ft steps, the LR continues the tail of a (pre + ft) schedule
    first_step, first_factor = seen[BASELINE][0]
    assert first_step == pre and first_factor == pytest.approx(0.1 ** (pre / (pre + ft)), rel=1e-9)
    assert adam_steps(BASELINE) == {pre + ft}
    # equal time: starts where the baseline ended, at the baseline's per-step decay, and keeps Adam's count;
    # its lead trains to the pretrainings' CPU seconds and the second stage continues the same run
    steps = [s for s, _ in seen[EQUAL_TIME_LEAD] + seen[EQUAL_TIME]]
    assert steps[0] == pre + ft and steps == list(range(pre + ft, steps[-1] + 1))
    lead_curve = outputs[EQUAL_TIME_LEAD]["curve"]
    assert outputs[EQUAL_TIME]["curve"][: len(lead_curve)] == lead_curve
    assert outputs[EQUAL_TIME_LEAD]["budget"]["cpu_seconds"] == pytest.approx(
        sum(outputs[n]["cpu_seconds"] for n in ("pretrain/expert0", "pretrain/expert1")), rel=1e-12)
    for s, factor in seen[EQUAL_TIME_LEAD] + seen[EQUAL_TIME]:
        assert factor == pytest.approx(0.1 ** (s / (pre + ft)), rel=1e-9)  # two exponent paths: float rounding only
    final = outputs[EQUAL_TIME]["training"]["final_step"]
    assert adam_steps(EQUAL_TIME) == {final} and final == steps[-1] + 1
    curve = outputs[EQUAL_TIME]["curve"]
    budget = outputs[EQUAL_TIME]["budget"]["cpu_seconds"]
    assert curve[0]["step"] == pre + ft and curve[-1]["cpu_seconds"] >= budget > curve[-2]["cpu_seconds"]
    assert all(b["cpu_seconds"] > a["cpu_seconds"] and b["step"] > a["step"] for a, b in zip(curve, curve[1:]))
    expected = sum(outputs[n]["cpu_seconds"] for n in ("pretrain/expert0", "pretrain/expert1")) + max(
        outputs[n]["cpu_seconds"] for n in ("finetune/top1", "finetune/ensemble"))
    assert budget == pytest.approx(expected, rel=1e-12)

    # every model is evaluated on the validation views too, and the protocol is in results.json
    results = json.loads((tmp_path / outputs["evaluate/restart"]["files"]["results"]).read_text())
    assert results["validation"]["num_images"] == cfg["data"]["num_val"] and len(results["validation"]["per_image"]) == 2
    assert set(results["protocol"]["comparison"]["controls"]) == {"baseline", "restart", "equal_time"}
    models = {m["label"]: m for m in outputs["report"]["models"]}
    assert models["equal_time"]["curve"] == curve and models["restart"]["val_psnr"] is not None


# ---- seeds -----------------------------------------------------------------------------------------------------
def test_seeds_repeat_the_pipeline_and_report_the_spread(tmp_path, fake_stages):
    from pipelines.run import run_seeds

    configs = [compose_config(["experiment=tiny", "tracking=off", f"workdir={tmp_path}", f"seed={s}"]) for s in (0, 1, 2)]
    out = run_seeds(configs, tmp_path / "hydra")
    assert [s["meta"]["seed"] for s in out["summaries"]] == [0, 1, 2]
    # every training stage is re-seeded (its key moves), the scene is shared
    keys = [{n: st["key"] for n, st in s["stages"].items()} for s in out["summaries"]]
    assert keys[0]["scene"] == keys[1]["scene"] == keys[2]["scene"]
    assert len({k["pretrain/expert0"] for k in keys}) == 3 and len({k["control/restart"] for k in keys}) == 3
    table = out["table"]
    assert table["seeds"] == [0, 1, 2] and table["models"]["baseline"]["psnr"]["n"] == 3
    psnrs = [next(m["psnr"] for m in s["models"] if m["label"] == "top1") for s in out["summaries"]]
    assert table["models"]["top1"]["psnr"]["mean"] == pytest.approx(sum(psnrs) / 3)
    assert table["gains"]["top1"]["seeds"] == 3 and len(table["gains"]["top1"]["means"]) == 3
    md = (tmp_path / "hydra" / "seeds_report.md").read_text()
    assert "Seeds 0, 1, 2 (3 pipelines)" in md and "| Top-1 |" in md and "seeds with a significant gain" in md


def test_a_multirun_over_seed_gets_the_across_seed_table(tmp_path):
    from pipelines.sweep_report import write_sweep_report

    def job(seed, gain):
        models = [_m("baseline", "baseline", 30.0, 30.0), _m("restart", "control", 29.0, 29.5),
                  _m("top2", "moe", 30.0 + gain, 30.0 + gain)]
        return {"meta": {"lambda_aux": 1e-3, "num_experts": 3, "scene": "diffuse", "family": "dense", "top_k": [2], "seed": seed},
                "models": models, "run_id": f"r{seed}", "stages": {}}

    md = write_sweep_report([job(0, 0.2), job(1, 0.4), job(2, 0.6)], tmp_path)["sweep_report"].read_text()
    assert "## Across seeds" in md and "Seeds 0, 1, 2" in md
    # the gain over the best control (the baseline on validation) is +0.40 ± 0.20 across the seeds; each
    # seed's own per-view CI is above 0 (the views move together here), so 3 of 3 are significant
    assert "| Top-2 | +0.40 ± 0.20 |" in md and "| 3/3 |" in md
