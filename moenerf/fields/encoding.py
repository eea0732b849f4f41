"""Building blocks shared by field families (and the gate): encodings and grids."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def positional_encoding(x: Tensor, num_freqs: int) -> Tensor:
    """[x, sin(2^l x), cos(2^l x)] for l < num_freqs (NeRF/DVGO view encoding): [P, D*(1+2L)]."""
    if num_freqs == 0:
        return x
    freqs = 2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)
    scaled = (x[..., None] * freqs).flatten(-2)
    return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=-1)


def positional_encoding_dim(dim: int, num_freqs: int) -> int:
    return dim * (1 + 2 * num_freqs)


def trilinear_corners(xn: Tensor, shape: tuple[int, int, int]) -> tuple[Tensor, Tensor]:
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
    """
    itype = torch.int32 if shape[0] * shape[1] * shape[2] < 2**31 else torch.int64
    strides = (shape[1] * shape[2], shape[2], 1)
    rows, weights = [], []
    for axis in range(3):
        n = shape[axis]
        u = (xn[:, axis] + 1.0) * (0.5 * (n - 1))  # vertex units
        lo = u.floor()
        f = u - lo
        if bool(((lo >= 0) & (lo <= n - 2)).all()):  # every point strictly inside: the common case
            w_lo, w_hi = 1.0 - f, f
            i_lo = lo.to(itype)
            i_hi = i_lo + 1
        else:  # the last vertex of the axis (f == 0 there) and points near or beyond a face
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
    return idx, w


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
        if self.channels == 1:
            # one channel: grid_sample's per-channel gather is one gather, and on the CPU it is
            # ~4x faster forward than a gather of 1-float rows (per-row overhead); for C == 1 the
            # channels-first view is the same memory, contiguous
            g = xn.flip(-1).reshape(1, 1, 1, -1, 3).to(self.grid.dtype)
            out = F.grid_sample(self.channels_first(), g, mode="bilinear", padding_mode="zeros", align_corners=True)
            return out.reshape(-1, 1)
        idx, w = trilinear_corners(xn.to(self.grid.dtype), self.shape)
        return weighted_row_gather(idx, w, self.table())[0]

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


class MLP(nn.Sequential):
    """Linear-ReLU stack; ``widths`` = [in, hidden..., out]; no activation after the last layer."""

    def __init__(self, widths: list[int]) -> None:
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)
        self.widths = list(widths)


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
    def forward(ctx, idx: Tensor, w: Tensor, *tables: Tensor):
        ctx.save_for_backward(idx, w, *tables)
        return tuple(F.embedding_bag(idx, t, mode="sum", per_sample_weights=w) for t in tables)

    @staticmethod
    def backward(ctx, *grads: Tensor):
        idx, w, *tables = ctx.saved_tensors
        flat_idx = idx.reshape(-1)
        order = None
        table_grads: list[Tensor | None] = []
        for i, (t, g) in enumerate(zip(tables, grads)):
            if g is None or not ctx.needs_input_grad[2 + i]:
                table_grads.append(None)
                continue
            g = g.contiguous()
            rows, channels = t.shape
            if channels <= 4:
                # narrow tables (hash levels): one weighted histogram per channel
                out = g.new_empty(rows, channels)
                for c in range(channels):
                    out[:, c] = torch.bincount(flat_idx, weights=(g[:, c : c + 1] * w).reshape(-1), minlength=rows)
                table_grads.append(out)
            else:
                # wide tables (VM planes): sort the indices once, then one fused weighted sum per row
                if order is None:
                    sorted_idx, order = torch.sort(flat_idx, stable=True)  # stable: reproducible sums
                    counts = torch.bincount(sorted_idx, minlength=rows)
                    offsets = torch.zeros(rows, dtype=torch.long, device=idx.device)
                    torch.cumsum(counts[:-1], 0, out=offsets[1:])
                    source_rows = torch.div(order, idx.shape[1], rounding_mode="floor")
                    source_w = w.reshape(-1)[order]
                table_grads.append(
                    F.embedding_bag(source_rows, g, offsets, mode="sum", per_sample_weights=source_w.to(g.dtype))
                )
        grad_w = None
        if ctx.needs_input_grad[1]:
            grad_w = torch.zeros_like(w)
            for t, g in zip(tables, grads):
                if g is not None:
                    grad_w = grad_w + (F.embedding(idx, t) * g[:, None, :]).sum(-1)
        return (None, grad_w, *table_grads)


def weighted_row_gather(idx: Tensor, w: Tensor, *tables: Tensor) -> tuple[Tensor, ...]:
    """For each table [R, C]: [Q, C] with row q = sum_k w[q, k] * table[idx[q, k]].

    idx: [Q, K] int32 or int64 in [0, R); w: [Q, K] of the tables' dtype.  Differentiable in the tables
    and in w.  Q = 0 gives empty outputs."""
    if idx.shape[0] == 0:
        return tuple(t.new_zeros(0, t.shape[1]) for t in tables)
    return _WeightedRowGather.apply(idx, w, *tables)
