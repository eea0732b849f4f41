"""Non-finite guards: training stops (or skips, counted) at the first NaN/inf loss or gradient,
naming the step, the loss terms and the tensor; evaluation refuses a non-finite field."""

import pytest
import torch

from moenerf.evaluate import EvalConfig, evaluate_field
from moenerf.fields import build_field
from moenerf.guards import NonFiniteError
from moenerf.moe import MoEConfig, build_moe
from moenerf.train import TrainConfig, train_field

from scenes import make_scene
from test_moe_helpers import dense_experts

SCENE = make_scene(n_train=2, n_test=1, size=8)


def cfg(**kw):
    base = dict(steps=8, batch_rays=64, log_every=1, progress=False, occupancy_every=0, checkpoint_every=0,
                checkpoint_fraction=0.0, checkpoint_seconds=0.0, carve=False)
    base.update(kw)
    return TrainConfig(**base)


def dense():
    torch.manual_seed(0)
    return build_field("dense", aabb=SCENE.aabb.tolist(), num_voxels=8**3, mlp_hidden=8, upsample_steps=[])


def nan_after(field, first_bad_call: int):
    """The field's forward returns NaN colour from its ``first_bad_call``-th call on."""
    original, calls = field.forward, {"n": 0}

    def forward(x, d):
        rgb, sigma = original(x, d)
        calls["n"] += 1
        return (rgb * float("nan") if calls["n"] >= first_bad_call else rgb), sigma

    field.forward = forward
    return field


def nan_gradient(field):
    """Finite outputs, NaN gradient: 0 * sqrt'(0) = 0 * inf."""
    original = field.forward
    p = next(field.density_grid.parameters())

    def forward(x, d):
        rgb, sigma = original(x, d)
        return rgb, sigma + 0.0 * torch.sqrt(p.sum() - p.sum().detach())

    field.forward = forward
    return field


def test_training_stops_at_the_first_non_finite_loss_naming_step_and_terms():
    field = nan_after(dense(), first_bad_call=4)
    with pytest.raises(NonFiniteError, match=r"step 3: non-finite mse.*mse=nan"):
        train_field(field, SCENE, cfg())
    assert all(torch.isfinite(p).all() for p in field.parameters())  # no NaN update was applied


def test_training_stops_at_a_non_finite_gradient_naming_the_tensor():
    field = nan_gradient(dense())
    with pytest.raises(NonFiniteError, match=r"step 0: non-finite gradient of density_grid\.grid"):
        train_field(field, SCENE, cfg())


def test_skip_drops_the_step_counts_it_and_goes_on(tmp_path):
    field = nan_after(dense(), first_bad_call=4)  # every step from the 4th on is NaN
    result = train_field(field, SCENE, cfg(nonfinite="skip"), out_dir=tmp_path)
    assert result.final_step == 8 and result.skipped_steps == 5
    assert result.history[-1]["skipped_steps"] == 5
    assert all(torch.isfinite(p).all() for p in result.field.parameters())


def test_training_refuses_a_field_with_nan_parameters():
    field = dense()
    with torch.no_grad():
        field.density_grid.grid[:, :, :, :2] = float("nan")  # [1, nx, ny, nz, 1]: two z slabs
    with pytest.raises(NonFiniteError, match=r"density_grid\.grid \(\d+ of \d+ values\)"):
        train_field(field, SCENE, cfg())


def test_evaluation_refuses_a_field_whose_parameters_are_all_nan():
    field = dense()
    with torch.no_grad():
        for p in field.parameters():
            p.fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="evaluation: the field holds non-finite values"):
        evaluate_field(field, SCENE, EvalConfig(occupancy_resolution=8, write_renders=False))


def test_evaluation_refuses_a_field_that_renders_nan():
    field = nan_after(dense(), first_bad_call=1)
    with pytest.raises(NonFiniteError, match=r"view .*non-finite pixels"):
        evaluate_field(field, SCENE, EvalConfig(occupancy_resolution=8, write_renders=False))


def test_a_mixture_with_a_partly_nan_expert_stops():
    experts = dense_experts()
    moe = build_moe(experts, MoEConfig(top_k=2, gate={"resolution": 8}))
    with torch.no_grad():
        grid = moe.experts[1].density_grid.grid
        grid[:, :, :, : grid.shape[3] // 2] = float("nan")  # [1, nx, ny, nz, C]: half of the z range
    with pytest.raises(NonFiniteError, match=r"experts\.1\.density_grid"):
        train_field(moe, SCENE, cfg(steps=3))


def test_a_mixture_with_one_nan_gate_logit_stops():
    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8}))
    original = moe.gate.logits

    def logits(xn, d=None):
        out = original(xn, d)
        return torch.cat([out[:1] * float("nan"), out[1:]]) if out.shape[0] else out

    moe.gate.logits = logits
    with pytest.raises(NonFiniteError, match=r"step 0: non-finite"):
        train_field(moe, SCENE, cfg(steps=3))


def test_cli_evaluate_of_an_all_nan_field_is_a_one_line_error(tmp_path, capsys):
    import json
    from pathlib import Path

    from moenerf.cli import main
    from moenerf.fields.checkpoint import save_checkpoint

    fixture = Path(__file__).parent / "fixtures" / "handmade_blender"
    field = dense()
    with torch.no_grad():
        for p in field.parameters():
            p.fill_(float("nan"))
    (tmp_path / "run.json").write_text(json.dumps({"data": str(fixture), "background": "white", "downscale": 1}))
    save_checkpoint(tmp_path / "field.pt", field, train_step=1, occupancy=None)
    assert main(["evaluate", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the field holds non-finite values in" in err[0]
    assert not (tmp_path / "results.json").exists()


def test_nan_gate_logits_at_a_few_points_reach_only_their_rays():
    from moenerf.render import RenderSettings, render_rays

    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8}))
    original = moe.gate.logits

    def logits(xn, d=None):
        out = original(xn, d)
        return torch.cat([out[:3] * float("nan"), out[3:]]) if out.shape[0] > 3 else out

    moe.gate.logits = logits
    gen = torch.Generator().manual_seed(0)
    o = torch.nn.functional.normalize(torch.randn(256, 3, generator=gen), dim=-1) * 3.0
    d = torch.nn.functional.normalize(torch.randn(256, 3, generator=gen) * 0.2 - o, dim=-1)
    with torch.no_grad():
        out = render_rays(moe, o, d, RenderSettings(0.05, 0.1, 6.0, skip_threshold=0.0))
    # three poisoned points (the first three the gate receives after the density filter) lie
    # on at most three rays; a batch-wide transmittance sum made every later ray NaN too
    bad_rays = int(torch.isnan(out.rgb).any(dim=-1).sum())
    assert 1 <= bad_rays <= 3


# ---- gradients proven finite by the kernel that made them (moenerf.guards.certify_finite) ----------


def _dense_native_grads(scale: float = 1.0):
    from moenerf.fields import native

    if not native.available():
        pytest.skip(f"native kernels: {native.reason()}")
    field = dense()
    torch.manual_seed(1)
    x = torch.rand(256, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(256, 3), dim=-1)
    rgb, sigma = field(SCENE.aabb[0] + (x + 1) / 2 * (SCENE.aabb[1] - SCENE.aabb[0]), d)
    (scale * rgb.sum() + sigma.sum()).backward()
    return field


def test_a_native_grid_gradient_is_certified_and_the_guard_skips_only_it(monkeypatch):
    from moenerf import guards

    field = _dense_native_grads()
    grids = [field.density_grid.grid.grad, field.feature_grid.grid.grad]
    assert all(guards.certified_finite(g) for g in grids)
    assert not any(guards.certified_finite(p.grad) for p in field.rgbnet.parameters())
    normed = []
    real = torch._foreach_norm
    monkeypatch.setattr(torch, "_foreach_norm", lambda ts: normed.extend(ts) or real(ts))
    assert guards.nonfinite_gradients(field) == []
    assert len(normed) == len(list(field.rgbnet.parameters()))  # the MLP's gradients only
    assert not any(t is g for t in normed for g in grids)


def test_a_certified_gradient_written_to_afterwards_is_checked_again():
    from moenerf import guards

    field = _dense_native_grads()
    grad = field.feature_grid.grid.grad
    grad.view(-1)[7] = float("nan")  # through a view: the version counter is shared
    assert not guards.certified_finite(grad)
    assert guards.nonfinite_gradients(field) == [("feature_grid.grid", 1, grad.numel())]
    # a part of a certified tensor, or another tensor, is not vouched for
    field = _dense_native_grads()
    grad = field.feature_grid.grid.grad
    assert not guards.certified_finite(grad.view(-1)[1:]) and not guards.certified_finite(grad.clone())


@pytest.mark.parametrize("scale", [float("nan"), float("inf"), 1e38])
def test_an_upstream_gradient_that_could_overflow_is_not_certified(scale):
    # NaN or inf upstream values, or finite ones whose sum could round past the float32 maximum in
    # a cell: the guard reads the grid's gradient itself
    from moenerf import guards

    field = _dense_native_grads(scale)
    assert guards.certified_finite(field.density_grid.grid.grad)  # its upstream (sigma) is finite
    assert not guards.certified_finite(field.feature_grid.grid.grad)
    bad = dict((name, count) for name, count, _ in guards.nonfinite_gradients(field))
    if scale != 1e38:
        assert bad["feature_grid.grid"] > 0


def test_the_certificate_bounds():
    from moenerf import guards

    g = torch.zeros(10)
    assert guards.certify_finite(g, 1.0, 8) and guards.certified_finite(g)
    assert not guards.certify_finite(g, float("nan"), 8) and not guards.certified_finite(g)  # and it drops the old record
    assert not guards.certify_finite(g, torch.finfo(torch.float32).max / 3, 8)
    assert not guards.certify_finite(g, 1.0, 2**24)  # too many additions a cell for the rounding bound
    assert not guards.certify_finite(g.double(), 1.0, 8)
