"""The mixture's experts: a dense family whose cost per point falls with resolution."""

import pytest

from moenerf.fields.dense_grid import DenseGridField

AABB = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def test_resolution_scaled_decoders_make_low_resolution_experts_cheaper_per_point():
    base = {"aabb": AABB, "num_voxels": 16**3, "mlp_hidden": 40, "upsample_steps": [], "decoder_scaling": "resolution"}
    kws = [DenseGridField.scale_capacity(base, f) for f in (1.0, 2.0, 4.0)]
    # the width follows the voxels per axis: x 2^(1/3) per doubling of the voxels
    assert [k["mlp_hidden"] for k in kws] == [40, round(40 * 2 ** (1 / 3)), round(40 * 4 ** (1 / 3))]
    experts = [DenseGridField(**k) for k in kws]
    costs = [e.flops_per_point()["forward"] for e in experts]
    assert costs[0] < costs[1] < costs[2]
    assert experts[2].rgbnet.widths[1] == kws[2]["mlp_hidden"]
    # the record rebuilds the same field, so checkpoints and scale_capacity agree
    assert DenseGridField(**experts[1].init_kwargs()).rgbnet.widths == experts[1].rgbnet.widths


def test_fixed_decoders_are_the_default_and_bad_scalings_are_named():
    fixed = DenseGridField.scale_capacity({"num_voxels": 1000, "mlp_hidden": 64}, 4.0)
    assert fixed["mlp_hidden"] == 64 and fixed["num_voxels"] == 4000
    with pytest.raises(ValueError, match="decoder_scaling"):
        DenseGridField(AABB, num_voxels=512, decoder_scaling="width")


def test_the_new_gate_and_filter_options_are_plain_pipeline_overrides():
    from pipelines.config import compose_config

    from moenerf.config import MoEConfig

    cfg = compose_config(["experiment=tiny", "moe.gate.straight_through=true", "moe.gate.temperature=2.0",
                          "moe.filter.step=lowest", "expert.kwargs.decoder_scaling=fixed"])
    moe = MoEConfig.from_any({"top_k": 1, "gate": cfg["moe"]["gate"], "filter": cfg["moe"]["filter"]}).validated(2)
    assert moe.gate["straight_through"] is True and moe.gate["temperature"] == 2.0 and moe.filter["step"] == "lowest"
    assert cfg["expert"]["kwargs"]["decoder_scaling"] == "fixed"
