"""The mixture goes through the trainer and the evaluator like any field."""

import json

import pytest
import torch

from moenerf.evaluate import EvalConfig, evaluate_field
from moenerf.moe import MoEConfig, MoEField, build_moe
from moenerf.train import TrainConfig, train_field

from scenes import make_scene
from test_moe_helpers import dense_experts


def _cfg(steps, **kw):
    base = dict(steps=steps, batch_rays=64, occupancy_every=0, checkpoint_every=2, log_every=1, progress=False)
    return TrainConfig(**{**base, **kw})


@pytest.mark.slow  # the optimizer's first construction imports torch._dynamo: ~7 s on the shared CPU
def test_finetune_reports_aux_loss_and_routing_and_resumes(tmp_path):
    scene = make_scene(n_train=2, n_test=1, size=8)
    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8}))
    result = train_field(moe, scene, _cfg(3), out_dir=tmp_path)
    rec = result.history[-1]
    assert "loss/aux" in rec and rec["loss/aux"] > 0
    assert "stat/moe/share_expert0" in rec and 0 <= rec["stat/moe/filtered_fraction"] <= 1
    resumed = train_field(result.field, scene, _cfg(5), out_dir=tmp_path)
    assert resumed.start_step == 3 and resumed.final_step == 5 and isinstance(resumed.field, MoEField)
    assert all(torch.isfinite(p).all() for p in resumed.field.parameters())


def test_evaluation_writes_gate_pictures_next_to_the_renders(tmp_path):
    scene = make_scene(n_train=1, n_test=1, size=12)  # SSIM needs 11x11
    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8}))
    results = evaluate_field(moe, scene, EvalConfig(occupancy_resolution=8), out_dir=tmp_path)
    names = {p.name for p in (tmp_path / "renders").iterdir()}
    assert {"r_0.png", "r_0_gate_assignment.png", "r_0_gate_expert2.png", "r_0_expert0.png"} <= names
    assert results["field"]["family"] == "moe"
    assert json.loads((tmp_path / "results.json").read_text())["metrics"]["gflops_per_image"] > 0
    assert moe.routing_stats()["points"] > 0


@pytest.mark.slow  # three tiny pipelines, ~30 s each on the shared CPU
@pytest.mark.parametrize("preset", ["tiny", "tiny_tensorf", "tiny_hash"])
def test_the_pipeline_boosts_every_family_end_to_end(preset, tmp_path):
    from pipelines.config import compose_config
    from pipelines.run import run_pipeline

    cfg = compose_config([f"experiment={preset}", f"workdir={tmp_path}", "tracking=off"])
    out = run_pipeline(cfg)
    models = {m["label"]: m for m in out["models"]}
    assert {"baseline", "top1", "ensemble"} <= set(models)
    top1 = models["top1"]
    assert top1["psnr"] is not None and top1["gflops_per_image"] > 0
    assert sum(top1["expert_share"].values()) == pytest.approx(1.0)
    assert 0 < top1["gate_flops_share"] < 1 and models["ensemble"]["gate_flops_share"] is None


def test_results_split_the_flops_by_part_and_carry_the_mixtures_own_sections(tmp_path):
    scene = make_scene(n_train=1, n_test=1, size=12)
    moe = build_moe(dense_experts(), MoEConfig(top_k=1, gate={"resolution": 8}))
    results = evaluate_field(moe, scene, EvalConfig(occupancy_resolution=8, write_renders=False), out_dir=tmp_path)
    split = results["cost"]["flops_share_by_part"]
    assert {"filter", "gate"} <= set(split) and all(k in ("filter", "gate") or k.startswith("expert") for k in split)
    assert sum(split.values()) == pytest.approx(1.0)
    # a share of the points for every expert and the pruned ||w||_0, from Field.extra_results
    assert set(results["metrics"]["point_shares"]) == {"expert0", "expert1", "expert2"}
    assert results["metrics"]["nonzero_parameters_reachable"] == results["moe"]["pruning"]["nonzero_after"]
    single = evaluate_field(dense_experts()[0], scene, EvalConfig(occupancy_resolution=8, write_renders=False))
    assert single["cost"]["flops_share_by_part"] == {"dense": pytest.approx(1.0)} and "moe" not in single
