"""The Instant-NGP-style hash-grid expert, its hash encoding and the SH view encoding."""

import itertools
import math

import pytest
import torch
import torch.nn.functional as F
from torch.func import functional_call
from torch.utils.flop_counter import FlopCounterMode

from moenerf import cost
from moenerf.fields import build_field, families
from moenerf.fields.checkpoint import load_checkpoint, save_checkpoint
from moenerf.fields.encoding import spherical_harmonics, spherical_harmonics_dim
from moenerf.fields.hash_grid import HASH_PRIMES, HashEncoding, HashGridField, level_resolutions, trunc_exp

AABB = [[-1.0, -1.0, -0.5], [1.0, 1.0, 0.5]]


def small(**kw):
    args = dict(aabb=AABB, levels=4, features_per_level=2, log2_table_size=10, base_resolution=4, finest_resolution=32,
                geo_features=3, density_hidden=8, color_hidden=8, color_layers=2, sh_degree=2)
    return build_field("hash", **{**args, **kw})


def reference_encoding(enc: HashEncoding, xn: torch.Tensor) -> torch.Tensor:
    """Level by level, corner by corner, straight from the paper's definitions."""
    out = []
    inside = (xn.abs() <= 1).all(-1, keepdim=True)
    x = xn.clamp(-1, 1)
    for lvl, r in enumerate(enc.level_res):
        rr = torch.tensor(r, dtype=xn.dtype)
        pos = (x + 1) / 2 * rr
        b = torch.minimum(pos.floor(), rr - 1)
        frac = pos - b
        b = b.long()
        acc = 0
        for corner in itertools.product([0, 1], repeat=3):
            c = b + torch.tensor(corner)
            if enc.dense_levels[lvl]:
                ix = c[:, 0] + c[:, 1] * (r[0] + 1) + c[:, 2] * (r[0] + 1) * (r[1] + 1)
            else:
                ix = (c[:, 0] * HASH_PRIMES[0] ^ c[:, 1] * HASH_PRIMES[1] ^ c[:, 2] * HASH_PRIMES[2]) % (1 << enc.log2_table_size)
            w = torch.where(torch.tensor(corner, dtype=torch.bool), frac, 1 - frac).prod(-1)
            acc = acc + w[:, None] * enc.table[enc.level_offsets[lvl] + ix]
        out.append(acc)
    return torch.cat(out, dim=1) * inside


def test_registered():
    assert families()["hash"] is HashGridField


def test_level_resolutions_follow_the_growth_factor():
    # b = exp((ln 128 - ln 16) / 3) = 2
    assert level_resolutions(4, 16, 128) == [16, 32, 64, 128]
    assert level_resolutions(1, 16, 512) == [16]
    with pytest.raises(ValueError, match="N_min <= N_max"):
        level_resolutions(4, 64, 32)


def test_dense_indexing_exactly_when_the_level_fits_the_table():
    enc = HashEncoding(levels=4, features_per_level=2, log2_table_size=12, base_resolution=4, finest_resolution=32)
    # levels 4, 8, 16, 32: (N+1)^3 = 125, 729, 4913, 35937 against 2^12 = 4096
    assert enc.level_res == [[4, 4, 4], [8, 8, 8], [16, 16, 16], [32, 32, 32]]
    assert enc.dense_levels == [True, True, False, False]
    assert enc.table.shape == (125 + 729 + 4096 + 4096, 2)
    # hashed levels come first in the table, at multiples of 2^T
    assert enc.level_offsets == [8192, 8192 + 125, 0, 4096]


def test_encoding_matches_the_paper_definition_with_dense_and_hashed_levels():
    enc = HashEncoding(4, 2, 8, 2, 12, axis_scale=(1.0, 0.5, 1.0)).double()
    assert any(enc.dense_levels) and not all(enc.dense_levels)
    with torch.no_grad():
        enc.table.normal_()  # O(1) entries, so an absolute tolerance means the same on every level
    xn = torch.rand(300, 3, dtype=torch.float64) * 2.4 - 1.2  # some outside the box
    # Two different float64 computations (embedding_bag's weighted sum against a multiply-and-sum
    # corner by corner) differ in the last bits, by platform (one ulp on aarch64).  A wrong corner,
    # weight or hash moves an entry by O(1) * a weight far above 1e-10; rounding stays near 1e-15.
    torch.testing.assert_close(enc(xn), reference_encoding(enc, xn), rtol=1e-10, atol=1e-12)


def test_spatial_hash_of_one_vertex_by_hand():
    enc = HashEncoding(levels=1, features_per_level=1, log2_table_size=4, base_resolution=8, finest_resolution=8).double()
    assert enc.dense_levels == [False]  # 9^3 > 16
    with torch.no_grad():
        enc.table.copy_(torch.arange(16, dtype=torch.float64)[:, None])
    # vertex (1, 1, 1) = xn -1 + 2/8; hash = 1 ^ 2654435761 ^ 805459861 mod 16
    h = (1 ^ 2654435761 ^ 805459861) % 16
    xn = torch.full((1, 3), -1 + 2 / 8, dtype=torch.float64)
    # exact on purpose: xn is a vertex in binary (weights exactly 1 and 0) and the entries are
    # small integers, so every IEEE machine computes exactly h
    assert enc(xn).item() == h


def test_gradcheck_in_table_and_positions():
    enc = HashEncoding(2, 2, 5, 2, 5).double()  # a dense level (27 vertices) and a hashed one (216 > 32)
    assert enc.dense_levels == [True, False]
    x = (torch.rand(5, 3, dtype=torch.float64) * 1.8 - 0.9).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: enc(x), (x,))
    table = enc.table.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda t: functional_call(enc, {"table": t}, (x.detach(),)), (table,))


def test_vertices_and_box_corners_read_one_entry_with_weight_one():
    enc = HashEncoding(levels=2, features_per_level=2, log2_table_size=6, base_resolution=2, finest_resolution=4).double()
    corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=3)), dtype=torch.float64)
    interior = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, -1.0]], dtype=torch.float64)  # vertices of both levels (N = 2, 4)
    xn = torch.cat([corners, interior])
    out = enc(xn)
    # two different computations of the same value: close, not bit-equal (see the test above)
    torch.testing.assert_close(out, reference_encoding(enc, xn), rtol=1e-10, atol=1e-12)
    for lvl, r in enumerate(enc.level_res):
        v = ((xn + 1) / 2 * torch.tensor(r, dtype=torch.float64)).round().long()
        if enc.dense_levels[lvl]:
            ix = v[:, 0] + v[:, 1] * (r[0] + 1) + v[:, 2] * (r[0] + 1) * (r[1] + 1)
        else:
            ix = (v[:, 0] ^ v[:, 1] * HASH_PRIMES[1] ^ v[:, 2] * HASH_PRIMES[2]) % 64
        # exact on purpose (the property): at a vertex the weights are exactly 1 and 0, so the
        # output is the stored entry bit for bit (1 * v and v + 0 * u are exact in IEEE arithmetic)
        assert torch.equal(out[:, 2 * lvl : 2 * lvl + 2], enc.table[enc.level_offsets[lvl] + ix])


def test_points_outside_the_box_read_zero_and_have_zero_density():
    enc = HashEncoding(2, 2, 8, 2, 8)
    # exact zeros on purpose: outside the box every weight is 0, not merely small
    assert torch.equal(enc(torch.tensor([[1.2, 0.0, 0.0], [0.0, 0.0, -3.0]])), torch.zeros(2, 4))
    f = small()
    x = torch.tensor([[1.5, 0.0, 0.0], [0.0, 0.0, 0.6], [-2.0, -2.0, -2.0]])
    assert torch.equal(f.density(x), torch.zeros(3))
    rgb, sigma = f(x, F.normalize(torch.randn(3, 3), dim=-1))
    assert torch.equal(sigma, torch.zeros(3)) and torch.isfinite(rgb).all()


def test_hash_collisions_share_an_entry_and_accumulate_gradients():
    enc = HashEncoding(levels=1, features_per_level=1, log2_table_size=2, base_resolution=6, finest_resolution=6).double()
    assert enc.dense_levels == [False]  # 7^3 vertices into 4 entries: collisions everywhere
    grid = torch.stack(torch.meshgrid(*[torch.arange(7)] * 3, indexing="ij"), -1).reshape(-1, 3)
    h = (grid[:, 0] ^ grid[:, 1] * HASH_PRIMES[1] ^ grid[:, 2] * HASH_PRIMES[2]) % 4
    a, b = grid[h == 0][:2]  # two distinct vertices, one entry
    assert not torch.equal(a, b)
    xn = torch.stack([a, b]).double() / 6 * 2 - 1
    with torch.no_grad():
        enc.table.copy_(torch.tensor([[3.0], [5.0], [7.0], [11.0]], dtype=torch.float64))
    out = enc(xn)
    # exact on purpose: vertices read one integer entry with weight exactly 1 (and sum integer grads)
    assert out[0].item() == out[1].item() == 3.0
    out.sum().backward()
    assert enc.table.grad[0].item() == 2.0 and enc.table.grad[1:].abs().sum() == 0
    # an arbitrary batch at T = 2 stays finite, and every gradient is the sum over its users
    enc.table.grad = None
    x = torch.rand(500, 3, dtype=torch.float64) * 2 - 1
    y = enc(x)
    y.sum().backward()
    assert torch.isfinite(y).all() and enc.table.grad.sum().item() == pytest.approx(500.0)  # weights sum to 1


def test_chunked_encoding_equals_one_pass():
    enc = HashEncoding(4, 2, 8, 2, 16)
    x = torch.rand(1000, 3) * 2 - 1
    whole = enc(x)
    enc.max_entries = 8 * 4 * 64  # 64 points per chunk
    # Rows are independent, but a vectorised kernel may round a row differently by where it falls
    # in the batch (SIMD body vs tail); a chunking bug (a shifted or dropped chunk) moves a row by
    # the size of the features themselves (~1e-4 at this init), far above float32 rounding of them.
    torch.testing.assert_close(enc(x), whole, rtol=1e-5, atol=1e-9)


def test_trunc_exp_is_safe_and_exp_below_the_cap():
    s = torch.tensor([-5.0, 0.0, 3.0, 15.0, 100.0, 1e30], requires_grad=True)
    sigma = trunc_exp(s)
    assert torch.isfinite(sigma).all()
    assert torch.allclose(sigma[:3], torch.exp(s[:3].detach()))
    assert sigma[4].item() == pytest.approx(math.exp(15.0), rel=1e-6)
    sigma.sum().backward()
    assert torch.isfinite(s.grad).all() and (s.grad > 0).all()


def test_spherical_harmonics_are_orthonormal():
    # a Fibonacci sphere: near-uniform, deterministic quadrature
    n = 20000
    k = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5**0.5) * k
    r = (1 - z**2).sqrt()
    d = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    y = spherical_harmonics(d, 4)
    assert y.shape == (n, 16) == (n, spherical_harmonics_dim(4))
    gram = y.T @ y * (4 * math.pi / n)
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=1e-3)
    # degree 2 is a prefix of degree 4; same formula on a smaller batch, compared at float64
    # rounding (a wrong basis function would be off by O(1))
    torch.testing.assert_close(spherical_harmonics(d[:5], 2), y[:5, :4], rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="degree"):
        spherical_harmonics(d, 5)


def test_forward_shapes_ranges_and_empty_input():
    f = small()
    x, d = torch.rand(7, 3) - 0.5, F.normalize(torch.randn(7, 3), dim=-1)
    rgb, sigma = f(x, d)
    assert rgb.shape == (7, 3) and sigma.shape == (7,)
    assert ((rgb >= 0) & (rgb <= 1)).all() and (sigma >= 0).all()
    rgb0, sigma0 = f(torch.zeros(0, 3), torch.zeros(0, 3))
    assert rgb0.shape == (0, 3) and sigma0.shape == (0,)
    assert f.density(torch.zeros(0, 3)).shape == (0,)
    assert torch.allclose(f(x, d)[1], f.density(x))
    g = small(density_activation="softplus")
    assert (g.density(x) > 0).all()


@pytest.mark.parametrize("activation", ["trunc_exp", "softplus"])
def test_alpha_init_sets_the_initial_density(activation):
    f = small(alpha_init=1e-2, density_activation=activation, sampling_resolution=16)
    with torch.no_grad():
        f.density_net[-1].weight[0].zero_()  # the log-density output is then its bias alone
    sigma = f.density(torch.rand(20, 3) - 0.5)
    voxel = 2.0 / 16  # 16 sampling cells on the 2-unit axis (cubic voxels)
    assert torch.allclose(1 - torch.exp(-sigma * voxel), torch.full_like(sigma, 1e-2), rtol=1e-4)
    with pytest.raises(ValueError, match="alpha_init"):
        small(alpha_init=0.0)


def test_flops_per_point_hand_count_and_counters_agree():
    f = small(levels=4, features_per_level=2, geo_features=3, density_hidden=8, color_hidden=8, color_layers=2, sh_degree=2)
    # encoding: 4 levels x (2*8*2 interpolation + 8*3*2 hashing) = 4 * 80 = 320
    # density MLP 8 -> 8 -> 4: 2*(64 + 32) = 192; colour MLP (4 + 4 SH) -> 8 -> 8 -> 3: 2*(64 + 64 + 24) = 304
    assert f.flops_per_point() == {"forward": float(320 + 192 + 304), "density": float(320 + 192)}
    x, d = torch.rand(64, 3) - 0.5, F.normalize(torch.randn(64, 3), dim=-1)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        f(x, d)
    assert counter.get_total_flops() == 64 * (192 + 304)  # the matmuls
    with cost.FlopMeter() as meter, torch.no_grad():
        f(x, d)
        f.density(x[:9])
    assert meter.points == {"hash.forward": 64, "hash.density": 9}
    assert meter.flops["hash.forward"] == 64 * 816 and meter.flops["hash.density"] == 9 * 512


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    f = small()
    with torch.no_grad():
        f.encoding.table.normal_()
    x, d = torch.rand(40, 3) - 0.5, F.normalize(torch.randn(40, 3), dim=-1)
    save_checkpoint(tmp_path / "f.pt", f)
    g, _ = load_checkpoint(tmp_path / "f.pt")
    assert type(g) is HashGridField and g.resolution() == f.resolution()
    with torch.no_grad():
        a, b = f(x, d), g(x, d)
    # bit-exact on purpose: the same computation on the same (reloaded) parameters
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_resolution_table_init_and_param_groups():
    f = small()
    res = f.resolution()
    assert res["finest_level"] == [32, 32, 16]  # cubic world voxels over a 2 x 2 x 1 box
    assert res["voxel_grid"] == [16, 16, 8]  # sampling: half-voxel steps are one finest cell
    assert small(sampling_resolution=64).resolution()["voxel_grid"] == [64, 64, 32]
    assert res["finest_resolution"] == 32 and res["log2_table_size"] == 10
    assert f.encoding.table.abs().max() <= 1e-4
    groups = f.param_groups()
    assert [g["name"] for g in groups] == ["hash_table", "mlp"]
    assert all(g["lr"] == 1e-2 and g["eps"] == 1e-15 for g in groups)
    assert sorted(id(p) for g in groups for p in g["params"]) == sorted(id(p) for p in f.parameters())


def test_scale_capacity_grows_the_table_and_the_finest_level():
    base = small(levels=8, log2_table_size=12, base_resolution=8, finest_resolution=128)
    kwargs = HashGridField.scale_capacity(base.init_kwargs(), 2.0)
    assert kwargs["log2_table_size"] == 13
    assert kwargs["finest_resolution"] == round(128 * 2 ** (1 / 3))
    bigger = build_field("hash", **kwargs)
    assert bigger.num_parameters() / base.num_parameters() == pytest.approx(2.0, rel=0.15)


def test_bad_arguments_are_one_line_errors():
    with pytest.raises(ValueError, match="density_activation"):
        small(density_activation="relu")
    with pytest.raises(ValueError, match="log2_table_size"):
        HashEncoding(log2_table_size=0)


@pytest.mark.slow
def test_fitting_a_smooth_field_drives_the_loss_down():
    """A few hundred Adam steps on the iNGP learning rates fit a known smooth density and colour."""
    torch.manual_seed(0)
    f = small(levels=6, log2_table_size=12, base_resolution=4, finest_resolution=32, geo_features=7, density_hidden=32,
              color_hidden=32)
    x = (torch.rand(2048, 3) * 2 - 1) * torch.tensor([0.9, 0.9, 0.45])
    d = F.normalize(torch.randn(2048, 3), dim=-1)
    target_sigma = 5.0 * torch.exp(-4.0 * (x**2).sum(-1))
    target_rgb = 0.5 + 0.4 * torch.stack([torch.sin(2 * x[:, 0]), torch.cos(2 * x[:, 1]), x[:, 2] + d[:, 2] * 0.2], -1)
    opt = torch.optim.Adam(f.param_groups(), betas=(0.9, 0.99))

    def loss_fn():
        rgb, sigma = f(x, d)
        return ((rgb - target_rgb) ** 2).mean() + ((sigma.log1p() - target_sigma.log1p()) ** 2).mean()

    with torch.no_grad():
        first = float(loss_fn())
    for _ in range(300):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = float(loss_fn())
    assert math.isfinite(last) and last < 0.1 * first


def _plain_chunks(enc: HashEncoding, xn: torch.Tensor) -> torch.Tensor:
    """The plain composition the table-only path replaces: per chunk, weighted_row_gather on the
    level-major stencils (autograd's own backward: a bincount per channel per chunk, the chunks'
    tables summed), transposed to [P, L*F] and concatenated."""
    chunk = enc._chunk_points()
    return torch.cat([enc._encode(xn[s : s + chunk]) for s in range(0, xn.shape[0], chunk)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("features", [4, 2, 3])  # rows of 16 / 8 bytes move as one element; 3 (12 bytes) the plain copy
def test_table_only_path_matches_the_plain_chunks_outputs_and_gradients(dtype, features):
    torch.manual_seed(0)
    enc = HashEncoding(4, features, 9, 3, 24, axis_scale=(1.0, 0.6, 1.0)).to(dtype)
    assert any(enc.dense_levels) and not all(enc.dense_levels)
    with torch.no_grad():
        enc.table.normal_()  # O(1) entries and gradients, so the tolerances below are relative ones
    enc.max_entries = 8 * 4 * 100  # 100 points per chunk: 7 chunks, the last one ragged
    xn = torch.rand(650, 3, dtype=dtype) * 2.2 - 1.1  # some outside the box
    g = torch.randn(650, enc.out_dim, dtype=dtype)
    out = enc(xn)
    assert out.grad_fn is not None and "HashGather" in type(out.grad_fn).__name__
    out.backward(g)
    grad = enc.table.grad.clone()
    enc.table.grad = None
    ref = _plain_chunks(enc, xn)
    ref.backward(g)
    # The forward is the same per-chunk embedding_bag and a transposing copy; rounding can only
    # differ by where a row falls in a vectorised kernel.  The gradient sums the same products in
    # another order (one histogram over the batch instead of one per chunk, then summed): a
    # row's sum of up to a few hundred O(1) terms differs by rounding, ~1e-6 relative in float32
    # and ~1e-15 in float64; a wrong row, weight or chunk offset moves entries by O(1).
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out, ref, **tol)
    torch.testing.assert_close(grad, enc.table.grad, **tol)
    with torch.no_grad():  # the no-grad path (render) reads the same
        torch.testing.assert_close(enc(xn), ref, **tol)


def test_table_only_path_against_the_paper_definition_in_one_chunk():
    enc = HashEncoding(3, 4, 7, 2, 10).double()
    with torch.no_grad():
        enc.table.normal_()
    xn = torch.rand(200, 3, dtype=torch.float64) * 2 - 1
    g = torch.randn(200, enc.out_dim, dtype=torch.float64)
    enc(xn).backward(g)
    grad = enc.table.grad.clone()
    enc.table.grad = None
    reference_encoding(enc, xn).backward(g)
    # two float64 computations of the same sums (see the paper-definition test above)
    torch.testing.assert_close(grad, enc.table.grad, rtol=1e-10, atol=1e-12)


def test_positions_that_need_a_gradient_take_the_plain_path():
    enc = HashEncoding(2, 4, 6, 2, 8).double()
    x = (torch.rand(30, 3, dtype=torch.float64) * 1.8 - 0.9).requires_grad_()
    out = enc(x)
    assert "HashGather" not in type(out.grad_fn).__name__
    out.sum().backward()
    assert x.grad is not None and enc.table.grad is not None


def test_int32_hash_terms_and_the_int64_fallback_give_the_same_rows():
    # primes reduced mod 2^T keep every product in int32 for the defaults; a large level at a
    # large T (4096 * 2^20 >= 2^31) takes int64 products of the full primes.  Both must index the
    # same rows as the paper's hash computed in Python integers.
    for levels, t, n_min, n_max in [(8, 18, 16, 256), (2, 20, 1024, 4096)]:
        enc = HashEncoding(levels, 1, t, n_min, n_max)
        mult = enc._constants(torch.device("cpu"), torch.float32)[1]
        assert mult.dtype == (torch.int32 if (levels, t) == (8, 18) else torch.int64)
        xn = torch.rand(64, 3) * 2 - 1
        idx, _ = enc.corners(xn)
        lvl = levels - 1  # the finest, hashed level
        assert not enc.dense_levels[lvl]
        r = enc.level_res[lvl]
        pos = ((xn.double() + 1) / 2 * torch.tensor(r, dtype=torch.float64))
        b = torch.minimum(pos.floor(), torch.tensor(r, dtype=torch.float64) - 1).long()
        got = idx.view(levels, 64, 8)[lvl]
        for p in range(0, 64, 7):
            for c, (i, j, k) in enumerate(itertools.product([0, 1], repeat=3)):
                v = [int(b[p, 0]) + i, int(b[p, 1]) + j, int(b[p, 2]) + k]
                h = (v[0] * HASH_PRIMES[0] ^ v[1] * HASH_PRIMES[1] ^ v[2] * HASH_PRIMES[2]) % (1 << t)
                assert int(got[p, c]) == enc.level_offsets[lvl] + h  # integers: exact on purpose
