"""Building blocks shared by field families (and the gate): encodings and grids."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from moenerf.fields import native


def positional_encoding(x: Tensor, num_freqs: int) -> Tensor:
    """[x, sin(2^l x), cos(2^l x)] for l < num_freqs (NeRF/DVGO view encoding): [P, D*(1+2L)].

    Within each block the frequencies run fastest (x_0 at 2^0, 2^1, ..., then x_1, ...).  The
    blocks are written straight into one output; for an input of two dimensions that needs a
    gradient, the backward pass (:class:`_PositionalEncoding`) reads the sines and cosines back
    from the output instead of evaluating them again."""
    if num_freqs == 0:
        return x
    if x.dim() == 2 and torch.is_grad_enabled() and x.requires_grad:
        return _PositionalEncoding.apply(x, num_freqs)
    if x.dim() != 2:
        freqs = 2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)
        scaled = (x[..., None] * freqs).flatten(-2)
        return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=-1)
    return _positional_encoding_2d(x, num_freqs)


def _positional_encoding_2d(x: Tensor, num_freqs: int) -> Tensor:
    """The [x, sin, cos] blocks of a [P, D] input.  sin and cos are evaluated at every fourth
    octave only (2^0, 2^4, ...); the octaves between come from the double-angle recurrences
    sin 2a = 2 sin a cos a and cos 2a = 1 - 2 sin^2 a, exact in real arithmetic.  In float32
    their absolute error grows about 2.5-fold per octave: 1.6e-7 at 2^1 and 1.1e-6 at 2^3 over
    |x| <= 4, against 4e-8 for sin and cos evaluated directly (tests/test_fused_layers.py).
    Each frequency is computed contiguous and copied once into its strided column: elementwise
    ops on the strided columns of the output (inner stride ``num_freqs``) do not vectorise,
    copies do."""
    p, dim = x.shape
    span = dim * num_freqs
    out = x.new_empty(p, dim * (1 + 2 * num_freqs))
    one = x.new_ones(())
    sines, cosines = [], []
    for l in range(num_freqs):
        if l % _PE_RESTART == 0:  # evaluated directly: the recurrence's error starts over
            scaled = x * 2.0**l if l else x
            s, c = torch.sin(scaled), torch.cos(scaled)
        else:
            s, c = torch.mul(s, c).mul_(2.0), torch.addcmul(one, s, s, value=-2.0)
        sines.append(s)
        cosines.append(c)
    if native.applies_to_encoding(x, out):  # the copies into the strided columns in one C pass
        native.encoding_rows(x, sines, cosines, out)
        return out
    out[:, :dim] = x
    sin = out[:, dim : dim + span].view(p, dim, num_freqs)
    cos = out[:, dim + span :].view(p, dim, num_freqs)
    for l in range(num_freqs):
        sin[:, :, l] = sines[l]
        cos[:, :, l] = cosines[l]
    return out


_PE_RESTART = 4  # octaves per direct sin/cos evaluation in _positional_encoding_2d


class _PositionalEncoding(torch.autograd.Function):
    """d/dx sin(f x) = f cos(f x) and d/dx cos(f x) = -f sin(f x), both read from the saved output."""

    @staticmethod
    def forward(ctx, x: Tensor, num_freqs: int) -> Tensor:
        out = _positional_encoding_2d(x, num_freqs)
        ctx.num_freqs = num_freqs
        ctx.save_for_backward(out)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        (out,) = ctx.saved_tensors
        nf = ctx.num_freqs
        p, dim = out.shape[0], out.shape[1] // (1 + 2 * nf)
        span = dim * nf
        sin, cos = out[:, dim : dim + span], out[:, dim + span :]
        t = g[:, dim : dim + span] * cos
        t.addcmul_(g[:, dim + span :], sin, value=-1.0)
        t = t.view(p, dim, nf)
        # sum_l 2^l t[:, :, l], one strided read per frequency (a broadcast multiply and a sum
        # over a trailing axis of size nf do not vectorise)
        grad = torch.add(g[:, :dim], t[:, :, 0])
        for l in range(1, nf):
            grad.add_(t[:, :, l], alpha=2.0**l)
        return grad, None


def positional_encoding_dim(dim: int, num_freqs: int) -> int:
    return dim * (1 + 2 * num_freqs)


def trilinear_corners(xn: Tensor, shape: tuple[int, int, int], with_stencil: bool = False):
    """The 8 vertices of each point's cell in a vertex grid of ``shape`` over [-1, 1]^3 and their
    trilinear weights: rows [P, 8] (vertex (i, j, k) is row (i * ny + j) * nz + k; x indexes i)
    and weights [P, 8].

    ``grid_sample(align_corners=True, padding_mode="zeros")`` semantics, exactly: a vertex outside
    the grid reads zero, so a point more than one cell outside reads zero and a point within one
    cell of a face blends the face's values with zero.  Such vertices get weight 0 and a clamped
    (valid) row.  The arithmetic runs axis by axis on [P] vectors and the 8 products are stacked
    once: elementwise ops over a [P, 3] (or [P, 2, 2, 2]) layout loop over a tiny inner dimension
    and do not vectorise.  Rows are int32 (sorting them in the backward pass is about twice as
    fast as int64) while the grid has < 2^31 vertices.
    With ``with_stencil``: (idx, w, stencil), the stencil of :func:`weighted_row_gather`
    (corner k at a constant offset from corner 0) where every point has all 8 vertices inside
    the grid, else None.
    """
    itype = torch.int32 if shape[0] * shape[1] * shape[2] < 2**31 else torch.int64
    strides = (shape[1] * shape[2], shape[2], 1)
    inside = min(shape) >= 2
    rows, weights = [], []
    for axis in range(3):
        n = shape[axis]
        u = (xn[:, axis] + 1.0) * (0.5 * (n - 1))  # vertex units
        lo = u.floor()
        if bool(((u >= 0) & (u <= n - 1)).all()):  # every point inside the grid: the common case
            # the last vertex (u = n - 1) as the far end of the last cell: weight 0 on its left
            # vertex, 1 on it, the value grid_sample reads there, and all 8 vertices in the grid
            lo = lo.clamp_(max=n - 2)
            f = u - lo
            w_lo, w_hi = 1.0 - f, f
            i_lo = lo.to(itype)
            i_hi = i_lo + 1
        else:  # points near or beyond a face
            f = u - lo
            inside = False
            zero = torch.zeros_like(f)
            w_lo = torch.where((lo >= 0) & (lo <= n - 1), 1.0 - f, zero)
            w_hi = torch.where((lo >= -1) & (lo <= n - 2), f, zero)
            lo_i = lo.clamp(min=-1, max=n).to(itype)  # bounded before the cast (NaN -> 0 weight anyway)
            i_lo, i_hi = lo_i.clamp(min=0, max=n - 1), (lo_i + 1).clamp(min=0, max=n - 1)
        if strides[axis] != 1:
            i_lo, i_hi = i_lo * strides[axis], i_hi * strides[axis]
        rows.append((i_lo, i_hi))
        weights.append((w_lo, w_hi))
    (x0, x1), (y0, y1), (z0, z1) = rows
    (a0, a1), (b0, b1), (c0, c1) = weights
    xy_rows = (x0 + y0, x0 + y1, x1 + y0, x1 + y1)
    xy_weights = (a0 * b0, a0 * b1, a1 * b0, a1 * b1)
    # each product written straight into its column (torch.stack(dim=1) of [P] vectors is ~50x slower)
    idx = torch.empty(xn.shape[0], 8, dtype=itype, device=xn.device)
    w = torch.empty(xn.shape[0], 8, dtype=xn.dtype, device=xn.device)
    for k in range(8):
        torch.add(xy_rows[k // 2], (z0, z1)[k % 2], out=idx[:, k])
        torch.mul(xy_weights[k // 2], (c0, c1)[k % 2], out=w[:, k])
    if not with_stencil:
        return idx, w
    sx, sy, _ = strides
    offsets = tuple(i * sx + j * sy + k for i in (0, 1) for j in (0, 1) for k in (0, 1))
    return idx, w, (((0, shape[0] * shape[1] * shape[2], offsets),) if inside else None)


class DenseGrid(nn.Module):
    """A dense C-channel voxel grid over [-1, 1]^3, read by trilinear interpolation.

    Values sit on the grid's vertices (``align_corners=True``: the corner voxels'
    centres are the box corners); points outside the box read zeros.

    Layout: ``grid`` is a contiguous [1, nx, ny, nz, C] parameter, *channels last* (x indexes
    the first spatial axis): a vertex's C values are adjacent in memory, so one lookup reads 8
    rows of C floats instead of 8 x C scattered floats.  Reads go through
    :func:`trilinear_corners` and :func:`weighted_row_gather` on its [nx*ny*nz, C] view; with 12
    channels on the CPU that is several times faster, forward and backward, than ``grid_sample``
    on a channels-first grid (``bench/bench_families.py``).  A one-channel grid (density) is read
    with ``grid_sample``, which is the faster of the two there.  The parameter is contiguous, not a
    channels-last *memory format* of a [1, C, ...] tensor: fused Adam copies such tensors each
    step.  ``channels_first()`` gives the [1, C, nx, ny, nz] view ``F.interpolate`` wants.
    Checkpoints of the earlier channels-first layout (state-dict version 1) load converted.
    """

    _version = 2  # 1: grid was [1, C, nx, ny, nz]

    def __init__(self, channels: int, shape: list[int] | tuple[int, int, int], init_std: float = 0.0) -> None:
        super().__init__()
        self.channels = int(channels)
        self.shape = tuple(int(s) for s in shape)
        grid = torch.zeros(1, *self.shape, self.channels)
        if init_std > 0:
            grid.normal_(0.0, init_std)
        self.grid = nn.Parameter(grid)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, *args, **kwargs) -> None:
        # moenerf's checkpoints keep a plain dict (no version metadata): the layout is told by the
        # shape, [1, C, nx, ny, nz] where this grid is [1, nx, ny, nz, C]; where both read the same
        # (C == nx == ny == nz) the version decides when there is one, else the current layout
        key = prefix + "grid"
        value = state_dict.get(key)
        if isinstance(value, Tensor) and value.dim() == 5:
            old_shape, new_shape = (1, self.channels, *self.shape), (1, *self.shape, self.channels)
            old = tuple(value.shape) == old_shape and (old_shape != new_shape or (local_metadata or {}).get("version", 2) < 2)
            if old:
                state_dict[key] = value.permute(0, 2, 3, 4, 1).contiguous()
        super()._load_from_state_dict(state_dict, prefix, local_metadata, *args, **kwargs)

    def channels_first(self) -> Tensor:
        """The grid as a [1, C, nx, ny, nz] view (what ``F.interpolate``/``grid_sample`` take)."""
        return self.grid.permute(0, 4, 1, 2, 3)

    def table(self) -> Tensor:
        """The grid as rows [nx*ny*nz, C] (vertex (i, j, k) is row (i * ny + j) * nz + k): a view."""
        return self.grid.view(-1, self.channels)

    def forward(self, xn: Tensor) -> Tensor:
        """xn: [P, 3] in [-1, 1] (x, y, z) -> [P, C]."""
        if xn.shape[0] == 0:
            return xn.new_zeros(0, self.channels)
        if native.applies(xn, self.grid):  # one C pass forward and backward (moenerf/fields/native)
            return native.trilinear(xn, self.grid.view(*self.shape, self.channels))[0]
        if self.channels == 1:
            # one channel: grid_sample's per-channel gather is one gather, and on the CPU it is
            # ~4x faster forward than a gather of 1-float rows (per-row overhead); for C == 1 the
            # channels-first view is the same memory, contiguous
            g = xn.flip(-1).reshape(1, 1, 1, -1, 3).to(self.grid.dtype)
            out = F.grid_sample(self.channels_first(), g, mode="bilinear", padding_mode="zeros", align_corners=True)
            return out.reshape(-1, 1)
        idx, w, stencil = trilinear_corners(xn.to(self.grid.dtype), self.shape, with_stencil=True)
        return weighted_row_gather(idx, w, self.table(), stencil=stencil)[0]

    @torch.no_grad()
    def resample(self, shape: list[int] | tuple[int, int, int]) -> None:
        """Trilinearly resample to a new shape (progressive upscaling)."""
        self.shape = tuple(int(s) for s in shape)
        new = F.interpolate(self.channels_first().data, size=self.shape, mode="trilinear", align_corners=True)
        self.grid = nn.Parameter(new.permute(0, 2, 3, 4, 1).contiguous())

    def total_variation(self) -> Tensor:
        g = self.grid
        tv = g.new_zeros(())
        for dim in (1, 2, 3):
            if g.shape[dim] > 1:
                tv = tv + (g.diff(dim=dim) ** 2).mean()
        return tv


def lookup_grids(xn: Tensor, *grids: DenseGrid) -> tuple[Tensor, ...]:
    """Each grid's lookup at xn ([P, C_g] each), as ``grid(xn)`` would give.  Grids of one shape
    share one native pass (the corner arithmetic once, one walk over the points, forward and
    backward) where :func:`moenerf.fields.native.applies`; a grid with forward hooks (an
    evaluation's read record) is called as a module, so its hooks see the lookup."""
    same = all(g.shape == grids[0].shape for g in grids)
    hooked = any(g._forward_pre_hooks or g._forward_hooks for g in grids)
    if len(grids) > 1 and same and not hooked and native.applies(xn, *(g.grid for g in grids)):
        return native.trilinear(xn, *(g.grid.view(*g.shape, g.channels) for g in grids))
    return tuple(g(xn) for g in grids)


class RowGroups(NamedTuple):
    """Runs of consecutive equal rows of a batch: ``index`` [P] (int64) the run of each row,
    ``first`` [G] the first row of each run (:func:`row_groups`)."""

    index: Tensor
    first: Tensor


def row_groups(d: Tensor, max_share: float = 0.5) -> RowGroups | None:
    """The runs of equal consecutive rows of ``d`` [P, D], or None where there are more than
    ``max_share * P`` of them (grouping would not pay).  The renderer packs a ray's samples
    together and gives each the ray's direction, so a batch's view directions come in runs of a
    ray's samples: what depends on the direction alone is computed once per run.  Rows are
    compared exactly (a NaN row is a run of its own)."""
    p = d.shape[0]
    if p < 2 or d.dim() != 2:
        return None
    new = torch.ones(p, dtype=torch.bool, device=d.device)
    torch.any(torch.ne(d[1:], d[:-1]), dim=1, out=new[1:])
    first = new.nonzero().squeeze(1)
    if first.shape[0] > max_share * p:
        return None
    return RowGroups(new.cumsum(0).sub_(1), first)


def view_encoding(d: Tensor, num_freqs: int, dtype: torch.dtype) -> tuple[Tensor, RowGroups | None]:
    """The positional encoding of view directions ``d`` [P, 3] as a colour MLP's extra block:
    once per run of equal directions, with the runs (``mlp(x, block, groups=runs)``), where
    the directions come in runs (:func:`row_groups`), else once per row (and None)."""
    groups = row_groups(d)
    if groups is None:
        return positional_encoding(d.to(dtype), num_freqs), None
    return positional_encoding(d.index_select(0, groups.first).to(dtype), num_freqs), groups


class MLP(nn.Sequential):
    """Linear-ReLU stack; ``widths`` = [in, hidden..., out]; no activation after the last layer.

    ``mlp(x, *extra)`` reads the input as the columns of x followed by those of each ``extra``
    block, without concatenating them (the first layer is one matmul per block); the extra
    blocks get no gradient (a view encoding).  ``mlp(x, *extra, groups=runs)`` takes the extra
    blocks once per run of rows (:func:`row_groups`, :func:`view_encoding`): their first-layer
    product is computed once per run and added to each row's own.  Under autograd the stack runs as one function
    (:class:`_MLPFunction`) whose backward pass masks the ReLU gradients in place and writes
    each layer's input gradient over an activation it no longer needs: on the CPU a fresh large
    tensor costs about as much in page faults as the matmul that fills it.  Batches of more than
    two blocks of ``_MLP_ROWS`` rows run one row block at a time through every layer, forward and
    backward, so the elementwise passes and the next product read each block from cache.  Same
    parameters and state dict as the plain ``nn.Sequential`` of ``nn.Linear`` / ``nn.ReLU``,
    the same products per row (weight and bias gradients summed block by block).
    """

    def __init__(self, widths: list[int]) -> None:
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)
        self.widths = list(widths)

    def forward(self, x: Tensor, *extra: Tensor, groups: RowGroups | None = None) -> Tensor:
        linears = [m for m in self if isinstance(m, nn.Linear)]
        if groups is not None and extra:  # the extra blocks hold one row per group
            if any(e.shape[0] != groups.first.shape[0] for e in extra):
                raise ValueError("MLP: with groups, each extra block has one row per group")
            if groups.index.shape[0] != x.shape[0]:
                raise ValueError(f"MLP: groups index {groups.index.shape[0]} rows, the input {x.shape[0]}")
        else:
            groups = None  # nothing is given per group
        if len(linears) != len(self.widths) - 1:  # edited by hand: run it as a plain stack
            if groups is not None:
                extra = tuple(e.index_select(0, groups.index) for e in extra)
            return super().forward(torch.cat([x, *extra], dim=-1) if extra else x)
        if any(e.requires_grad for e in extra):
            raise ValueError("MLP: the extra input blocks get no gradient; concatenate them to x")
        params = [t for m in linears for t in (m.weight, m.bias)]
        grad = torch.is_grad_enabled() and (x.requires_grad or any(t.requires_grad for t in params))
        if groups is not None:
            return self._grouped(x, extra, groups, params, grad)
        if grad:
            return _MLPFunction.apply(x, len(extra), None, None, *extra, *_aligned_params(params, bool(extra)))
        with torch.no_grad():
            params = _aligned_params(params, bool(extra))
            return _mlp_forward(x, extra, params[0::2], params[1::2], keep=False)[0]

    def _grouped(self, x: Tensor, extra, groups: RowGroups, params: list[Tensor], grad: bool) -> Tensor:
        """The first layer's product with the per-group blocks once per group ([G, hidden], under
        autograd for the weights), added to each row's own product inside the stack's pass."""
        params = _aligned_params(params, False)
        w0, col = params[0], x.shape[1]
        blocks = torch.cat(list(extra), dim=1) if len(extra) > 1 else extra[0]
        term = blocks.mm(w0[:, col:].t())  # no graph unless ``grad``: nothing then needs one
        if grad:
            return _MLPFunction.apply(x, 0, groups.index, term, w0[:, :col], *params[1:])
        with torch.no_grad():
            return _mlp_forward(x, (), [w0[:, :col], *params[2::2]], params[1::2], keep=False,
                                add0=(term, groups.index))[0]


def _aligned_params(params: list[Tensor], pad_input: bool) -> list[Tensor]:
    """The stack's [w0, b0, w1, b1, ...] with zero units added where a width is a few short of a
    multiple of 8 (:data:`_ALIGN_SLACK`): the hidden widths, and with ``pad_input`` the first
    layer's input (read through the zeroed block scratch of :func:`_block_input`; an input
    without extra blocks is read as it is).

    MKL's sgemm runs these thin products far below speed when a width is not a multiple of 8
    ([8192, 63] x [63, 63]: 1106 us against 772 for 64 x 64; the first layer 39 -> 63: 705 us
    against 515 for 40 -> 64; docs/core.md).  A zero unit is exact: its weights and bias are 0,
    so its ReLU output is 0, and the next layer's weights from it are 0, so every real unit sums
    the same products (plus exact zeros; only the BLAS's blocking order differs).  ``F.pad``
    is differentiable: the padded gradients are sliced back to the real parameters by autograd.
    The output width is never padded."""
    weights, biases = params[0::2], params[1::2]
    out: list[Tensor] = []
    prev_pad = _align_pad(weights[0].shape[1]) if pad_input else 0  # the first layer's input columns
    for i, (w, b) in enumerate(zip(weights, biases)):
        pad = _align_pad(w.shape[0]) if i < len(weights) - 1 else 0
        if pad or prev_pad:
            w = F.pad(w, (0, prev_pad, 0, pad))
            b = F.pad(b, (0, pad))
        out += [w, b]
        prev_pad = pad
    return out


# A width is padded to the next multiple of 8 when that adds at most this many units: 63 -> 64
# and 39 -> 40 run in 0.6-0.7x the time (fewer than 1/8 more products); 50 -> 56 adds 12% more
# products for a 1.2x faster rate, no gain (a scratch micro-benchmark; figures in docs/core.md).
_ALIGN_SLACK = 2


def _align_pad(width: int) -> int:
    pad = -width % _GEMM_WIDTH
    return pad if pad <= _ALIGN_SLACK else 0


# Batches of more than two blocks of _MLP_ROWS rows run layer after layer one block of rows at a
# time: a block's activations ([8192, 64] float32: 2 MiB) are still in cache when the ReLU, the
# next layer's matmul, or in the backward pass the bias sum, the weight gradient and the mask
# read them, where a whole-batch pass reads each [P, 64] tensor back from memory several times.
_MLP_ROWS = 8192


def _mlp_forward(x: Tensor, extra, weights, biases, keep: bool = True, add0=None) -> tuple[Tensor, list[Tensor]]:
    """The stack's output and its hidden activations (``keep``; else none are kept); the first
    layer reads [x, *extra] blockwise, and with ``add0`` = (term [G, hidden], index [P]) adds
    row r's term[index[r]] to its first-layer product.  Row blocks of ``_MLP_ROWS`` for large
    batches."""
    if len(weights) > 1 and x.shape[0] > 2 * _MLP_ROWS:
        return _mlp_forward_rows(x, extra, weights, biases, keep, add0)
    w0, col = weights[0], x.shape[1]
    h = torch.addmm(biases[0], x, w0[:, :col].t())
    for e in extra:
        torch.addmm(h, e, w0[:, col : col + e.shape[1]].t(), out=h)  # (addmm_ escapes FlopCounterMode)
        col += e.shape[1]
    if add0 is not None:
        h.add_(add0[0].index_select(0, add0[1]))
    acts = []
    for w, b in zip(weights[1:], biases[1:]):
        acts.append(h.relu_())
        h = torch.addmm(b, h, w.t())
    return h, acts


def _mlp_forward_rows(x: Tensor, extra, weights, biases, keep: bool, add0=None) -> tuple[Tensor, list[Tensor]]:
    """:func:`_mlp_forward` one block of rows at a time (the same products and sums per row)."""
    p_count, n = x.shape[0], len(weights)
    if keep:
        acts = [x.new_empty(p_count, w.shape[0]) for w in weights[:-1]]
    else:  # one block's scratch per hidden layer
        acts = [x.new_empty(_MLP_ROWS, w.shape[0]) for w in weights[:-1]]
    out = x.new_empty(p_count, weights[-1].shape[0])
    # zeros: columns past the input (a padded first layer, :func:`_aligned_params`) must read 0
    xin = x.new_zeros(_MLP_ROWS, weights[0].shape[1]) if extra else None
    gathered = x.new_empty(_MLP_ROWS, weights[0].shape[0]) if add0 is not None else None
    for s in range(0, p_count, _MLP_ROWS):
        e = min(p_count, s + _MLP_ROWS)
        rows = slice(s, e) if keep else slice(0, e - s)
        h = acts[0][rows]
        torch.addmm(biases[0], _block_input(xin, x, extra, s, e), weights[0].t(), out=h)
        if add0 is not None:  # the block's rows of the per-group term, gathered into cache-sized scratch
            h.add_(torch.index_select(add0[0], 0, add0[1][s:e], out=gathered[: e - s]))
        for i in range(1, n):
            h.relu_()
            nxt = out[s:e] if i == n - 1 else acts[i][rows]
            torch.addmm(biases[i], h, weights[i].t(), out=nxt)
            h = nxt
    return out, (acts if keep else [])


def _block_input(xin: Tensor | None, x: Tensor, extra, s: int, e: int) -> Tensor:
    """Rows s:e of [x, *extra]: x's own rows, or the blocks side by side in the scratch ``xin``
    (a block-sized copy, so the first layer is one product with K = all inputs, not one per block)."""
    if xin is None:
        return x[s:e]
    col = x.shape[1]
    xin[: e - s, :col] = x[s:e]
    for blk in extra:
        xin[: e - s, col : col + blk.shape[1]] = blk[s:e]
        col += blk.shape[1]
    return xin[: e - s]


class _GradSum:
    """A weight gradient g^T a summed over row blocks, in the layout :func:`_weight_grad` picks
    for the shapes (accumulated as a^T g and transposed once where only the output width is a
    multiple of 8)."""

    def __init__(self) -> None:
        self.acc: Tensor | None = None
        self.transposed = False

    def add(self, g: Tensor, a: Tensor) -> None:
        if self.acc is None:
            self.transposed = g.shape[1] % _GEMM_WIDTH == 0 and a.shape[1] % _GEMM_WIDTH != 0
            self.acc = a.t().mm(g) if self.transposed else g.t().mm(a)
        elif self.transposed:
            self.acc.addmm_(a.t(), g)
        else:
            self.acc.addmm_(g.t(), a)

    def result(self) -> Tensor:
        return self.acc.t().contiguous() if self.transposed else self.acc


def _mlp_backward_rows(g: Tensor, x: Tensor, extra, acts: list[Tensor], weights, needs, need_x: bool, group=None):
    """:meth:`_MLPFunction.backward` one block of rows at a time: per block the same products
    as the whole-batch pass; the weight and bias gradients are summed over the blocks, and with
    ``group`` = (index [P], G) the per-group term's gradient too."""
    n, p_count = len(weights), g.shape[0]
    grad_term = g.new_zeros(group[1], weights[0].shape[0]) if group is not None else None
    wsum = [_GradSum() for _ in range(n)]
    xin = g.new_zeros(_MLP_ROWS, weights[0].shape[1]) if extra and needs[0] else None
    bsum: list[Tensor | None] = [None] * n
    scratch: dict[int, Tensor] = {}
    w0, col = weights[0], x.shape[1]
    grad_x = g.new_empty(p_count, col) if need_x else None
    for s in range(0, p_count, _MLP_ROWS):
        e = min(p_count, s + _MLP_ROWS)
        gb = g[s:e]
        for i in reversed(range(1, n)):
            a, w = acts[i - 1][s:e], weights[i]
            if needs[2 * i]:
                wsum[i].add(gb, a)
            if needs[2 * i + 1]:
                bsum[i] = gb.sum(0) if bsum[i] is None else bsum[i].add_(gb.sum(0))
            if i < n - 1 and acts[i].shape == acts[i - 1].shape:
                nxt = acts[i][s:e]  # used already: layer i + 1's weight gradient has read it
            else:
                width = a.shape[1]
                if width not in scratch:
                    scratch[width] = g.new_empty(_MLP_ROWS, width)
                nxt = scratch[width][: e - s]
            torch.mm(gb, w, out=nxt)
            torch.ops.aten.threshold_backward.grad_input(nxt, a, 0, grad_input=nxt)
            gb = nxt
        if needs[0]:
            wsum[0].add(gb, _block_input(xin, x, extra, s, e))
        if needs[1]:
            bsum[0] = gb.sum(0) if bsum[0] is None else bsum[0].add_(gb.sum(0))
        if grad_term is not None:
            grad_term.index_add_(0, group[0][s:e], gb)
        if need_x and col % _GEMM_WIDTH == 0:
            torch.mm(gb, w0[:, :col], out=grad_x[s:e])
        elif need_x:
            grad_x[s:e] = _padded_mm(gb, w0, col)
    grads: list[Tensor | None] = [None] * (2 * n)
    for i in range(1, n):
        grads[2 * i] = wsum[i].result() if needs[2 * i] else None
        grads[2 * i + 1] = bsum[i]
    grads[0] = wsum[0].result() if needs[0] else None
    grads[1] = bsum[0]
    return grad_x, grads, grad_term


class _MLPFunction(torch.autograd.Function):
    """Linear(-ReLU)* stack on [x, *extra]; args: x, len(extra), *extra, w0, b0, w1, b1, ...

    Backward: per layer the weight gradient g^T a and bias gradient, then the input gradient
    g W, masked by the ReLU that produced the input (``threshold_backward`` in place).  The
    input gradient of layer i is written over the activation layer i produced (used by then)
    when the shapes agree, so a stack of equal hidden widths allocates one hidden-sized tensor
    in all.  The saved activations are overwritten, so a second backward through the same
    graph fails loudly (autograd's version check) rather than reading them."""

    @staticmethod
    def forward(ctx, x: Tensor, num_extra: int, index: Tensor | None, term: Tensor | None, *rest: Tensor) -> Tensor:
        extra, params = rest[:num_extra], rest[num_extra:]
        weights, biases = params[0::2], params[1::2]
        add0 = (term, index) if term is not None else None
        h, acts = _mlp_forward(x, extra, weights, biases, add0=add0)
        ctx.num_extra, ctx.num_layers = num_extra, len(weights)
        ctx.num_groups = term.shape[0] if term is not None else None
        ctx.save_for_backward(x, *extra, *acts, *weights, *([index] if term is not None else []))
        return h

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        n, ne = ctx.num_layers, ctx.num_extra
        saved = ctx.saved_tensors
        x, extra, acts, weights = saved[0], saved[1 : 1 + ne], list(saved[1 + ne : ne + n]), saved[ne + n : ne + 2 * n]
        # the per-group term's gradient: each group's rows' first-layer gradients, summed
        group = (saved[-1], ctx.num_groups) if ctx.num_groups is not None and ctx.needs_input_grad[3] else None
        needs = ctx.needs_input_grad[4 + ne :]
        g = g.contiguous()
        if n > 1 and g.shape[0] > 2 * _MLP_ROWS:
            grad_x, grads, grad_term = _mlp_backward_rows(g, x, extra, acts, weights, needs, ctx.needs_input_grad[0], group)
            return (grad_x, None, None, grad_term, *([None] * ne), *grads)
        grads: list[Tensor | None] = [None] * (2 * n)
        for i in reversed(range(1, n)):
            a, w = acts[i - 1], weights[i]
            if needs[2 * i]:
                grads[2 * i] = _weight_grad(g, a)
            if needs[2 * i + 1]:
                grads[2 * i + 1] = g.sum(0)
            spare = acts[i] if i < n - 1 and acts[i].shape == a.shape else None  # used already
            g = torch.mm(g, w) if spare is None else torch.mm(g, w, out=spare)
            torch.ops.aten.threshold_backward.grad_input(g, a, 0, grad_input=g)
        w0, col = weights[0], x.shape[1]
        if needs[0]:
            blocks = [_weight_grad(g, x)] + [_weight_grad(g, e) for e in extra]
            padded = w0.shape[1] - sum(b.shape[1] for b in blocks)
            if padded:  # padded input columns (_aligned_params): no input, a zero gradient
                blocks.append(g.new_zeros(w0.shape[0], padded))
            grads[0] = torch.cat(blocks, dim=1) if len(blocks) > 1 else blocks[0]
        if needs[1]:
            grads[1] = g.sum(0)
        grad_term = None
        if group is not None:
            grad_term = g.new_zeros(group[1], g.shape[1]).index_add_(0, group[0], g)
        grad_x = _padded_mm(g, w0, col) if ctx.needs_input_grad[0] else None
        return (grad_x, None, None, grad_term, *([None] * ne), *grads)


# The CPU BLAS (MKL's sgemm, measured on x86-64 with AVX2) runs a [P, K] x [K, N] product with
# many rows P at about half speed when N is not a multiple of 8: [262k, 128] x [128, 135] took
# 214 ms against 129 ms for N = 136, and a weight gradient [128, P] x [P, 135] 149 ms against
# 128 ms for its transpose [135, P] x [P, 128].  The two helpers below pick the layout whose
# output width is a multiple of 8 (same products, same sums; only the blocking differs).
_GEMM_WIDTH = 8


def _weight_grad(g: Tensor, a: Tensor) -> Tensor:
    """g^T a ([out, in]) for g [P, out] and a [P, in]: computed as (a^T g)^T when only the
    layer's output width is a multiple of 8 (the thin-output products run at half speed)."""
    if g.shape[1] % _GEMM_WIDTH == 0 and a.shape[1] % _GEMM_WIDTH != 0:
        return a.t().mm(g).t().contiguous()
    if g.shape[1] < _GEMM_WIDTH and g.shape[0] > 2 * _THIN_ROWS:
        # a thin output layer (rgb: 3): in blocks of rows that stay in cache, summed
        # ([3, 262k] x [262k, 128]: 43 -> 26 ms)
        out = g[:_THIN_ROWS].t().mm(a[:_THIN_ROWS])
        for start in range(_THIN_ROWS, g.shape[0], _THIN_ROWS):
            out.addmm_(g[start : start + _THIN_ROWS].t(), a[start : start + _THIN_ROWS])
        return out
    return g.t().mm(a)


_THIN_ROWS = 4096


def _padded_mm(g: Tensor, w: Tensor, cols: int) -> Tensor:
    """g @ w[:, :cols] for g [P, out] and w [out, in]: where cols is not a multiple of 8, the
    product runs over the next multiple of 8 columns (of w where it has them, else w padded
    with zero columns) and the result is its [P, cols] view (a strided view, not a copy)."""
    wide = -(-cols // _GEMM_WIDTH) * _GEMM_WIDTH
    if wide == cols or g.shape[0] < 4 * wide:
        return g.mm(w[:, :cols])
    if wide <= w.shape[1]:
        return g.mm(w[:, :wide])[:, :cols]
    return g.mm(F.pad(w[:, :cols], (0, wide - cols)))[:, :cols]


# ---- spherical harmonics (Instant-NGP's view encoding) -------------------------------------------
# Real, orthonormal spherical harmonics on the unit sphere up to degree 4 (l = 0..3, 16 functions),
# in the usual graphics sign convention.  The constants are sqrt((2l+1)/(4 pi) (l-|m|)!/(l+|m|)!)
# times the Legendre factors, written out.
_SH_C0 = 0.28209479177387814
_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, 0.31539156525252005, 0.5462742152960396)
_SH_C3 = (0.5900435899266435, 2.890611442640554, 0.4570457994644658, 0.3731763325901154, 1.445305721320277)


def spherical_harmonics_dim(degree: int) -> int:
    return degree * degree


def spherical_harmonics(d: Tensor, degree: int = 4) -> Tensor:
    """Real SH basis of unit directions d: [P, 3] -> [P, degree^2] (degree 1..4: bands l < degree)."""
    if not 1 <= degree <= 4:
        raise ValueError(f"spherical harmonics degree must be 1..4, got {degree}")
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, _SH_C0)]
    if degree > 1:
        out += [-_SH_C1 * y, _SH_C1 * z, -_SH_C1 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            _SH_C2[0] * x * y,
            -_SH_C2[0] * y * z,
            _SH_C2[1] * (3.0 * zz - 1.0),
            -_SH_C2[0] * x * z,
            _SH_C2[2] * (xx - yy),
        ]
    if degree > 3:
        out += [
            _SH_C3[0] * y * (yy - 3.0 * xx),
            _SH_C3[1] * x * y * z,
            _SH_C3[2] * y * (1.0 - 5.0 * zz),
            _SH_C3[3] * z * (5.0 * zz - 3.0),
            _SH_C3[2] * x * (1.0 - 5.0 * zz),
            _SH_C3[4] * z * (xx - yy),
            _SH_C3[0] * x * (3.0 * yy - xx),
        ]
    return torch.stack(out, dim=-1)


# ---- weighted row gathers (the interpolation kernel of the factorised and hashed grids) ------------
class _WeightedRowGather(torch.autograd.Function):
    """out_t[q] = sum_k w[q, k] * table_t[idx[q, k]] for every table t (all share idx and w).

    Forward is ``embedding_bag(mode="sum", per_sample_weights=w)``: one fused gather-and-weigh
    kernel, several times faster on the CPU than gathering [Q, K, C] and reducing.  The table
    gradient is the transposed sparse product W^T g, done without materialising [Q, K, C]:
    for narrow tables (hash levels: C <= 4) one weighted ``bincount`` per channel, for wide
    ones (VM planes) a sort of the indices once, shared by all tables, then one embedding_bag
    over g.  Indices may be int32 (faster gathers) or int64.
    The gradient of w (hence of positions) is computed only when asked for.
    """

    @staticmethod
    def forward(ctx, idx: Tensor, w: Tensor, stencil, *tables: Tensor):
        ctx.save_for_backward(idx, w, *tables)
        ctx.stencil = stencil
        return tuple(bag_sum(idx, w, t) for t in tables)

    @staticmethod
    def backward(ctx, *grads: Tensor):
        idx, w, *tables = ctx.saved_tensors
        wanted = [g if ctx.needs_input_grad[3 + i] else None for i, g in enumerate(grads)]
        table_grads = row_gather_backward(idx, w, wanted, [t.shape[0] for t in tables], stencil=ctx.stencil)
        grad_w = None
        if ctx.needs_input_grad[1]:
            grad_w = torch.zeros_like(w)
            for t, g in zip(tables, grads):
                if g is not None:
                    grad_w = grad_w + (F.embedding(idx, t) * g[:, None, :]).sum(-1)
        return (None, grad_w, None, *table_grads)


def bag_sum(idx: Tensor, w: Tensor, table: Tensor) -> Tensor:
    """[Q, C]: row q = sum_k w[q, k] * table[idx[q, k]], one ``embedding_bag`` call, no autograd.

    The table is passed detached: ``embedding_bag`` takes its training kernel whenever the
    weight requires a gradient, even under ``no_grad``, and that kernel also builds the
    bookkeeping of its own backward pass (several times slower here, which never uses it)."""
    return F.embedding_bag(idx, table.detach(), mode="sum", per_sample_weights=w.detach())


Stencil = tuple[tuple[int, int, tuple[int, ...]], ...]


def row_gather_backward(idx: Tensor, w: Tensor, grads: list[Tensor | None], rows: list[int],
                        stencil: Stencil | None = None) -> list[Tensor | None]:
    """The table gradients of :func:`weighted_row_gather`: for each [Q, C] output gradient g (or
    None), the [rows, C] table gradient W^T g, where W [Q, rows] holds w[q, k] at idx[q, k].

    Narrow tables (C <= 4, hash levels) take one weighted ``bincount`` per channel; wide ones
    (VM planes) a stable sort of the indices, done once and shared by every wide table, then one
    ``embedding_bag`` of the gradient rows per table (a sorted segment sum).  With a ``stencil``
    (see :func:`weighted_row_gather`) and no more table rows than stencils, wide tables sort the
    Q first rows instead of the Q*K indices (:func:`_stencil_backward`)."""
    if stencil is not None and max(rows) <= idx.shape[0] and any(g is not None and g.shape[1] > 4 for g in grads):
        wide = _stencil_backward(idx, w, [g if g is not None and g.shape[1] > 4 else None for g in grads], rows, stencil)
        narrow = row_gather_backward(idx, w, [g if g is not None and g.shape[1] <= 4 else None for g in grads], rows)
        return [a if a is not None else b for a, b in zip(wide, narrow)]
    flat_idx = idx.reshape(-1)
    order = weights = None
    out: list[Tensor | None] = []
    for g, n in zip(grads, rows):
        if g is None:
            out.append(None)
            continue
        g = g.contiguous()
        channels = g.shape[1]
        if channels <= 4:
            # narrow tables (hash levels): one weighted histogram per channel, the [Q, K] weights
            # of each written into one buffer (a fresh one per channel is as large as the stencils)
            if weights is None or weights.dtype != g.dtype:
                weights = torch.empty(w.shape, dtype=g.dtype, device=w.device)
            t = g.new_empty(n, channels)
            for c in range(channels):
                torch.mul(g[:, c : c + 1], w, out=weights)
                t[:, c] = torch.bincount(flat_idx, weights=weights.view(-1), minlength=n)
            out.append(t)
            continue
        # wide tables (VM planes): sort the indices once, then one fused weighted sum per row
        if order is None:
            order, offsets = _sorted_bags(flat_idx, max(rows))
            source_rows = torch.div(order, idx.shape[1], rounding_mode="floor")
            source_w = w.reshape(-1)[order]
        out.append(F.embedding_bag(source_rows, g, offsets[:n], mode="sum", per_sample_weights=source_w.to(g.dtype)))
    return out


def _sorted_bags(keys: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """``keys`` sorted (stable: reproducible sums) as ``embedding_bag`` bags, one per key value
    in [0, n): the order of the entries and each bag's offset into it."""
    sorted_keys, order = torch.sort(keys, stable=True)
    counts = torch.bincount(sorted_keys, minlength=n)
    offsets = torch.zeros(counts.shape[0], dtype=torch.long, device=keys.device)
    torch.cumsum(counts[:-1], 0, out=offsets[1:])
    return order, offsets


def _stencil_backward(idx: Tensor, w: Tensor, grads: list[Tensor | None], rows: list[int],
                      stencil: Stencil) -> list[Tensor | None]:
    """W^T g for stencil gathers (idx[q, k] = idx[q, 0] + offsets[k] for every q whose first row
    lies in a group's [start, stop)): the stencils sorted by their first row once (Q entries,
    not Q*K), then per corner k one ``embedding_bag`` of the gradient rows per first row,
    weighted by w[:, k], added into the table shifted by offsets[k] (group by group)."""
    order, offsets = _sorted_bags(idx[:, 0], max(rows))
    w_sorted = w.index_select(0, order).t().contiguous()  # [K, Q]: corner k's weights in sorted order
    out: list[Tensor | None] = []
    for g, n in zip(grads, rows):
        if g is None:
            out.append(None)
            continue
        g = g.contiguous()
        t = g.new_zeros(n, g.shape[1])
        for k in range(idx.shape[1]):
            part = F.embedding_bag(order, g, offsets[:n], mode="sum", per_sample_weights=w_sorted[k].to(g.dtype))
            for start, stop, shifts in stencil:
                shift = shifts[k]
                t[start + shift : stop].add_(part[start : stop - shift])
        out.append(t)
    return out


def weighted_row_gather(idx: Tensor, w: Tensor, *tables: Tensor, stencil: Stencil | None = None) -> tuple[Tensor, ...]:
    """For each table [R, C]: [Q, C] with row q = sum_k w[q, k] * table[idx[q, k]].

    idx: [Q, K] int32 or int64 in [0, R); w: [Q, K] of the tables' dtype.  Differentiable in the tables
    and in w.  Q = 0 gives empty outputs.

    ``stencil``, where the caller knows it: groups ``(start, stop, offsets)`` of table rows such
    that every row q whose first index idx[q, 0] lies in [start, stop) has idx[q, k] =
    idx[q, 0] + offsets[k], all within [start, stop) (the K corners of a cell of one grid), and
    every first index lies in a group.  The backward pass of
    wide tables then sorts Q first indices instead of Q*K (:func:`_stencil_backward`)."""
    if idx.shape[0] == 0:
        return tuple(t.new_zeros(0, t.shape[1]) for t in tables)
    return _WeightedRowGather.apply(idx, w, stencil, *tables)
