"""Sec. 3.3: the grid gate (Eq. 5-7) and the alternative gates of the ablation."""

import pytest
import torch

from moenerf import cost
from moenerf.fields.encoding import DenseGrid
from moenerf.moe.gate import build_gate, gate_spec

from test_moe_helpers import points


def _xn(n=32):
    x, d = points(n)
    return x, d


@pytest.mark.parametrize("kind", ["grid", "linear", "switch"])
def test_gates_give_probabilities(kind):
    gate = build_gate({"kind": kind, "resolution": 8}, 3)
    x, d = _xn()
    p = gate(x, d)
    assert p.shape == (32, 3) and p.dtype == torch.float32
    assert torch.allclose(p.sum(-1), torch.ones(32)) and (p >= 0).all()


def test_paper_gate_shape_and_flops():
    gate = build_gate({"resolution": 8, "layers": 2, "hidden": 64}, 5)
    assert gate.mlp.widths == [12, 64, 64, 5]  # 2 hidden layers of 64 (Sec. 4.1)
    assert gate.encoding.shape == (8, 8, 8) and gate.encoding.channels == 12
    hand = 2 * 8 * 12 + 2 * (12 * 64 + 64 * 64 + 64 * 5)
    assert gate.flops_per_point() == hand
    with cost.FlopMeter() as meter:
        gate(*_xn(10))
    assert meter.points["gate"] == 10 and meter.flops["gate"] == 10 * hand


def test_authors_gate_is_one_hidden_layer_with_view_directions():
    gate = build_gate({"resolution": 8, "layers": 1, "use_dirs": True}, 5)
    assert gate.mlp.widths == [12 + 27, 64, 5]
    x, d = _xn()
    assert gate(x, d).shape == (32, 5)
    with pytest.raises(ValueError, match="reads view directions"):
        gate(x, None)


def test_switch_gate_follows_switch_nerf_code():
    gate = build_gate({"kind": "switch"}, 4)
    assert gate.describe()["widths"] == [75, 256, 256, 256, 4]
    assert gate.head.bias is None


def test_softmax_of_extreme_logits_is_finite_forward_and_backward():
    gate = build_gate({"resolution": 4}, 3)
    with torch.no_grad():
        last = gate.mlp[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([1e4, -1e4, 0.0]))
    gate.mlp[-1].weight.requires_grad_(True)
    x, d = _xn()
    p = gate(x, d)
    assert torch.isfinite(p).all() and torch.allclose(p[:, 0], torch.ones(32))
    (p[:, 1].sum() + p[:, 0].log().sum()).backward()
    for prm in gate.parameters():
        assert prm.grad is None or torch.isfinite(prm.grad).all()


def test_softmax_runs_in_at_least_float32_and_keeps_float64():
    gate = build_gate({"resolution": 4}, 3)
    x, d = _xn()
    assert gate.double()(x.double(), d.double()).dtype == torch.float64


def test_zero_points_cost_nothing_and_return_empty():
    gate = build_gate({"resolution": 4}, 3)
    p = gate(torch.zeros(0, 3), torch.zeros(0, 3))
    assert p.shape == (0, 3)


def test_random_init_routes_points_to_different_experts():
    torch.manual_seed(3)
    gate = build_gate({"resolution": 16}, 3)
    x, d = points(4000)
    winners = gate(x, d).argmax(-1).bincount(minlength=3)
    assert (winners > 0).all()  # the gate does not start collapsed onto one expert


def test_gate_init_from_an_expert_feature_grid():
    gate = build_gate({"resolution": 4, "init": "expert"}, 3)
    src = DenseGrid(12, (4, 4, 4), init_std=1.0)
    gate.init_from_grid(src)
    assert torch.equal(gate.encoding.as_grid(), src.channels_first())  # a copy: exact
    with pytest.raises(ValueError, match="has 3 channels, the gate 12"):
        gate.init_from_grid(DenseGrid(3, (4, 4, 4)))


def test_spec_errors_are_named():
    with pytest.raises(ValueError, match="unknown gate option"):
        gate_spec({"resolutoin": 8})
    with pytest.raises(ValueError, match="unknown gate kind 'mlp'"):
        gate_spec({"kind": "mlp"})
    with pytest.raises(ValueError, match="unknown gate grid 'octree'"):
        gate_spec({"grid": "octree"})
    with pytest.raises(ValueError, match="gate resolution must be"):
        gate_spec({"resolution": [8, 8]})


def test_default_resolutions_per_grid_kind():
    assert gate_spec({})["resolution"] == [64, 64, 64]
    assert gate_spec({"resolution": [8, 9, 10]})["resolution"] == [8, 9, 10]


def test_factorized_gate_when_tensorf_exists():
    gate = build_gate({"grid": "factorized", "resolution": 8}, 3)
    p = gate(*_xn())
    assert torch.allclose(p.sum(-1), torch.ones(32))


def test_hash_gate_when_hash_grid_exists():
    gate = build_gate({"grid": "hash", "hash_log2_size": 12, "hash_max_resolution": 32}, 3)
    p = gate(*_xn())
    assert torch.allclose(p.sum(-1), torch.ones(32))


def test_dense_gate_grid_interpolates_as_a_dense_grid():
    from moenerf.moe.gate import DenseTable

    ref = DenseGrid(5, (4, 6, 7), init_std=1.0)
    table = DenseTable(5, (4, 6, 7))
    table.load_grid(ref.channels_first().detach())
    xn = torch.rand(300, 3) * 2 - 1
    xn[:3] = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [1.0, -1.0, 0.3]])  # corners, faces
    assert torch.allclose(table(xn), ref(xn), atol=1e-5)
    assert torch.equal(table.as_grid(), ref.channels_first().detach())  # load/as_grid round trip: exact
    assert (table(torch.tensor([[1.2, 0.0, 0.0]])) == 0).all()  # outside the box
    x64 = xn.double()
    assert torch.allclose(table.double()(x64), ref.double()(x64), atol=1e-12)
    (table.double()(x64) ** 2).sum().backward()
    assert table.table.grad is not None and torch.isfinite(table.table.grad).all()


def test_default_gate_is_one_hidden_layer_position_only():
    gate = build_gate({"resolution": 8}, 3)  # on its own, no mixture to size it: 64 wide
    assert gate.mlp.widths == [12, 64, 3] and not gate.use_dirs


@pytest.mark.parametrize("expert_flops,use_dirs,layers", [(13776.0, False, 1), (6768.0, False, 1), (13776.0, True, 1), (40000.0, False, 2)])
def test_auto_width_keeps_the_gate_under_its_cost_ratio(expert_flops, use_dirs, layers):
    from moenerf.moe.gate import auto_gate_hidden, gate_spec

    spec = gate_spec({"resolution": 8, "use_dirs": use_dirs, "layers": layers})
    hidden = auto_gate_hidden(spec, 5, expert_flops)
    gate = build_gate({**spec, "hidden": hidden}, 5)
    assert gate.flops_per_point() <= 0.15 * expert_flops
    # and it is the widest such (multiples of 8, at most 64): one step wider would not fit
    if hidden < 64:
        wider = build_gate({**spec, "hidden": hidden + 8}, 5)
        assert wider.flops_per_point() > 0.15 * expert_flops


def test_a_mixture_sizes_its_gate_from_its_cheapest_expert():
    from moenerf.fields.dense_grid import DenseGridField
    from moenerf.moe import build_moe

    box = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    experts = [DenseGridField(box, num_voxels=n, mlp_hidden=h, upsample_steps=[]) for n, h in [(512, 32), (1000, 64)]]
    moe = build_moe(experts, {"top_k": 1, "gate": {"resolution": 4}})
    cheapest = experts[0].flops_per_point()["forward"]
    assert moe.gate.flops_per_point() <= 0.15 * cheapest
    assert moe.config.gate["hidden"] == moe.gate.mlp.widths[1]  # the checkpoint records the chosen width
    paper = build_moe(experts, {"top_k": 1, "gate": {"resolution": 4, "layers": 2, "hidden": 64}})
    assert paper.gate.mlp.widths == [12, 64, 64, 2]


def test_temperature_divides_the_logits_and_noise_only_acts_while_training():
    torch.manual_seed(0)
    plain = build_gate({"resolution": 8, "hidden": 16}, 3)
    hot = build_gate({"resolution": 8, "hidden": 16, "temperature": 2.0, "noise": 0.5}, 3)
    hot.load_state_dict(plain.state_dict())
    x, _ = _xn(50)
    with torch.no_grad():
        logits = plain.logits(x)
    hot.eval()
    with torch.no_grad():
        # the same computation as the gate's softmax of logits / 2 (float32 both ways)
        torch.testing.assert_close(hot(x), torch.softmax(logits / 2.0, dim=-1))
    hot.train()
    noisy = hot(x)
    assert not torch.allclose(noisy, torch.softmax(logits / 2.0, dim=-1))
    assert torch.isfinite(noisy).all()
    with pytest.raises(ValueError, match="temperature"):
        gate_spec({"temperature": 0})
    with pytest.raises(ValueError, match="noise"):
        gate_spec({"noise": -1})


@pytest.mark.parametrize("num_experts", [2, 3, 5])
def test_gate_softmax_over_the_transposed_layout_matches_the_last_dim_softmax(num_experts):
    # the gate takes the softmax over dim 0 of the [M, P] view (the fast layout on the CPU); it
    # must equal the plain softmax over the last dim, values and gradients, to float32 rounding
    from moenerf.moe.gate import _probabilities

    torch.manual_seed(num_experts)
    logits = (torch.randn(4097, num_experts) * 5).requires_grad_(True)
    g = torch.randn(4097, num_experts)
    out = _probabilities(logits)
    ref = torch.softmax(logits, dim=-1)
    assert out.shape == ref.shape
    torch.testing.assert_close(out, ref)
    (a,) = torch.autograd.grad(out, logits, g)
    (b,) = torch.autograd.grad(ref, logits, g)
    torch.testing.assert_close(a, b)
