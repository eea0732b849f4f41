"""The mixture as a field: filter -> gate -> top-k -> sparse experts -> Eq. 9; the ensemble."""

import copy

import pytest
import torch

from moenerf import cost
from moenerf.fields.checkpoint import load_checkpoint, save_checkpoint
from moenerf.moe import MoEConfig, MoEField, build_moe
from moenerf.moe.router import top_k
from moenerf.render import render_rays

from test_moe_helpers import dense_experts, family_experts, points, rays, settings


def make_moe(k=2, experts=None, **cfg) -> MoEField:
    cfg.setdefault("gate", {"resolution": 8})
    return build_moe(experts or dense_experts(), MoEConfig(top_k=k, **cfg))


def _expert_points(meter: cost.FlopMeter) -> dict[int, int]:
    return {i: meter.points.get(f"expert{i}.forward", 0) for i in range(3)}


def force_gate(moe: MoEField, logits) -> None:
    """Make the gate output the same logits everywhere."""
    with torch.no_grad():
        last = moe.gate.mlp[-1]
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(logits, dtype=last.bias.dtype))


def test_experts_are_named_for_cost_and_sorted():
    moe = make_moe()
    assert [e.cost_name for e in moe.experts] == ["expert0", "expert1", "expert2"]
    with pytest.raises(ValueError, match="sorted by increasing resolution"):
        build_moe(dense_experts()[::-1], MoEConfig())
    with pytest.raises(ValueError, match="top_k must be between 1 and the number of experts"):
        make_moe(k=4)
    with pytest.raises(ValueError, match="unknown MoE option"):
        build_moe(dense_experts(), {"topk": 2})


def test_resolution_reports_the_finest_grid_and_every_expert():
    moe = make_moe()
    res = moe.resolution()
    assert res["voxel_grid"] == [10, 10, 10]
    assert [r["voxel_grid"][0] for r in res["experts"]] == [6, 8, 10]
    assert res["filter"] == [6, 6, 6]  # V_D from the lowest expert (paper)
    assert make_moe(filter={"init": "highest"}).resolution()["filter"] == [10, 10, 10]


def test_filtered_points_get_nothing_and_reach_no_expert():
    moe = make_moe(k=2).eval()
    x, d = points(400)
    empty = x.norm(dim=-1) > 0.85  # the experts' ball has radius 0.6
    with cost.FlopMeter() as meter, torch.no_grad():
        rgb, sigma = moe(x, d)
    kept = moe.routing_stats()["points_kept"]
    assert 0 < kept < 400 and empty.sum() > 0
    assert (sigma[empty] == 0).all() and (rgb[empty] == 0).all()
    assert sum(_expert_points(meter).values()) == 2 * kept  # each kept point, exactly k experts
    assert meter.points["gate"] == kept and meter.points["filter"] == 400


def test_outputs_are_eq_9_of_the_routed_experts():
    moe = make_moe(k=2).eval()
    x, d = points(300)
    with torch.no_grad():
        rgb, sigma = moe(x, d)
        xn = moe.normalize(x)
        keep = moe.density_filter.alpha(xn, moe.filter_step) > moe.density_filter.threshold
        probs = moe.gate(xn)
        vals, idx = top_k(probs, 2)
        outs = [e(x, d) for e in moe.experts]
        exp_sigma, exp_rgb = torch.zeros(300), torch.zeros(300, 3)
        for slot in range(2):
            for i in range(3):
                sel = idx[:, slot] == i
                exp_sigma[sel] += vals[sel, slot] * outs[i][1][sel]
                exp_rgb[sel] += vals[sel, slot, None] * outs[i][0][sel]
    exp_sigma[~keep], exp_rgb[~keep] = 0, 0
    assert torch.allclose(sigma, exp_sigma, rtol=1e-5, atol=1e-6)
    assert torch.allclose(rgb, exp_rgb, rtol=1e-5, atol=1e-6)


def test_one_expert_gets_all_points_and_the_others_cost_nothing():
    moe = make_moe(k=1).eval()
    force_gate(moe, [0.0, 30.0, 0.0])
    x, d = points(200)
    with cost.FlopMeter() as meter, torch.no_grad():
        rgb, sigma = moe(x, d)
    with torch.no_grad():
        ref_rgb, ref_sigma = moe.experts[1](x, d)
    kept = moe.routing_stats()["points_kept"]
    assert _expert_points(meter) == {0: 0, 1: kept, 2: 0}
    assert "expert0.forward" not in meter.points and "expert2.forward" not in meter.points
    keep = sigma > 0
    assert torch.isfinite(rgb).all() and torch.isfinite(sigma).all()
    assert torch.allclose(sigma[keep], ref_sigma[keep], rtol=1e-5)
    assert torch.allclose(rgb[keep], ref_rgb[keep], rtol=1e-5)
    assert moe.routing_stats()["share_per_expert"] == [0.0, 1.0, 0.0]


def test_k_equal_m_evaluates_every_expert_on_every_kept_point():
    moe = make_moe(k=3).eval()
    x, d = points(200)
    with cost.FlopMeter() as meter, torch.no_grad():
        _, sigma = moe(x, d)
    with torch.no_grad():
        probs = moe.gate(moe.normalize(x))
        ref = sum(probs[:, i] * e.density(x) for i, e in enumerate(moe.experts))
    kept = moe.routing_stats()["points_kept"]
    assert _expert_points(meter) == {0: kept, 1: kept, 2: kept}
    keep = sigma > 0
    assert torch.allclose(sigma[keep], ref[keep], rtol=1e-5)


def test_all_points_filtered_outputs_zeros_and_calls_no_expert():
    moe = make_moe(k=2).train()
    with torch.no_grad():
        moe.density_filter.grid.grid.fill_(-100.0)
    x, d = points(100)
    o, dr = rays(16)
    with cost.FlopMeter() as meter:
        rgb, sigma = moe(x, d)
        out = render_rays(moe, o, dr, settings(moe.filter_step, skip=0.0))
    assert (rgb == 0).all() and (sigma == 0).all()
    assert sum(_expert_points(meter).values()) == 0
    losses, _ = moe.collect_reports()
    assert torch.isfinite(losses["aux"]) and losses["aux"].item() == 0.0
    assert torch.allclose(out.rgb, torch.ones(16, 3))  # background only
    assert torch.isfinite(torch.mean((out.rgb - 0.5) ** 2) + losses["aux"])


def test_extreme_gate_logits_are_finite_forward_and_backward():
    moe = make_moe(k=2).train()
    with torch.no_grad():
        moe.gate.mlp[-1].weight.normal_(0.0, 1e4)  # logits of order +-1e4, varying per point
    o, d = rays(32)
    out = render_rays(moe, o, d, settings(moe.filter_step))
    losses, _ = moe.collect_reports()
    loss = torch.mean((out.rgb - 0.5) ** 2) + losses["aux"]
    loss.backward()
    assert torch.isfinite(out.rgb).all() and torch.isfinite(loss)
    for name, p in moe.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name


def test_everything_finite_and_gradients_reach_gate_and_routed_experts():
    moe = make_moe(k=2).train()
    o, d = rays(64)
    out = render_rays(moe, o, d, settings(moe.filter_step))
    losses, stats = moe.collect_reports()
    (torch.mean((out.rgb - 0.3) ** 2) + sum(losses.values())).backward()
    assert set(losses) == {"aux"} and "moe/filtered_fraction" in stats
    assert moe.gate.encoding.table.grad.abs().sum() > 0
    routed = [i for i, c in enumerate(moe.routing_stats()["evaluations_per_expert"]) if c > 0]
    for i in routed:
        assert moe.experts[i].feature_grid.grid.grad.abs().sum() > 0
    assert moe.density_filter.grid.grid.grad is None  # frozen V_D


def test_aux_loss_alone_trains_the_gate():
    moe = make_moe(k=2).train()
    x, d = points(200)
    moe(x, d)
    losses, _ = moe.collect_reports()
    assert losses["aux"].item() > 0
    losses["aux"].backward()
    assert moe.gate.mlp[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in moe.experts.parameters())


def test_no_aux_loss_in_eval_or_with_lambda_zero():
    moe = make_moe().eval()
    moe(*points(50))
    assert "aux" not in moe.collect_reports()[0]
    moe0 = make_moe(lambda_aux=0.0).train()
    moe0(*points(50))
    assert "aux" not in moe0.collect_reports()[0]


def test_aux_loss_value_is_lambda_times_l_rw_aux():
    moe = make_moe(k=1, lambda_aux=0.5, weights="uniform").train()
    force_gate(moe, [0.0, 0.0, 40.0])  # everything to expert 2 with p ~ 1: total imbalance
    moe(*points(200))
    assert moe.collect_reports()[0]["aux"].item() == pytest.approx(0.5 * 3, rel=1e-6)
    moe_w = make_moe(k=1, lambda_aux=1.0, weights="paper").train()
    force_gate(moe_w, [0.0, 0.0, 40.0])
    moe_w(*points(200))
    assert moe_w.collect_reports()[0]["aux"].item() == pytest.approx(3 * 3, rel=1e-6)  # w_2 = M


def test_ensemble_averages_all_experts_without_gate_or_aux():
    moe = make_moe(ensemble=True).train()
    assert moe.gate is None and moe.k == 3
    x, d = points(200)
    with cost.FlopMeter() as meter:
        rgb, sigma = moe(x, d)
    losses, _ = moe.collect_reports()
    assert "aux" not in losses and "gate" not in meter.points
    with torch.no_grad():
        outs = [e(x, d) for e in moe.experts]
    keep = sigma.detach() > 0
    ref_sigma = sum(o[1] for o in outs) / 3
    ref_rgb = sum(o[0] for o in outs) / 3
    assert torch.allclose(sigma.detach()[keep], ref_sigma[keep], rtol=1e-5)
    assert torch.allclose(rgb.detach()[keep], ref_rgb[keep], rtol=1e-5, atol=1e-7)
    (rgb.sum() + sigma.sum()).backward()
    for e in moe.experts:  # jointly finetuned
        assert e.feature_grid.grid.grad.abs().sum() > 0 and e.density_grid.grid.grad.abs().sum() > 0
    assert not any(g["name"].startswith("gate") for g in moe.param_groups())


def test_top1_costs_less_than_top2_less_than_the_ensemble():
    experts = dense_experts(hidden=128, layers=2)  # DVGO's colour MLP: an expert costs ~4x the gate
    o, d = rays(64)
    flops = {}
    for name, cfg in {"top1": {"k": 1}, "top2": {"k": 2}, "ens": {"ensemble": True}}.items():
        moe = make_moe(experts=copy.deepcopy(experts), **cfg).eval()
        with cost.FlopMeter() as meter, torch.no_grad():
            render_rays(moe, o, d, settings(moe.filter_step))
        flops[name] = meter.total_flops
        assert meter.points["filter"] > 0
    assert 0 < flops["top1"] < flops["top2"] < flops["ens"]


def test_float32_and_float64_renders_agree():
    moe32 = make_moe(k=2).eval()
    moe64 = copy.deepcopy(moe32).double()
    o, d = rays(128)
    with torch.no_grad():
        out32 = render_rays(moe32, o, d, settings(moe32.filter_step))
        out64 = render_rays(moe64, o.double(), d.double(), settings(moe64.filter_step))
    assert out64.rgb.dtype == torch.float64
    # Sample counts come from ceil((t_end - t_start) / step) and the filter/skip thresholds, each
    # computed in its own dtype: a sample at a boundary may fall either way on one platform and
    # not another.  Compare the rays that kept the same samples, and require nearly all of them.
    n32 = torch.bincount(out32.samples.ray_ids, minlength=len(o))
    n64 = torch.bincount(out64.samples.ray_ids, minlength=len(o))
    same = n32 == n64
    assert same.float().mean() >= 0.95
    rel = ((out32.rgb.double() - out64.rgb).abs() / out64.rgb.abs().clamp(min=1e-6))[same].max()
    assert rel < 1e-5
    assert (out32.opacity > 0.5).any()  # the rays do hit the ball


def test_density_is_the_forward_sigma_and_skip_density_is_v_d():
    moe = make_moe(k=2).eval()
    x, d = points(100)
    with torch.no_grad():
        _, sigma = moe(x, d)
        assert torch.allclose(moe.density(x), sigma)
        assert torch.allclose(moe.skip_density(x), moe.density_filter.density(moe.normalize(x)))


def test_param_groups_cover_every_trainable_parameter_once():
    moe = make_moe(filter={"learned": True})
    groups = moe.param_groups()
    names = [g["name"] for g in groups]
    assert "expert0/feature_grid" in names and "gate/grid" in names and "filter/grid" in names
    lrs = {g["name"]: g["lr"] for g in groups}
    assert lrs["gate/grid"] == 0.1 and lrs["gate/mlp"] == 1e-3
    ids = [id(p) for g in groups for p in g["params"]]
    trainable = [id(p) for p in moe.parameters() if p.requires_grad]
    assert len(ids) == len(set(ids)) and set(ids) == set(trainable)
    assert not any(g["name"] == "filter/grid" for g in make_moe().param_groups())


def test_counted_tensors_cover_experts_gate_and_filter():
    moe = make_moe()
    counted = moe.counted_tensors()
    assert "filter.grid" in counted and "gate.encoding.table" in counted
    assert sum(k.startswith("expert2.") for k in counted) == len(moe.experts[2].counted_tensors())


def test_filter_is_a_copy_that_does_not_drift_with_its_expert():
    moe = make_moe()
    before = moe.density_filter.grid.grid.clone()
    with torch.no_grad():
        moe.experts[0].density_grid.grid.add_(5.0)
    assert torch.equal(moe.density_filter.grid.grid, before)  # a copy left untouched: exact


def test_learned_filter_is_distilled_towards_the_mixture():
    moe = make_moe(filter={"learned": True}).train()
    with torch.no_grad():
        moe.density_filter.grid.grid.add_(1.0)  # pull V_D away from the experts: a gap to close
    x, _ = points(300)
    # raw V_D is in its voxel's units (softplus(raw) / voxel), so a step of raw moves sigma by
    # ~1/voxel: lr 0.5 closes the gap in 50 steps (0.2 needs ~150)
    opt = torch.optim.Adam([moe.density_filter.grid.grid], lr=0.5)
    history = []
    for _ in range(50):
        opt.zero_grad()
        moe.density(x)  # density-only passes report the same distillation loss, at less cost
        losses, _ = moe.collect_reports()
        assert "filter" in losses and torch.isfinite(losses["filter"])
        losses["filter"].backward()
        if not history:  # distillation moves V_D only: the mixture's sigma is its fixed target
            assert moe.density_filter.grid.grid.grad.abs().sum() > 0
            assert all(p.grad is None or not p.grad.any() for p in moe.experts.parameters())
        history.append(float(losses["filter"].detach()))
        opt.step()
    assert history[-1] < 0.5 * history[0]  # V_D's alpha approaches the mixture's on the kept points


def test_authors_options_run():
    moe = make_moe(k=2, combine="alpha", renormalize=True, weights="authors", normalizer="k_batch",
                   gate={"resolution": 8, "layers": 1, "use_dirs": True}, filter={"init": "highest"}).train()
    x, d = points(200)
    rgb, sigma = moe(x, d)
    losses, _ = moe.collect_reports()
    assert torch.isfinite(rgb).all() and torch.isfinite(sigma).all() and torch.isfinite(losses["aux"])
    # renormalised top-2 of the same expert twice is that expert
    moe2 = make_moe(k=2, renormalize=True, experts=[dense_experts()[0]] * 3).eval()
    with torch.no_grad():
        _, s = moe2(x, d)
        ref = moe2.experts[0].density(x)
    keep = s > 0
    assert torch.allclose(s[keep], ref[keep], rtol=1e-5)


def test_routing_stats_accumulate_and_reset():
    moe = make_moe(k=2).eval()
    with torch.no_grad():
        moe(*points(100))
        moe(*points(50, seed=5))
    st = moe.routing_stats()
    assert st["points"] == 150 and sum(st["evaluations_per_expert"]) == 2 * st["points_kept"]
    assert sum(st["share_per_expert"]) == pytest.approx(1.0)
    moe.reset_routing_stats()
    assert moe.routing_stats()["points"] == 0


def test_checkpoint_round_trip_rebuilds_the_whole_mixture(tmp_path):
    moe = make_moe(k=2, filter={"learned": True}).eval()
    with torch.no_grad():
        moe.density_filter.grid.grid.mul_(0.9)  # a "learned" V_D must not be re-baked on load
        moe.gate.encoding.table.add_(0.1)
    moe.set_filter_step(0.0321)
    save_checkpoint(tmp_path / "moe.pt", moe)
    loaded, _ = load_checkpoint(tmp_path / "moe.pt")
    assert isinstance(loaded, MoEField) and loaded.filter_step == 0.0321
    assert loaded.config == moe.config
    assert torch.equal(loaded.density_filter.grid.grid, moe.density_filter.grid.grid)  # checkpoint round trip
    assert [e.cost_name for e in loaded.experts] == ["expert0", "expert1", "expert2"]
    x, d = points(100)
    loaded.eval()
    with torch.no_grad():
        a, b = moe(x, d), loaded(x, d)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    ens = make_moe(ensemble=True)
    save_checkpoint(tmp_path / "ens.pt", ens)
    assert load_checkpoint(tmp_path / "ens.pt")[0].gate is None


def test_init_kwargs_carry_expert_records_without_duplicating_state():
    kw = make_moe().init_kwargs()
    assert [e["family"] for e in kw["experts"]] == ["dense"] * 3
    assert all("state_dict" not in e for e in kw["experts"]) and kw["restored"] is True


def test_null_options_keep_the_defaults_and_config_mappings_become_dicts():
    cfg = MoEConfig.from_any({"top_k": 1, "weights": None, "gate": {"resolution": [8, 8, 8], "hidden": None}})
    assert cfg.weights == "paper"
    full = cfg.validated(3)
    # null: the default, which for the grid gate's width is "sized by the mixture" (still None here)
    assert full.gate["hidden"] is None and full.gate["layers"] == 1 and full.gate["resolution"] == [8, 8, 8]
    omegaconf = pytest.importorskip("omegaconf")
    conf = omegaconf.OmegaConf.create({"top_k": 2, "gate": {"resolution": [8, 8, 8]}, "filter": {"threshold": None}})
    moe = build_moe(dense_experts(), conf)
    assert type(moe.config.gate) is dict and moe.config.filter["threshold"] == 1e-4


def test_gate_resolution_defaults_to_a_fraction_of_the_lowest_expert():
    moe = build_moe(dense_experts(sizes=(10, 12, 15)), MoEConfig())
    assert moe.config.gate["resolution"] == [8, 8, 8]  # 0.8 x 10: the paper's 128 for 160^3 experts
    assert moe.gate.encoding.shape == (8, 8, 8)
    explicit = build_moe(dense_experts(sizes=(10, 12, 15)), MoEConfig(gate={"resolution": 5}))
    assert explicit.gate.encoding.shape == (5, 5, 5)


def test_empty_input_and_renormalisation_only_for_k_above_one():
    moe = make_moe(k=2).train()
    rgb, sigma = moe(torch.zeros(0, 3), torch.zeros(0, 3))
    assert rgb.shape == (0, 3) and sigma.shape == (0,)
    assert moe.collect_reports()[0]["aux"].item() == 0.0
    raw = make_moe(k=1).eval()
    renorm = make_moe(k=1, renormalize=True).eval()
    renorm.load_state_dict(raw.state_dict())
    x, d = points(100)
    with torch.no_grad():
        assert torch.equal(raw(x, d)[1], renorm(x, d)[1])  # k = 1 keeps the raw probability (same code path: exact)


@pytest.mark.parametrize("family,grid", [("tensorf", "factorized"), ("hash", "hash")])
def test_model_agnostic_other_families_with_a_gate_of_their_family(family, grid, tmp_path):
    moe = build_moe(family_experts(family), MoEConfig(top_k=2, gate={"grid": grid, "channels": 4, "hash_log2_size": 8}))
    moe.train()
    o, d = rays(32)
    out = render_rays(moe, o, d, settings(moe.filter_step, skip=0.0))
    losses, _ = moe.collect_reports()
    (torch.mean((out.rgb - 0.5) ** 2) + losses["aux"]).backward()
    assert torch.isfinite(out.rgb).all()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in moe.gate.encoding.parameters())
    save_checkpoint(tmp_path / "m.pt", moe)
    loaded = load_checkpoint(tmp_path / "m.pt")[0].eval()
    moe.eval()
    x, dd = points(50)
    with torch.no_grad():
        assert torch.equal(moe(x, dd)[1], loaded(x, dd)[1])  # checkpoint round trip: exact


# ---- the Field hooks: the mixture needs no special case above the Field contract ----------------
class _Scene:
    near, far, background = 0.1, 6.0, (1.0, 1.0, 1.0)


def test_adopted_render_settings_make_the_renderers_skip_the_filter_run_once():
    from moenerf.train import render_settings_for

    o, d = rays(64)
    direct = make_moe(k=2).eval()
    st = render_settings_for(direct, _Scene(), 0.5, 1e-4)  # the trainer's and evaluator's way
    adopted = copy.deepcopy(direct)
    adopted.adopt_render_settings(st)
    # before the hook, forward filters again what the renderer's skip already filtered
    direct._renderer_filters = False
    with cost.FlopMeter() as twice, torch.no_grad():
        a = render_rays(direct, o, d, st)
    with cost.FlopMeter() as once, torch.no_grad():
        b = render_rays(adopted, o, d, st)
    samples = len(b.samples)
    assert samples > 0 and once.points["filter"] < twice.points["filter"]
    # once: V_D runs on the samples the skip sees and on nothing else
    assert twice.points["filter"] == once.points["filter"] + len(a.samples)
    # and nothing else changed: the same points reach the same experts, the same pixels come out
    assert {k: v for k, v in once.points.items() if k != "filter"} == {k: v for k, v in twice.points.items() if k != "filter"}
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.opacity, b.opacity)
    stats = adopted.routing_stats()
    assert stats["points"] == once.points["filter"] and 0 < stats["points_kept"] <= stats["points"]


def test_a_learned_filter_stays_in_forward():
    moe = make_moe(k=1, filter={"learned": True}).train()
    moe.adopt_render_settings(settings(0.05))
    assert moe._renderer_filters is False


@pytest.mark.parametrize("choice,expert", [("finest", 2), ("lowest", 0), ("source", 0), (1, 1)])
def test_the_sampling_step_is_counted_in_the_chosen_experts_voxels(choice, expert):
    from moenerf.render import step_from_voxels
    from moenerf.train import render_settings_for

    moe = make_moe(k=1, filter={"step": choice})
    st = render_settings_for(moe, _Scene(), 0.5, 1e-4)
    want = step_from_voxels(moe.aabb, moe.experts[expert].resolution()["voxel_grid"], 0.5)
    assert st.step_size == pytest.approx(want, rel=1e-6) and moe.filter_step == st.step_size
    assert st.skip_threshold == moe.density_filter.threshold


def test_bad_step_choice_is_named():
    with pytest.raises(ValueError, match="density-filter step"):
        make_moe(filter={"step": "middle"})
    with pytest.raises(ValueError, match="out of range"):
        make_moe(filter={"step": 7}).step_expert()


def test_extra_results_carry_routing_pruning_and_a_share_for_every_expert():
    from moenerf.train import render_settings_for

    moe = make_moe(k=1).eval()
    force_gate(moe, [0.0, 9.0, 0.0])  # every point to expert1
    st = render_settings_for(moe, _Scene(), 0.5, 1e-4)
    moe.begin_evaluation()
    o, d = rays(32)
    with torch.no_grad():
        render_rays(moe, o, d, st)
    extra = moe.extra_results((o, d), st, None, 4096)
    assert extra["metrics"]["point_shares"] == {"expert0": 0.0, "expert1": 1.0, "expert2": 0.0}
    assert extra["metrics"]["nonzero_parameters_reachable"] == extra["moe"]["pruning"]["nonzero_after"]
    assert extra["moe"]["routing"]["evaluations_per_expert"][1] > 0
    moe.begin_evaluation()
    assert moe.routing_stats()["points"] == 0


@pytest.mark.parametrize("st", [True, "top1"])
def test_straight_through_top1_gives_the_expert_unscaled_and_still_trains_the_gate(st):
    moe = make_moe(k=1, gate={"resolution": 8, "straight_through": st}).train()
    force_gate(moe, [0.0, 1.0, 0.0])  # expert1 wins with p = e / (2 + e) ~ 0.58 < 1
    with torch.no_grad():
        last = moe.gate.mlp[-1]
        last.weight.normal_(0.0, 1e-3)  # a gradient path from the features, still expert1 everywhere
    x, d = points(300)
    rgb, sigma = moe(x, d)
    keep = sigma > 0
    assert keep.any()
    with torch.no_grad():
        rgb1, sigma1 = moe.experts[1](x[keep], d[keep])
    # weight 1 in the forward pass: the expert's own output, not p times it (tolerance: the
    # weight is 1 + (p - p) in float32, exact to a few ulps)
    torch.testing.assert_close(sigma[keep], sigma1, rtol=1e-6, atol=0)
    torch.testing.assert_close(rgb[keep], rgb1, rtol=1e-6, atol=1e-7)
    moe.collect_reports()
    (rgb.sum() + sigma.sum()).backward()
    assert moe.gate.mlp[-1].weight.grad.abs().sum() > 0  # the photometric path reaches the gate


def test_by_default_only_top1_is_straight_through_and_false_keeps_the_raw_probability():
    x, d = points(200)
    for k, gate, st in [(2, {}, False), (2, {"straight_through": True}, True), (1, {"straight_through": False}, False),
                        (1, {}, True)]:
        moe = make_moe(k=k, gate={"resolution": 8, **gate}).eval()
        force_gate(moe, [0.0, 1.0, 0.5])  # expert1 first, expert2 second, everywhere
        p = torch.softmax(torch.tensor([0.0, 1.0, 0.5]), dim=0)
        with torch.no_grad():
            _, sigma = moe(x, d)
            keep = sigma > 0
            own = [moe.experts[i].density(x[keep]) for i in (1, 2)]
        w = p[1:3] if k == 2 else p[1:2]
        if st:
            w = w / w.sum()  # forward weights renormalised (1 for k = 1)
        want = sum(wi * o for wi, o in zip(w, own))
        # the same weighted sum computed two ways (float32): a few ulps apart
        torch.testing.assert_close(sigma[keep], want, rtol=1e-5, atol=1e-6, msg=f"k={k} {gate}")


def test_a_checkpoint_saved_before_straight_through_existed_keeps_the_raw_probability(tmp_path):
    moe = make_moe(k=1)
    save_checkpoint(tmp_path / "new.pt", moe)
    payload = torch.load(tmp_path / "new.pt", weights_only=False)
    assert payload["field"]["kwargs"]["config"]["gate"]["straight_through"] == "top1"
    del payload["field"]["kwargs"]["config"]["gate"]["straight_through"]
    torch.save(payload, tmp_path / "old.pt")
    old, _ = load_checkpoint(tmp_path / "old.pt")
    assert old.config.gate["straight_through"] is False
