"""The fused autograd paths of the shared layers against the plain compositions they replace:
``MLP`` (one function for the Linear-ReLU stack, extra input blocks without a concatenation)
and ``positional_encoding`` (sines and cosines read back in the backward pass).

Outputs and gradients are compared with ``assert_close``: in float64 at 1e-10 (the two paths sum
the same products in other orders: rounding at 1e-16 per term), in float32 at its default
tolerances (rtol 1.3e-6, atol 1e-5), never bit for bit."""

import pytest
import torch
from torch import nn

from moenerf.fields.encoding import MLP, positional_encoding

F64 = dict(rtol=1e-10, atol=1e-10)


def plain_mlp(m: MLP, x: torch.Tensor) -> torch.Tensor:
    return nn.Sequential.forward(m, x)  # the Linear / ReLU modules one by one, under autograd


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("widths,extra", [([20, 32, 32, 3], [3]), ([16, 64, 16], []), ([12, 8, 8, 8, 3], [2, 4]), ([7, 5], [1])])
def test_mlp_matches_the_plain_stack_outputs_and_gradients(dtype, widths, extra):
    torch.manual_seed(0)
    m = MLP(widths).to(dtype)
    tol = F64 if dtype == torch.float64 else {}
    x = torch.randn(70, widths[0] - sum(extra), dtype=dtype, requires_grad=True)
    blocks = [torch.randn(70, e, dtype=dtype) for e in extra]
    out = m(x, *blocks)
    ref = plain_mlp(m, torch.cat([x, *blocks], dim=1))
    torch.testing.assert_close(out, ref, **tol)
    g = torch.randn_like(out)
    params = [x, *m.parameters()]
    for a, b in zip(torch.autograd.grad(out, params, g), torch.autograd.grad(ref, params, g)):
        torch.testing.assert_close(a, b, **tol)
    with torch.no_grad():
        torch.testing.assert_close(m(x, *blocks), ref, **tol)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("widths,extra", [([39, 64, 64, 3], [27]), ([13, 16, 3], []), ([150, 24, 24, 3], [15]),
                                          ([39, 63, 63, 3], [27]), ([31, 15, 3], []), ([38, 62, 50, 3], [6])])
def test_mlp_on_batches_that_take_the_padded_gemm_layouts(dtype, widths, extra):
    # enough rows for the layouts chosen for the BLAS (weight gradients as (a^T g)^T, input
    # gradients over the next multiple of 8 columns of W, or of W padded with zeros)
    torch.manual_seed(3)
    _check_against_plain(MLP(widths).to(dtype), 300, widths, extra, dtype)


def _check_against_plain(m, rows, widths, extra, dtype):
    """The MLP's output and every gradient (input, weights, biases) on ``rows`` random rows equal
    the plain stack's on the concatenated input (float32: sums of a few hundred products).
    Returns the inputs, the reference output, the output gradient and the tolerance."""
    tol = F64 if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    x = torch.randn(rows, widths[0] - sum(extra), dtype=dtype, requires_grad=True)
    blocks = [torch.randn(rows, e, dtype=dtype) for e in extra]
    out, ref = m(x, *blocks), plain_mlp(m, torch.cat([x, *blocks], dim=1))
    g = _assert_same_outputs_and_gradients(out, ref, [x, *m.parameters()], tol)
    return x, blocks, ref, g, tol


def _assert_same_outputs_and_gradients(out, ref, params, tol) -> torch.Tensor:
    """``out`` and ``ref`` agree, and so do their gradients in each of ``params`` for one random
    output gradient (returned)."""
    torch.testing.assert_close(out, ref, **tol)
    g = torch.randn_like(out)
    for a, b in zip(torch.autograd.grad(out, params, g), torch.autograd.grad(ref, params, g)):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, **tol)
    return g


def test_mlp_thin_output_layer_weight_gradient_in_row_blocks():
    # more rows than two blocks of the thin-layer weight gradient (4096 rows each), a ragged last one
    torch.manual_seed(4)
    m = MLP([8, 16, 3])
    x = torch.randn(9000, 8, requires_grad=True)
    out, ref = m(x), plain_mlp(m, x)
    g = torch.randn_like(out)
    params = [x, *m.parameters()]
    for a, b in zip(torch.autograd.grad(out, params, g), torch.autograd.grad(ref, params, g)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-4)  # sums of 9000 products, other orders


def test_mlp_gradients_in_parameters_only_and_input_only():
    torch.manual_seed(1)
    m = MLP([6, 9, 9, 2]).double()
    x = torch.randn(11, 6, dtype=torch.float64)
    (gw,) = torch.autograd.grad(m(x).sum(), [m[0].weight])
    (gw_ref,) = torch.autograd.grad(plain_mlp(m, x).sum(), [m[0].weight])
    torch.testing.assert_close(gw, gw_ref, **F64)
    m.requires_grad_(False)  # frozen layers, a gradient for the input alone
    xg = x.clone().requires_grad_()
    torch.testing.assert_close(torch.autograd.grad(m(xg).sum(), xg)[0], torch.autograd.grad(plain_mlp(m, xg).sum(), xg)[0], **F64)


def test_mlp_refuses_extra_blocks_that_need_a_gradient():
    m = MLP([4, 3, 2])
    with pytest.raises(ValueError, match="no gradient"):
        m(torch.randn(2, 2), torch.randn(2, 2, requires_grad=True))


def test_mlp_second_backward_through_one_graph_fails_loudly():
    # the backward pass overwrites saved activations: a second one must not read them silently
    m = MLP([4, 8, 8, 2])
    out = m(torch.randn(5, 4, requires_grad=True)).sum()
    out.backward(retain_graph=True)
    with pytest.raises(RuntimeError):
        out.backward()


def reference_pe(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    freqs = 2.0 ** torch.arange(num_freqs, dtype=x.dtype)
    scaled = (x[..., None] * freqs).flatten(-2)
    return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=-1)


@pytest.mark.parametrize("num_freqs", [1, 2, 4])
def test_positional_encoding_matches_the_concatenation_and_its_gradient(num_freqs):
    torch.manual_seed(2)
    x = torch.randn(90, 5, requires_grad=True)
    out, ref = positional_encoding(x, num_freqs), reference_pe(x, num_freqs)
    torch.testing.assert_close(out, ref)
    g = torch.randn_like(out)
    torch.testing.assert_close(torch.autograd.grad(out, x, g)[0], torch.autograd.grad(ref, x, g)[0])
    with torch.no_grad():
        torch.testing.assert_close(positional_encoding(x, num_freqs), ref)
    xd = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: positional_encoding(t, num_freqs), (xd,))


def test_positional_encoding_double_angle_error_stays_small_at_high_frequencies():
    # three of every four octaves come from double-angle recurrences, whose float32 error grows
    # ~2.5x per octave from ~1.6e-7 (measured max over this range: ~1.2e-6); the direct sin/cos
    # every fourth octave bounds it: 5e-6 absolute against float64 leaves a 4x margin for
    # another libm, and no entry of the encoding is off by more
    x = torch.linspace(-4.0, 4.0, 30000).reshape(-1, 3)
    for num_freqs in (4, 8):
        out = positional_encoding(x, num_freqs)
        torch.testing.assert_close(out.double(), reference_pe(x.double(), num_freqs), rtol=0.0, atol=5e-6)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("widths,extra", [([32, 64, 16], []), ([32, 64, 64, 3], [16]), ([39, 24, 24, 3], [27]), ([12, 8, 8, 8, 3], [2, 4]),
                                          ([39, 63, 63, 3], [27]), ([31, 15, 7], [])])
def test_mlp_in_row_blocks_matches_the_plain_stack(monkeypatch, dtype, widths, extra):
    # blocks of 64 rows: 5 blocks and a ragged sixth over 350 rows, forward, no-grad forward and
    # every gradient (weights and biases summed over the blocks: other orders of the same sums)
    import moenerf.fields.encoding as encoding

    monkeypatch.setattr(encoding, "_MLP_ROWS", 64)
    torch.manual_seed(5)
    m = MLP(widths).to(dtype)
    x, blocks, ref, g, tol = _check_against_plain(m, 350, widths, extra, dtype)
    with torch.no_grad():
        torch.testing.assert_close(m(x, *blocks), ref, **tol)
    # parameters only (the input needs no gradient), then the input only (frozen layers)
    xd = x.detach()
    for a, b in zip(torch.autograd.grad(m(xd, *blocks), list(m.parameters()), g),
                    torch.autograd.grad(plain_mlp(m, torch.cat([xd, *blocks], 1)), list(m.parameters()), g)):
        torch.testing.assert_close(a, b, **tol)
    m.requires_grad_(False)
    (gx,) = torch.autograd.grad(m(x, *blocks), x, g)
    (gx_ref,) = torch.autograd.grad(plain_mlp(m, torch.cat([x, *blocks], 1)), x, g)
    torch.testing.assert_close(gx, gx_ref, **tol)


def test_mlp_at_the_default_row_block_size():
    # more than two default blocks (8192 rows) and a ragged last one, float32
    torch.manual_seed(6)
    m = MLP([32, 16, 16, 3])
    x = torch.randn(20000, 16, requires_grad=True)
    sh = torch.randn(20000, 16)
    out, ref = m(x, sh), plain_mlp(m, torch.cat([x, sh], 1))
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(out)
    params = [x, *m.parameters()]
    for a, b in zip(torch.autograd.grad(out, params, g), torch.autograd.grad(ref, params, g)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-3)  # sums of 20000 O(1) products, other orders


def test_mlp_pads_widths_a_unit_or_two_short_of_a_multiple_of_8_with_zero_units():
    # 39 -> 63 -> 63 -> 3 runs as 40 -> 64 -> 64 -> 3 (the input padded only where it is read
    # through the block scratch, i.e. with extra blocks); 50 is 6 short: left as it is
    from moenerf.fields.encoding import _aligned_params

    m = MLP([39, 63, 63, 50, 3])
    params = list(m.parameters())
    shapes = [tuple(t.shape) for t in _aligned_params(params, pad_input=True)]
    assert shapes == [(64, 40), (64,), (64, 64), (64,), (50, 64), (50,), (3, 50), (3,)]
    assert tuple(_aligned_params(params, pad_input=False)[0].shape) == (64, 39)
    padded = _aligned_params(params, pad_input=True)
    assert torch.equal(padded[0][:63, :39], params[0].detach()) and not padded[0][63:].any() and not padded[0][:, 39:].any()
    assert not padded[1][63:].any()


# ---- view blocks given once per run of rows (encoding.row_groups, MLP(..., groups=)) -------------

def test_row_groups_finds_the_runs_of_equal_consecutive_rows():
    from moenerf.fields.encoding import row_groups

    d = torch.tensor([[0.0, 0, 1], [0, 0, 1], [0, 1, 0], [0, 1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]])
    g = row_groups(d)
    assert g.index.tolist() == [0, 0, 1, 1, 1, 2, 2]  # a direction seen again later is a new run
    assert g.first.tolist() == [0, 2, 5]
    assert torch.equal(d.index_select(0, g.first).index_select(0, g.index), d)  # copies of rows: the same bits
    # more runs than half the rows: grouping would not pay
    assert row_groups(torch.randn(10, 3)) is None
    assert row_groups(torch.ones(1, 3)) is None
    # NaN never equals itself: each NaN row is a run of its own, the rest still grouped
    nan = torch.tensor([[1.0, 0, 0]] * 4 + [[float("nan"), 0, 0]] * 2 + [[0, 1.0, 0]] * 4)
    assert row_groups(nan).index.tolist() == [0, 0, 0, 0, 1, 2, 3, 3, 3, 3]


def _ray_batch(dtype, rays: int = 40, rows: int = 350, seed: int = 0):
    """Directions of ``rays`` rays, each repeated over a run of rows as the renderer packs them."""
    gen = torch.Generator().manual_seed(seed)
    counts = torch.randint(1, 20, (rays,), generator=gen)
    counts = counts * rows // counts.sum() + 1
    ray_of_row = torch.repeat_interleave(torch.arange(rays), counts)
    dirs = torch.nn.functional.normalize(torch.randn(rays, 3, generator=gen, dtype=dtype), dim=1)
    return dirs.index_select(0, ray_of_row)


@pytest.mark.parametrize("block_rows", [8192, 64])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("widths,freqs", [([39, 63, 63, 3], 4), ([39, 64, 64, 3], 4), ([35, 8, 8, 3], 4), ([23, 16, 3], 2),
                                          ([17, 3], 2)])
def test_mlp_with_view_blocks_per_run_matches_the_plain_stack(monkeypatch, block_rows, dtype, widths, freqs):
    # the first layer's product with the view encoding once per run of rows, added to each row's
    # own: the same sums in another order (float64 1e-10, float32 1e-5), forward, every gradient
    # (the input, the weights including the view columns, the biases) and the no-grad forward;
    # blocks of 64 rows: 5 blocks and a ragged sixth (the per-run term's gradient summed over blocks)
    import moenerf.fields.encoding as encoding
    from moenerf.fields.encoding import row_groups

    monkeypatch.setattr(encoding, "_MLP_ROWS", block_rows)
    torch.manual_seed(7)
    m = MLP(widths).to(dtype)
    tol = F64 if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    d = _ray_batch(dtype)
    runs = row_groups(d)
    assert runs is not None and runs.first.shape[0] == 40
    view_rows = positional_encoding(d, freqs)
    view_runs = positional_encoding(d.index_select(0, runs.first), freqs)
    x = torch.randn(d.shape[0], widths[0] - view_rows.shape[1], dtype=dtype, requires_grad=True)
    ref = plain_mlp(m, torch.cat([x, view_rows], dim=1))
    g = _assert_same_outputs_and_gradients(m(x, view_runs, groups=runs), ref, [x, *m.parameters()], tol)
    with torch.no_grad():
        torch.testing.assert_close(m(x, view_runs, groups=runs), ref, **tol)
    # the parameters frozen: the input's gradient alone
    m.requires_grad_(False)
    (gx,) = torch.autograd.grad(m(x, view_runs, groups=runs), x, g)
    (gx_ref,) = torch.autograd.grad(plain_mlp(m, torch.cat([x, view_rows], 1)), x, g)
    torch.testing.assert_close(gx, gx_ref, **tol)


def test_mlp_groups_need_one_block_row_per_run():
    from moenerf.fields.encoding import row_groups

    d = _ray_batch(torch.float32)
    runs = row_groups(d)
    m = MLP([12 + 3, 8, 3])
    with pytest.raises(ValueError, match="one row per group"):
        m(torch.randn(d.shape[0], 12), d, groups=runs)  # per-row blocks given with runs
    with pytest.raises(ValueError, match="groups index"):
        m(torch.randn(d.shape[0] - 1, 12), d.index_select(0, runs.first), groups=runs)  # rows that are not the runs'


def test_dense_field_colour_per_run_matches_per_row(monkeypatch):
    # the dense expert's colour with the view encoding once per ray (the renderer's packed
    # samples) against the same field with grouping off: outputs and every gradient agree
    import moenerf.fields.encoding as encoding
    from moenerf.fields.dense_grid import DenseGridField

    torch.manual_seed(8)
    field = DenseGridField([[-1.0] * 3, [1.0] * 3], num_voxels=12**3, mlp_hidden=31, upsample_steps=[])
    with torch.no_grad():
        field.feature_grid.grid.normal_()
        field.density_grid.grid.normal_()
    d = _ray_batch(torch.float32, rays=30, rows=400, seed=1)
    x = torch.rand(d.shape[0], 3) * 1.8 - 0.9
    assert encoding.row_groups(d) is not None

    def run():
        field.zero_grad(set_to_none=True)
        rgb, sigma = field(x, d)
        (rgb.square().sum() + sigma.sum()).backward()
        return rgb.detach(), sigma.detach(), [p.grad.clone() for p in field.parameters()]

    grouped = run()
    monkeypatch.setattr(encoding, "row_groups", lambda *a, **k: None)
    per_row = run()
    torch.testing.assert_close(grouped[0], per_row[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grouped[1], per_row[1])  # density does not read the view
    for a, b in zip(grouped[2], per_row[2]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_a_hand_edited_mlp_given_groups_runs_the_plain_stack_on_the_rows():
    # a layer appended by hand: the per-run blocks are spread back over their rows and the stack
    # runs module by module, the same computation as with per-row blocks (the same bits)
    from moenerf.fields.encoding import row_groups

    m = MLP([15, 8, 3])
    m.append(nn.Sigmoid())
    d = _ray_batch(torch.float32, rays=10, rows=60)
    runs = row_groups(d)
    x = torch.randn(d.shape[0], 12)
    assert torch.equal(m(x, d.index_select(0, runs.first), groups=runs), m(x, d))
