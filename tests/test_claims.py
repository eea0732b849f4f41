"""The claims benchmark (pipelines.claims, pipelines.claims_report): which pipelines each claim
runs and what they share, the scratch pipeline, each verdict on hand-made records, and the smoke
size end to end (every claim gets a table, MLflow nests claims -> claim -> pipeline runs, a rerun
of one claim is served by the stage cache)."""

import json
import math

import pytest

from pipelines import claims_report as cr
from pipelines.claims import CLAIM_IDS, claim_jobs, load_size, main, run_claims
from pipelines.config import ConfigValidationError, compose_config
from pipelines.graph import build_plan
from pipelines.stages import run_stage

VERDICT_STARTS = (cr.HOLDS, cr.CAVEAT, cr.DOES_NOT_HOLD, cr.NOT_SIGNIFICANT)


# ---- hand-made records --------------------------------------------------------------------------------------
def _m(label, role, views, val=None, **extra):
    """A model record with these test views (its PSNR their mean)."""
    return {"label": label, "role": role, "psnr": sum(views) / len(views), "test_psnr_per_view": list(views),
            "val_psnr": val, "val_psnr_per_view": None, **extra}


BASE = [30.0, 31.0, 32.0, 33.0]
UP = [30.5, 31.6, 32.4, 33.5]      # +0.5 +0.6 +0.4 +0.5 per view: a significant gain (CI about [+0.35, +0.65])
NOISY = [30.9, 30.2, 32.8, 32.3]   # +0.9 -0.8 +0.8 -0.7: mean +0.05, not significant
DOWN = [29.5, 30.4, 31.6, 32.5]    # a significant loss


def _rec(label, models, **axes):
    return {"label": label, "axes": axes, "models": models}


def test_c1_counts_significant_gains_over_the_baseline():
    def rec(fam, top2):
        return _rec(f"{fam}/diffuse", [_m("baseline", "baseline", BASE, val=30.0), _m("top2", "moe", top2, val=31.0)],
                    family=fam, scene="diffuse")

    assert cr.analyse("C1", [rec("dense", UP), rec("tensorf", UP)])["verdict"] == cr.HOLDS
    mixed = cr.analyse("C1", [rec("dense", UP), rec("hash", NOISY)])
    assert mixed["verdict"].startswith(cr.CAVEAT) and "1 of 2" in mixed["verdict"]
    assert cr.analyse("C1", [rec("dense", DOWN), rec("hash", NOISY)])["verdict"] == cr.DOES_NOT_HOLD
    assert cr.analyse("C1", [rec("dense", NOISY)])["verdict"] == cr.NOT_SIGNIFICANT
    t = cr.analyse("C1", [rec("dense", UP)])
    assert t["data"][0]["gain"]["mean"] == pytest.approx(0.5) and "+0.7" in t["rows"][0]  # the paper's DVGO figure beside ours


def test_c2_needs_the_ensembles_quality_and_about_half_its_cost():
    def rec(m, top2, g2, ge):
        return _rec(f"M={m}", [_m("top2", "moe", top2, gflops_per_image=g2), _m("ensemble", "ensemble", BASE, gflops_per_image=ge)], M=m)

    assert cr.analyse("C2", [rec(3, NOISY, 1.0, 2.0), rec(5, UP, 2.0, 4.0)])["verdict"] == cr.HOLDS
    dear = cr.analyse("C2", [rec(3, NOISY, 1.5, 2.0)])  # 0.75x the ensemble: quality, not the cost
    assert dear["verdict"].startswith(cr.CAVEAT) and dear["data"][0]["gflops_ratio"] == pytest.approx(0.75)
    assert cr.analyse("C2", [rec(3, DOWN, 1.0, 2.0)])["verdict"] == cr.DOES_NOT_HOLD  # -0.5 dB: never reached


def test_a_significant_but_tiny_loss_is_not_a_loss_for_suffices_and_matters():
    tiny = [v - 0.01 for v in BASE]  # significant (every view -0.01) but far below MIN_EFFECT_DB
    d = cr.paired(_m("a", "moe", tiny), _m("b", "moe", BASE))
    assert cr.gain_kind(d) == "loss" and not cr.real_loss(d)
    d = cr.paired(_m("a", "moe", DOWN), _m("b", "moe", BASE))
    assert cr.real_loss(d)


def test_c3_routing_and_pruned_parameters():
    def rec(weights, share, w_moe):
        return _rec(weights, [_m("top2", "moe", UP, expert_share=share, nonzero_reachable=w_moe),
                              _m("baseline", "baseline", BASE, nonzero_reachable=100)], weights=weights)

    low = {"expert0": 0.5, "expert1": 0.3, "expert2": 0.2}
    flat = {"expert0": 0.2, "expert1": 0.3, "expert2": 0.5}
    assert cr.analyse("C3", [rec("paper", low, 80), rec("uniform", flat, 90)])["verdict"] == cr.HOLDS
    assert cr.analyse("C3", [rec("paper", low, 120), rec("uniform", flat, 90)])["verdict"].startswith(cr.CAVEAT)
    assert cr.analyse("C3", [rec("paper", flat, 120), rec("uniform", low, 90)])["verdict"] == cr.DOES_NOT_HOLD


def test_c4_cost_per_db_of_the_naive_upgrades_against_top2():
    ref = _rec("single expert", [_m("baseline", "baseline", BASE, gflops_per_image=1.0, total_cpu_seconds=100.0)],
               variant="single expert")
    moe = _rec("Top-2 mixture", [_m("top2", "moe", UP, gflops_per_image=1.5, total_cpu_seconds=300.0)], variant="mixture")

    def variant(name, views, gflops, secs):
        return _rec(name, [_m("baseline", "baseline", views, gflops_per_image=gflops, total_cpu_seconds=secs)], variant=name)

    # Top-2: +0.5 dB for +0.5 GFLOPs (1.0 per dB) and +200 s (400 s per dB)
    dear = variant("2x resolution", UP, 3.0, 400.0)       # +0.5 dB for +2 GFLOPs, +300 s: dearer on both
    flat = variant("2x MLP width", NOISY, 2.0, 150.0)     # no significant gain: infinitely dear
    t = cr.analyse("C4", [moe, ref, dear, flat])
    assert t["verdict"] == cr.HOLDS
    top = next(d for d in t["data"] if d["variant"] == "Top-2 mixture")
    assert top["gflops_per_db"] == pytest.approx(1.0) and top["train_cpu_seconds_per_db"] == pytest.approx(400.0)
    cheap = variant("half step", UP, 1.2, 400.0)          # +0.5 dB for +0.2 GFLOPs: cheaper in FLOPs than Top-2
    assert cr.analyse("C4", [moe, ref, dear, cheap])["verdict"].startswith(cr.CAVEAT)
    no_gain = _rec("Top-2 mixture", [_m("top2", "moe", NOISY, gflops_per_image=1.5, total_cpu_seconds=300.0)], variant="mixture")
    assert cr.analyse("C4", [no_gain, ref, dear])["verdict"] == cr.DOES_NOT_HOLD


def test_c5_diminishing_returns():
    k3_flat = [v + 0.02 * (i % 2) for i, v in enumerate(UP)]
    rec = _rec("M=3", [_m("top1", "moe", BASE), _m("top2", "moe", UP), _m("top3", "moe", k3_flat)], M=3)
    assert cr.analyse("C5", [rec])["verdict"] == cr.HOLDS
    rising = [v + 1.0 for v in UP]  # k=2 -> 3 adds +1 dB, more than k=1 -> 2
    rec = _rec("M=3", [_m("top1", "moe", BASE), _m("top2", "moe", UP), _m("top3", "moe", rising)], M=3)
    assert cr.analyse("C5", [rec])["verdict"] == cr.DOES_NOT_HOLD


def test_c6_lowest_gate_against_the_best_on_validation_and_the_other_kinds():
    def rec(label, views, val, kind="grid", res="default"):
        return _rec(label, [_m("top2", "moe", views, val=val)], kind=kind, resolution=res)

    recs = [rec("default", UP, 31.0), rec("16^3", UP, 30.9, res=16), rec("64^3", UP, 31.1, res=64),
            rec("linear", BASE, 30.0, kind="linear"), rec("switch", DOWN, 29.0, kind="switch")]
    assert cr.analyse("C6", recs)["verdict"] == cr.HOLDS
    recs[1] = rec("16^3", DOWN, 30.9, res=16)  # the lowest gate loses 1 dB to the best (chosen on val: 64^3)
    t = cr.analyse("C6", recs)
    assert t["verdict"].startswith(cr.CAVEAT) and "64^3" in t["because"]


def test_c7_scratch_against_the_pretrained_baseline():
    pre = _rec("pretrained", [_m("baseline", "baseline", BASE), _m("top2", "moe", UP)], scratch=False)
    assert cr.analyse("C7", [pre, _rec("scratch", [_m("top2", "moe", DOWN)], scratch=True)])["verdict"] == cr.HOLDS
    assert cr.analyse("C7", [pre, _rec("scratch", [_m("top2", "moe", UP)], scratch=True)])["verdict"] == cr.DOES_NOT_HOLD
    assert cr.analyse("C7", [pre, _rec("scratch", [_m("top2", "moe", NOISY)], scratch=True)])["verdict"] == cr.NOT_SIGNIFICANT


def test_c8_chooses_lambda_on_validation_not_on_test():
    def rec(scene, lam, views, val):
        return _rec(f"{scene} {lam}", [_m("top2", "moe", views, val=val)], scene=scene, **{"lambda": lam})

    # on "a", lambda=0 is best on the test views but 1e-3 on validation: 1e-3 is chosen and 0 is compared to it
    recs = [rec("a", 0.0, UP, 30.0), rec("a", 1e-3, BASE, 31.0), rec("b", 0.0, DOWN, 29.0), rec("b", 1e-3, BASE, 31.0)]
    t = cr.analyse("C8", recs)
    chosen = {(d["scene"], d["lambda"]) for d in t["data"] if d["chosen"]}
    assert chosen == {("a", 1e-3), ("b", 1e-3)}
    assert t["verdict"] == cr.HOLDS and "b lambda=0" in t["because"]  # lambda=0 loses 0.5 dB on b; 1e-3 works on both
    flat = [rec("a", 0.0, NOISY, 30.0), rec("a", 1e-3, BASE, 31.0)]
    assert cr.analyse("C8", flat)["verdict"].startswith(cr.CAVEAT)


def test_markdown_has_a_table_and_a_verdict_per_claim():
    t = cr.analyse("C7", [_rec("p", [_m("baseline", "baseline", BASE), _m("top2", "moe", UP)], scratch=False),
                          _rec("s", [_m("top2", "moe", DOWN)], scratch=True)])
    md = cr.claims_markdown([t], {"name": "smoke"})
    assert "## C7" in md and "Paper: Sec. 5" in md and "**Verdict: holds.**" in md and "| Top-2, experts from scratch" in md


# ---- the jobs and what they share ---------------------------------------------------------------------------
def _keys(overrides, prefix):
    return {s.name: s.key for s in build_plan(compose_config(overrides)).stages if s.name.startswith(prefix)}


@pytest.mark.slow  # about 50 compositions: 20-40 s
@pytest.mark.parametrize("size_name", ["smoke", "full"])
def test_every_claim_composes_and_the_claims_share_their_pretrained_experts(size_name):
    size = load_size(size_name)
    jobs = {c: claim_jobs(c, size) for c in CLAIM_IDS}
    for c, js in jobs.items():
        assert js, c
        for j in js:
            compose_config(j.overrides)  # every job is a valid pipeline
    dense_diffuse = next(j for j in jobs["C1"] if j.axes == {"family": "dense", "scene": size["scene"]})
    experts = _keys(dense_diffuse.overrides, "pretrain/")
    for c in ("C3", "C4", "C6", "C7", "C8"):
        assert _keys(claim_jobs(c, size)[0].overrides, "pretrain/") == experts, c
    # C2's larger M reuses the first experts; C4's single expert is the baseline's expert, same key
    bigger = _keys(jobs["C2"][-1].overrides, "pretrain/")
    assert all(bigger[name] == key for name, key in experts.items())
    single = next(j for j in jobs["C4"] if j.label == "single expert")
    top = max(experts)
    assert _keys(single.overrides, "pretrain/")["pretrain/expert0"] == experts[top]


def test_c4_variants_change_only_what_they_name():
    size = load_size("full")
    variants = {j.label: compose_config(j.overrides) for j in claim_jobs("C4", size)}
    ref = variants["single expert"]
    assert ref["moe"]["num_experts"] == 1 and ref["controls"] == ["baseline"]
    width = 63  # round(40 * 4^(1/3)): the decoder of the M=3 preset's highest expert (conf/experiment/claims.yaml)
    two_res = variants["2x resolution"]
    assert two_res["expert"]["capacity_factors"][0] == 8 * ref["expert"]["capacity_factors"][0]
    assert two_res["expert"]["kwargs"]["mlp_hidden"] == width and two_res["expert"]["kwargs"]["decoder_scaling"] == "fixed"
    assert variants["2x MLP width"]["expert"]["kwargs"]["mlp_hidden"] == 2 * width
    half = variants["half step"]
    assert half["train"]["pretrain"]["step_ratio"] == pytest.approx(0.25) and half["eval"]["step_ratio"] == pytest.approx(0.25)


def test_scratch_pipeline_trains_every_step_inside_the_mixture():
    cfg = compose_config(["experiment=tiny", "scratch=true", "controls=[]"])
    plan = build_plan(cfg)
    names = [s.name for s in plan.stages]
    assert "init/expert0" in names and not any(n.startswith("pretrain/") for n in names)
    ft = plan.stage("finetune/top1")
    assert ft.config["train"]["steps"] == 2 * 20 + 10  # M x pretrain.steps + finetune.steps (tiny preset)
    assert ft.config["moe"]["filter"]["init"] == "none"  # no trained density to bake V_D from
    assert plan.stage("init/expert0").config["scratch"] is True
    assert plan.stage("init/expert0").key != build_plan(compose_config(["experiment=tiny"])).stage("pretrain/expert0").key
    with pytest.raises(ConfigValidationError, match="controls"):
        compose_config(["experiment=tiny", "scratch=true"])


def test_cli_refuses_bad_arguments_in_one_line(capsys):
    assert main(["size=nope"]) == 2
    assert "unknown claims size 'nope'" in capsys.readouterr().err
    assert main(["claims=C9", "size=smoke"]) == 2
    assert "unknown claim 'C9'" in capsys.readouterr().err
    assert main(["size=smoke", "moe.num_experts=0"]) == 2
    assert "moe.num_experts" in capsys.readouterr().err
    assert main(["--help"]) == 0 and "size=NAME" in capsys.readouterr().out


# ---- the smoke size end to end --------------------------------------------------------------------------------
@pytest.mark.slow
def test_smoke_claims_end_to_end(tmp_path):
    from mlflow.tracking import MlflowClient

    result = run_claims("smoke", None, [f"workdir={tmp_path}", "threads=1"])
    assert [t["id"] for t in result["tables"]] == list(CLAIM_IDS)
    for t in result["tables"]:
        assert t["rows"], t["id"]
        assert t["verdict"].startswith(VERDICT_STARTS), t
    md = open(result["files"]["report"]).read()
    assert all(f"## {c}:" in md for c in CLAIM_IDS) and "fig3_diffuse.png" in md
    saved = json.load(open(result["files"]["json"]))
    assert [c["id"] for c in saved["claims"]] == list(CLAIM_IDS)

    client = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    top = client.get_run(result["run_id"])
    assert top.info.status == "FINISHED" and top.data.tags["moenerf.kind"] == "claims"
    assert top.data.tags["verdict.C7"] == result["tables"][6]["verdict"][:250]
    exp = top.info.experiment_id
    claim_runs = client.search_runs([exp], f"tags.`mlflow.parentRunId` = '{top.info.run_id}'")
    assert sorted(r.data.tags["mlflow.runName"] for r in claim_runs) == [f"claim:{c}" for c in CLAIM_IDS]
    c1 = next(r for r in claim_runs if r.data.tags["mlflow.runName"] == "claim:C1")
    pipelines = client.search_runs([exp], f"tags.`mlflow.parentRunId` = '{c1.info.run_id}'")
    assert len(pipelines) == 3 and all(r.info.status == "FINISHED" for r in pipelines)  # dense, tensorf, hash

    # the shared pipeline ran once: C3's paper-weights job is C1's dense/diffuse job, all from the cache
    c3_jobs = json.load(open(result["files"]["json"]))["jobs"]["C3"]
    assert c3_jobs[0]["stages_ran"] == 0
    again = run_claims("smoke", ["C5"], [f"workdir={tmp_path}", "threads=1"])
    assert math.isclose(again["tables"][0]["data"][1]["psnr"], result["tables"][4]["data"][1]["psnr"])
    assert json.load(open(again["files"]["json"]))["jobs"]["C5"][0]["stages_ran"] == 0


def test_a_scratch_expert_starts_at_the_shape_its_pretraining_would_end_with(tmp_path):
    """The mixture's joint training does not replay an expert's upsampling, so the scratch init
    stage does: a grid grown from 1/8 of its voxels must not stay at 1/8 inside the mixture."""
    from moenerf.fields import build_field
    from moenerf.fields.checkpoint import load_checkpoint

    cfg = compose_config(["experiment=tiny", "scratch=true", "controls=[]", "tracking=off", f"workdir={tmp_path}",
                          "expert.kwargs.upsample_steps=[5,10,15]"])
    plan = build_plan(cfg)
    scene = run_stage(plan.stage("scene"), {}, str(tmp_path))
    out = run_stage(plan.stage("init/expert0"), {"scene": scene}, str(tmp_path))
    field, _ = load_checkpoint(tmp_path / out["files"]["checkpoint"])  # stage files are relative to the workdir
    final = int(cfg["expert"]["kwargs"]["num_voxels"])  # expert0: capacity factor 1
    assert field._init_kwargs["current_num_voxels"] == final
    fresh = build_field(cfg["expert"]["family"], **{**cfg["expert"]["kwargs"], "aabb": [[-1.0] * 3, [1.0] * 3]})
    assert fresh._init_kwargs["current_num_voxels"] == final // 8  # what the stage started from
    assert field.num_parameters() > 4 * fresh.num_parameters()
