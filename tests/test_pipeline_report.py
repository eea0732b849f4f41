"""The report: Table-1-shaped comparison, honest losses, the cost of each dB, Pareto fronts,
and the sweep view over lambda x M."""

import pytest

from pipelines.report import (
    marginal_costs,
    pareto_front,
    summary_text,
    table_markdown,
    write_report,
    write_sweep_report,
)


def _model(label, role, psnr, gflops, total, train=None, share=None, key=None):
    return {"label": label, "role": role, "psnr": psnr, "ssim": 0.9, "lpips": None, "nonzero_parameters": 2_000_000,
            "gflops_per_image": gflops, "train_seconds": train if train is not None else total / 2,
            "total_train_seconds": total, "render_seconds_per_image": 0.1, "expert_share": share or {},
            "budget": {"statement": f"budget of {label}"}, "key": key or f"k-{label}"}


MODELS = [
    _model("expert0", "expert", 28.0, 1.0, 50.0),
    _model("baseline", "baseline", 30.0, 2.0, 100.0),
    _model("top1", "moe", 29.5, 2.5, 160.0, share={"expert0": 0.7, "expert1": 0.3}),
    _model("top2", "moe", 31.0, 4.0, 200.0, share={"expert0": 0.5, "expert1": 0.5}),
    _model("ensemble", "ensemble", 31.5, 6.0, 90.0),
]


def test_table_has_the_paper_shape():
    md = table_markdown([m for m in MODELS if m["role"] != "expert"])
    header = md.splitlines()[0]
    assert header == "| Metric | baseline | Top-1 | Top-2 | Ens |"
    rows = [line.split("|")[1].strip() for line in md.splitlines()[2:]]
    assert rows[:8] == ["PSNR ↑", "PSNR 95% CI (test views)", "val PSNR (selects)", "SSIM ↑", "LPIPS ↓", "‖w‖₀ ↓",
                        "GFLOPs/img ↓", "Time ↓ (own stage)"]
    assert "n/a" in md  # LPIPS unavailable is shown, not invented


def test_cost_per_db_and_an_honest_loss():
    costs = {r["label"]: r for r in marginal_costs(MODELS)}
    assert set(costs) == {"top1", "top2", "ensemble"}
    assert costs["top1"]["verdict"] == "no gain" and costs["top1"]["gain_db"] == pytest.approx(-0.5)
    assert costs["top1"]["train_seconds_per_db"] is None
    assert costs["top2"]["gain_db"] == pytest.approx(1.0)
    assert costs["top2"]["train_seconds_per_db"] == pytest.approx(100.0)  # (200 - 100) s / 1 dB
    assert costs["top2"]["gflops_per_db"] == pytest.approx(2.0)
    assert costs["ensemble"]["train_seconds_per_db"] == pytest.approx(-10.0 / 1.5)  # cheaper to train and better
    text = summary_text(MODELS)
    assert "Top-1: no gain over the baseline (-0.50 dB)" in text
    assert "Top-2: +1.00 dB over the baseline, costing 100.0 s of training per dB and 2.000 GFLOPs/image per dB" in text


def test_without_a_baseline_gains_are_measured_against_the_highest_expert():
    models = [_model("expert0", "expert", 28.0, 1.0, 50.0), _model("expert1", "expert", 29.0, 1.5, 60.0),
              _model("top1", "moe", 29.5, 2.0, 150.0)]
    (row,) = marginal_costs(models)
    assert row["reference"] == "expert1" and row["gain_db"] == pytest.approx(0.5)


def test_pareto_front_keeps_the_non_dominated_points():
    pts = [(1.0, 28.0), (2.0, 30.0), (2.5, 29.5), (4.0, 31.0), (6.0, 31.5), (5.0, 30.5), (None, 40.0)]
    assert pareto_front(pts) == [0, 1, 3, 4]
    assert pareto_front([]) == []


@pytest.mark.slow
def test_report_files(tmp_path):
    # validation PSNR and CPU seconds for the PSNR-vs-time plot, with the equal-time control's curve under it
    curve = [{"step": 10, "cpu_seconds": 100.0, "wall_seconds": 90.0, "val_psnr": 29.8},
             {"step": 20, "cpu_seconds": 200.0, "wall_seconds": 180.0, "val_psnr": 30.4}]
    equal = dict(_model("equal_time", "control", 30.3, 2.0, 180.0), curve=curve)
    models = [dict(m, val_psnr=m["psnr"] + 0.1, total_cpu_seconds=m["total_train_seconds"] * 1.5) for m in MODELS + [equal]]
    files = write_report(models, {"scene": "diffuse", "family": "dense", "num_experts": 2, "lambda_aux": 1e-3}, tmp_path)
    assert {"report", "report_json", "psnr_vs_gflops", "psnr_vs_time", "expert_share"} <= set(files)
    for path in files.values():
        assert path.is_file() and path.stat().st_size > 0
    md = files["report"].read_text()
    assert "## What each dB costs" in md and "no gain" in md and "budget of baseline" in md
    assert "![psnr_vs_time](psnr_vs_time.png)" in md
    assert "| 20 | 200 | 180 | 30.40 |" in md  # the curve's points, CPU and wall seconds
    assert files["psnr_vs_gflops"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _job(lam, M, top1, val_top1=None):
    base_key = f"b{M}"
    models = [_model("baseline", "baseline", 30.0, 2.0, 100.0, key=base_key),
              _model("top1", "moe", top1, 2.5, 150.0, key=f"t{lam}{M}"),
              _model("ensemble", "ensemble", 31.0, 5.0, 160.0, key=f"e{M}")]
    vals = {"baseline": 30.0, "top1": top1 if val_top1 is None else val_top1, "ensemble": 31.0}
    for m in models:
        m["val_psnr"] = vals[m["label"]]
    return {"meta": {"lambda_aux": lam, "num_experts": M, "scene": "s"}, "run_id": f"r{lam}{M}",
            "models": models,
            "stages": {"pretrain/expert0": {"cached": lam != 1e-4, "seconds": 10.0}, "finetune/top1": {"cached": False, "seconds": 5.0}}}


def test_sweep_report_grid_and_cache_savings(tmp_path):
    # the last job is the best on the test views, the third on validation: the verdict follows validation
    vals = [29.0, 30.0, 33.0, 31.0]
    jobs = [_job(lam, M, 29.0 + i, vals[i]) for i, (lam, M) in enumerate([(1e-4, 3), (1e-4, 4), (1e-3, 3), (1e-3, 4)])]
    files = write_sweep_report(jobs, tmp_path)
    assert {"sweep_report", "psnr_lambda_M", "sweep_psnr_vs_gflops", "sweep_psnr_vs_time"} <= set(files)
    md = files["sweep_report"].read_text()
    assert "| λ \\ M | 3 | 4 |" in md
    assert "| 0.0001 | 29.00 (-1.00) | 30.00 (+0.00) |" in md and "| 0.001 | 31.00 (+1.00) | 32.00 (+2.00) |" in md
    assert "reused from the cache: 2 (their original runs took 20.0 s)" in md
    assert "best validation gain +3.00 dB; on the test views +1.00 dB over baseline: Top-1 at M=3, λ=0.001" in md


def test_the_best_single_model_is_chosen_on_validation_and_stated():
    from pipelines.report import best_expert_sentence

    # no validation views: nothing is chosen (the test views would flatter the choice)
    assert best_expert_sentence(MODELS).startswith("No validation views")
    models = [dict(m, val_psnr=m["psnr"]) for m in MODELS]
    assert best_expert_sentence(models) == ("Against the best single model on validation (baseline, val 30.00 dB, "
                                            "test 30.00 dB): Top-1 -0.50 dB; Top-2 +1.00 dB; Ens +1.50 dB.")
    # a lower-resolution expert that beats the extended highest one on validation becomes the reference
    lucky = [dict(_model("expert1", "expert", 29.0, 1.5, 60.0), val_psnr=30.5)] + models
    assert best_expert_sentence(lucky).startswith("Against the best single model on validation (expert1, val 30.50 dB, "
                                                  "test 29.00 dB): Top-1 +0.50 dB")
    assert best_expert_sentence([m for m in models if m["role"] in ("expert", "baseline")]) is None


def test_shares_are_what_the_field_reported_and_a_single_model_has_none():
    from pipelines.results import expert_shares

    # the mixture reports every expert, a zero share included (tests/test_moe_mixture.py)
    results = {"metrics": {"point_shares": {"expert0": 0.0, "expert1": 0.0, "expert2": 1.0}},
               "cost": {"points_by_component_per_image": {"expert2.forward": 30.0, "gate": 30.0}}}
    assert expert_shares(results) == {"expert0": 0.0, "expert1": 0.0, "expert2": 1.0}
    single = {"metrics": {}, "cost": {"points_by_component_per_image": {"dense.forward": 10.0, "dense.density": 10.0}}}
    assert expert_shares(single) == {}


def test_a_mixtures_pruned_parameters_get_their_own_row():
    from pipelines.report import model_record, table_markdown

    def results(reachable=None):
        metrics = {"psnr": {"mean": 30.0}, "ssim": {"mean": 0.9}, "lpips": {"mean": None},
                   "nonzero_parameters": 4_890_000, "total_parameters": 10_000_000, "gflops_per_image": 3.0}
        if reachable is not None:
            metrics["nonzero_parameters_reachable"] = reachable
        return {"metrics": metrics, "cost": {"points_by_component_per_image": {}}}

    top1 = model_record("top1", "moe", results(1_980_000), 50.0, 250.0)
    base = model_record("baseline", "baseline", results(), 40.0, 130.0)
    assert top1["nonzero_reachable"] == 1_980_000 and base["nonzero_reachable"] is None
    md = table_markdown([base, top1])
    assert "| ‖w‖₀ ↓ | 4.89M | 4.89M |" in md
    assert "| ‖w‖₀ read by the test rays (pruned) | n/a | 1.98M |" in md
