"""An Instant-NGP-style expert: a multiresolution hash encoding and two tiny MLPs
(Mueller et al., "Instant Neural Graphics Primitives", SIGGRAPH 2022), in pure PyTorch.

Encoding: L levels with resolutions N_l = floor(N_min * b^l), b = exp((ln N_max - ln N_min)/(L-1)),
on the longest box axis (the other axes get proportionally fewer cells so voxels are cubic
in world units).  Each level has a table of at most 2^T entries of F features: a level whose
(N_x+1)(N_y+1)(N_z+1) vertices fit in 2^T is indexed densely (one entry per vertex, and only
that many entries), a larger one through the paper's spatial hash
h(x) = (x_1 * 1) xor (x_2 * 2654435761) xor (x_3 * 805459861) mod 2^T.  The 8 corners of each
level are interpolated trilinearly; the level features are concatenated, [P, L*F].

Field: a density MLP (L*F -> 64 -> 1 + geo_features) whose first output is log-density, and
a colour MLP on [all 1 + geo_features outputs, SH(d) of degree 4] (32 -> 64 -> 64 -> 3, sigmoid),
ngp_pl's layout.  Density activation: the truncated exponential, sigma = exp(min(s, 15)) with
gradient exp(min(s, 15)) everywhere (ngp_pl clamps only the gradient; clamping the value too
keeps sigma finite, 3.3e6 per world unit at most, which is opaque over any sampling step);
``density_activation="softplus"`` is the alternative.  ``alpha_init`` (None: PyTorch's
default init, as Instant-NGP) sets the initial bias of the log-density output so that alpha
over one sampling voxel starts at that value, as the dense and TensoRF experts start.  Points
outside the box read zero features and have zero density.

Learning rates (Instant-NGP, ngp_pl): 1e-2 for the tables and both MLPs, Adam eps 1e-15
(the paper's; it keeps rarely-touched hash entries moving), weight decay 1e-6 on the MLPs.

Capacity (how the M experts of a mixture scale): ``scale_capacity(kwargs, factor)`` adds
round(log2 factor) to log2 of the table size T (the hashed levels, which hold nearly all
parameters, grow by ~factor) and multiplies the finest resolution N_max by factor^(1/3), as a
dense grid's per-axis resolution grows with its voxel budget; L, F and N_min stay.
"Resolution" for this family is the finest level and the table size: ``resolution()`` gives
``finest_level`` (cells per axis), ``finest_resolution`` and ``log2_table_size``, and
``voxel_grid``, the grid that sets the sampling step: ``sampling_resolution`` cells on the
longest axis, by default half the finest level's, so the renderer's default step of half a
voxel is one finest cell.  (Instant-NGP marches at a fixed step of sqrt(3)/1024 of its unit
cube against a finest level of 2048 cells, about 3.5 finest cells; sampling at half a finest
cell, as for the grids, would cost 7x more samples for little gain.)

Speed on the CPU: all levels and all 8 corners are computed in a handful of tensor ops in a
level-major layout ([L, P, 8], so each level's gathers stay in one table region; each corner
written in place into its column, 2^21 corner entries at a time), gathered and weighed in one
``embedding_bag`` call per chunk of at most ``max_entries`` corner entries (2^24: 262k points at
8 levels; the longer each level's run of lookups, the faster the gather: 57 against 113 ms per
262k points for runs of 131k against 4k points, a niced micro-benchmark on a busy machine),
and each chunk's level-major features copied straight into their rows of the [P, L*F] output.  When only the table needs a gradient (training:
the positions are data) the encoding is one autograd function (``_HashGather``): the stencils of
the whole batch are kept and the table gradient is one weighted ``bincount`` per feature over the
batch (:func:`hash_table_grad`).  Positions that need a gradient take the plain composition
(:func:`moenerf.fields.encoding.weighted_row_gather` per chunk, concatenated), which the tests
compare the fast path with.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from moenerf import cost
from moenerf.fields import register
from moenerf.fields.base import Field
from moenerf.fields.encoding import (MLP, bag_sum, row_gather_backward, spherical_harmonics, spherical_harmonics_dim,
                                     weighted_row_gather)

HASH_PRIMES = (1, 2654435761, 805459861)
# Stencils are computed this many corner entries at a time (32768 points at 8 levels): their
# [L, 3, P] and [L, P] temporaries then stay small enough for the cache, which made the corner
# arithmetic about 15% faster than at the gather chunk's 2^22 entries (97 against 118 ms per 262k
# points, niced micro-benchmark).
_CORNER_ENTRIES = 1 << 21
_INSIDE_EPS = 1e-6
TRUNC_EXP_MAX = 15.0


def level_resolutions(levels: int, base_resolution: int, finest_resolution: int) -> list[int]:
    """N_l = floor(N_min * b^l) with b = exp((ln N_max - ln N_min) / (L - 1))."""
    if levels < 1 or base_resolution < 1 or finest_resolution < base_resolution:
        raise ValueError(
            f"hash levels need L >= 1 and 1 <= N_min <= N_max, got L={levels}, N_min={base_resolution}, N_max={finest_resolution}"
        )
    if levels == 1:
        return [int(base_resolution)]
    b = math.exp((math.log(finest_resolution) - math.log(base_resolution)) / (levels - 1))
    # the small epsilon keeps floor() from dropping N_max to N_max - 1 through rounding
    return [int(math.floor(base_resolution * b**l + 1e-9)) for l in range(levels)]


class HashEncoding(nn.Module):
    """Multiresolution hash encoding over [-1, 1]^3: xn [P, 3] -> [P, L*F] (level 0's F first).

    ``axis_scale`` (each <= 1) shrinks the cell count of an axis relative to the longest one,
    for boxes that are not cubes.  Points outside the box read zeros.  Table layout: one
    [rows, F] parameter, the hashed levels first (each exactly 2^T rows, so their offsets are
    multiples of 2^T), then the dense levels with one row per vertex.
    """

    def __init__(
        self,
        levels: int = 16,
        features_per_level: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        finest_resolution: int = 512,
        axis_scale: tuple[float, float, float] | list[float] = (1.0, 1.0, 1.0),
        init_range: float = 1e-4,
        max_entries: int = 1 << 24,
    ) -> None:
        super().__init__()
        if not 1 <= log2_table_size <= 30:
            raise ValueError(f"log2_table_size must be in 1..30, got {log2_table_size}")
        if features_per_level < 1:
            raise ValueError(f"features_per_level must be >= 1, got {features_per_level}")
        scale = [float(s) for s in axis_scale]
        if len(scale) != 3 or not all(0 < s <= 1 for s in scale):
            raise ValueError(f"axis_scale must be three numbers in (0, 1], got {list(axis_scale)}")
        self.levels, self.features_per_level = int(levels), int(features_per_level)
        self.log2_table_size = int(log2_table_size)
        self.base_resolution, self.finest_resolution = int(base_resolution), int(finest_resolution)
        self.max_entries = int(max_entries)
        self.out_dim = self.levels * self.features_per_level
        table = 1 << self.log2_table_size
        self.level_res = [
            [max(1, int(round(n * s))) for s in scale]
            for n in level_resolutions(self.levels, self.base_resolution, self.finest_resolution)
        ]
        vertices = [(r[0] + 1) * (r[1] + 1) * (r[2] + 1) for r in self.level_res]
        self.dense_levels = [v <= table for v in vertices]
        # Hashed levels first, so hashed offsets are multiples of 2^T: adding the offset is then
        # an OR of high bits and commutes with the xor of the hash.
        rows, offsets = 0, [0] * self.levels
        for lvl in [l for l in range(self.levels) if not self.dense_levels[l]] + [l for l in range(self.levels) if self.dense_levels[l]]:
            offsets[lvl] = rows
            rows += vertices[lvl] if self.dense_levels[lvl] else table
        self.level_offsets = offsets
        self.table_rows = rows
        self.table = nn.Parameter(torch.empty(rows, self.features_per_level).uniform_(-init_range, init_range))
        # the levels must be ordered dense-then-hashed for the two-slice index computation
        self.num_dense = sum(self.dense_levels)
        if any(self.dense_levels[self.num_dense :]) or not all(self.dense_levels[: self.num_dense]):
            raise ValueError("hash levels must grow: a dense level after a hashed one")
        self._consts: dict[tuple, tuple[Tensor, ...]] = {}

    # ---- constants per device/dtype ------------------------------------------------------------
    def _constants(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, ...]:
        key = (device, dtype)
        if key not in self._consts:
            res = torch.tensor(self.level_res, dtype=dtype, device=device)  # [L, 3]
            # Only the hash's low T bits are kept, and (x * p) mod 2^T = (x * (p mod 2^T)) mod 2^T:
            # with the primes reduced mod 2^T, every product fits int32 when the largest vertex
            # coordinate times 2^T does (T = 18 and 256 cells: 2^26), and the terms are computed
            # in int32 throughout (dense levels' terms are below 2^T anyway); else in int64.
            table = 1 << self.log2_table_size
            hashed_max = max([max(r) for r, d in zip(self.level_res, self.dense_levels) if not d], default=0)
            narrow = hashed_max * (table - 1) < 2**31 and self.table_rows < 2**31
            mult = []
            for lvl, r in enumerate(self.level_res):
                if self.dense_levels[lvl]:
                    mult.append([1, r[0] + 1, (r[0] + 1) * (r[1] + 1)])
                else:
                    mult.append([p % table for p in HASH_PRIMES] if narrow else list(HASH_PRIMES))
            itype = torch.int32 if narrow else torch.long
            mult = torch.tensor(mult, dtype=itype, device=device)  # [L, 3]
            offsets = torch.tensor(self.level_offsets, dtype=itype, device=device)  # [L]
            # dense levels: the row offset of corner c = 4i + 2j + k from the lower corner's row
            corner = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.int32)
            corner_offsets = (corner[None] * mult[: self.num_dense, None, :].to(torch.int32).cpu()).sum(-1)
            self._consts[key] = (res, mult, offsets, corner_offsets.to(torch.int32).to(device))  # [nd, 8]
        return self._consts[key]

    # ---- the encoding --------------------------------------------------------------------------
    def corners(self, xn: Tensor, out: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Level-major stencils: idx [L*P, 8] (int32 rows of the table) and trilinear weights
        [L*P, 8] (zero outside the box).  Corner c = 4i + 2j + k is the vertex (x+i, y+j, z+k).
        ``out``: [L, P, 8] int32 and weight tensors (views whose [P, 8] level slabs are
        contiguous) to write them into and return (weights not differentiable in the positions then).

        The per-axis terms are computed with the points on the innermost axis ([L, 3, P]), so
        each op is one vectorised pass (broadcasting over a trailing axis of size 2 is many
        times slower on the CPU); on hashed levels each of the 8 corners is then written in
        place into its column of the [L, P, 8] result, with no transposed copy, and on dense
        levels the 8 rows are the lower corner's row plus fixed offsets (one broadcast add)."""
        dtype = self.table.dtype
        res, mult, offsets, corner_offsets = self._constants(xn.device, dtype)
        p_count, L, nd = xn.shape[0], self.levels, self.num_dense
        xn = xn.to(dtype)
        inside = (xn.abs() <= 1.0 + _INSIDE_EPS).all(dim=-1).to(dtype)
        u = (xn.clamp(-1.0, 1.0).t().contiguous() + 1.0) * 0.5  # [3, P] in [0, 1]
        pos = u[None] * res[:, :, None]  # [L, 3, P] in cell units
        base = torch.minimum(pos.floor(), res[:, :, None] - 1.0)  # u = 1 falls in the last cell
        frac = pos - base
        lo = base.to(mult.dtype).mul_(mult[:, :, None])  # [L, 3, P]: the lower vertex's term
        hi = lo + mult[:, :, None]
        table_mask = (1 << self.log2_table_size) - 1
        codes = []
        for code in (lo, hi):
            code[nd:] &= table_mask
            code[:, 0] += offsets[:, None]  # the x term carries the level offset (see __init__)
            codes.append(code.to(torch.int32))  # (no copy when already int32)
        cx, cy, cz = [(codes[0][:, a], codes[1][:, a]) for a in range(3)]  # [L, P] each
        if out is not None:
            idx = out[0]
        else:
            idx = torch.empty(L, p_count, 8, dtype=torch.int32, device=xn.device)
        if nd:
            # dense levels: corner c's row is the lower corner's plus a fixed offset per level,
            # one broadcast add over [nd, P, 8] (the same integer sums as x + y + z per corner)
            first = cx[0][:nd] + cy[0][:nd]
            first += cz[0][:nd]
            torch.add(first[:, :, None], corner_offsets[:, None, :], out=idx[:nd])
        if nd < L:
            for i in (0, 1):
                for j in (0, 1):
                    xy = torch.bitwise_xor(cx[i][nd:], cy[j][nd:])
                    for k in (0, 1):
                        torch.bitwise_xor(xy, cz[k][nd:], out=idx[nd:, :, 4 * i + 2 * j + k])
        fy = frac[:, 1] * inside  # the outside mask rides on one axis' weights
        wx, wy, wz = (1.0 - frac[:, 0], frac[:, 0]), (inside - fy, fy), (1.0 - frac[:, 2], frac[:, 2])
        products = [wx[i] * wy[j] for i in (0, 1) for j in (0, 1)]
        if out is None and torch.is_grad_enabled() and frac.requires_grad:  # differentiable in the positions
            w = torch.stack([products[c // 2] * wz[c % 2] for c in range(8)], dim=-1)
        else:
            w = out[1] if out is not None else torch.empty(L, p_count, 8, dtype=dtype, device=xn.device)
            for c in range(8):
                torch.mul(products[c // 2], wz[c % 2], out=w[:, :, c])
        if out is not None:
            return idx, w
        return idx.view(L * p_count, 8), w.view(L * p_count, 8)

    def _chunk_points(self) -> int:
        return max(1, self.max_entries // (8 * self.levels))

    def _encode(self, xn: Tensor) -> Tensor:
        """The plain composition, differentiable in the positions too: level-major gathers
        through :func:`weighted_row_gather`, transposed to [P, L*F]."""
        p_count = xn.shape[0]
        idx, w = self.corners(xn)
        (feat,) = weighted_row_gather(idx, w, self.table)  # [L*P, F], level-major
        return feat.view(self.levels, p_count, self.features_per_level).transpose(0, 1).reshape(p_count, self.out_dim)

    def gather(self, xn: Tensor, table: Tensor, keep: bool = False) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """[P, L*F] features of ``table`` (not differentiated here) in chunks of at most
        ``max_entries`` corner entries: a chunk's stencils are computed ``_CORNER_ENTRIES`` at a
        time into its level-major [L, chunk, 8] layout, gathered by one ``embedding_bag`` and
        copied straight into the chunk's rows of the output.  ``keep``: also the stencils of the
        whole batch, idx and w [P*L, 8], chunk after chunk, for :func:`hash_table_grad`."""
        p_count, L, nf = xn.shape[0], self.levels, self.features_per_level
        chunk = self._chunk_points()
        step = max(1, min(chunk, _CORNER_ENTRIES // (8 * L)))
        out = table.new_empty(p_count, L * nf)
        idx_all = w_all = None
        if keep:
            idx_all = torch.empty(p_count * L, 8, dtype=torch.int32, device=xn.device)
            w_all = torch.empty(p_count * L, 8, dtype=table.dtype, device=xn.device)
        for s in range(0, p_count, chunk):
            e = min(p_count, s + chunk)
            if keep:
                idx, w = idx_all[s * L : e * L], w_all[s * L : e * L]
            else:
                idx = torch.empty((e - s) * L, 8, dtype=torch.int32, device=xn.device)
                w = torch.empty((e - s) * L, 8, dtype=table.dtype, device=xn.device)
            iv, wv = idx.view(L, e - s, 8), w.view(L, e - s, 8)
            for a in range(0, e - s, step):
                b = min(e - s, a + step)
                self.corners(xn[s + a : s + b], out=(iv[:, a:b], wv[:, a:b]))
            _level_to_point_major(bag_sum(idx, w, table), out[s:e], L)
        return out, idx_all, w_all

    def forward(self, xn: Tensor) -> Tensor:
        """xn: [P, 3] in [-1, 1] -> [P, L*F]."""
        p_count = xn.shape[0]
        if p_count == 0:
            return self.table.new_zeros(0, self.out_dim)
        if torch.is_grad_enabled() and xn.requires_grad:  # differentiable in the positions: the plain path
            chunk = self._chunk_points()
            if p_count <= chunk:
                return self._encode(xn)
            return torch.cat([self._encode(xn[s : s + chunk]) for s in range(0, p_count, chunk)])
        if torch.is_grad_enabled() and self.table.requires_grad:
            return _HashGather.apply(self.table, xn.detach(), self)
        return self.gather(xn, self.table)[0]

    def flops_per_point(self) -> int:
        """Per level: trilinear interpolation of F features (2*8*F) plus the spatial hash of the
        8 corners (8*3*2), counted for every level as the convention says (dense levels' index
        arithmetic costs about the same)."""
        return self.levels * (cost.trilinear_flops(self.features_per_level) + cost.HASH_FLOPS_PER_LEVEL_OVERHEAD)


def _row_unit(point_major: Tensor, levels: int, nf: int) -> torch.dtype | None:
    """The one-element dtype a row of ``nf`` features moves as (16 bytes: complex128, 8: int64),
    where ``point_major`` [P, L*F] has dense rows; None: copy feature by feature."""
    if point_major.stride(1) != 1 or point_major.stride(0) != levels * nf:
        return None
    return {16: torch.complex128, 8: torch.int64}.get(nf * point_major.element_size())


def _level_to_point_major(feat: Tensor, out: Tensor, levels: int) -> None:
    """Copy level-major features [L*P, F] into point-major rows ``out`` [P, L*F] (a view).

    Where a row of F features is 16 or 8 bytes it moves as one complex128 / int64 element: the
    transposing copy then has L elements per output row instead of L*F (about 1.6x faster for
    F = 4 float32).  A copy, so the bits are the same whichever way it goes."""
    p_count, nf = out.shape[0], feat.shape[1]
    src = feat.view(levels, p_count, nf)
    unit = _row_unit(out, levels, nf)
    if unit is not None:
        out.view(unit).copy_(src.view(unit).view(levels, p_count).t())
    else:
        out.view(p_count, levels, nf).copy_(src.transpose(0, 1))


def _point_to_level_major(g: Tensor, out: Tensor, levels: int) -> None:
    """The reverse of :func:`_level_to_point_major`: point-major g [P, L*F] into level-major
    ``out`` [L*P, F] (contiguous)."""
    p_count, nf = g.shape[0], out.shape[1]
    unit = _row_unit(g, levels, nf)
    if unit is not None:
        out.view(unit).view(levels, p_count).copy_(g.view(unit).t())
    else:
        out.view(levels, p_count, nf).copy_(g.view(p_count, levels, nf).transpose(0, 1))


def hash_table_grad(idx: Tensor, w: Tensor, g: Tensor, levels: int, chunk: int, rows: int) -> Tensor:
    """The table gradient [rows, F] of :meth:`HashEncoding.gather` with ``keep``: for the
    output gradient g [P, L*F] and the batch's stencils idx, w [P*L, 8] (chunks of ``chunk``
    points, each level-major), sum over entries of w * g into the rows idx.

    g is first made level-major like the stencils (one transposing copy), then per channel one
    weighted ``bincount`` over the whole batch.  It is the fastest scatter-add on the CPU here:
    per channel and 4M entries 7.5-8.5 ms, against 11.5 for ``index_add_`` and 11.5-13 for a
    ``complex64`` ``index_add_`` of two channels at once (niced micro-benchmark).  F calls in all,
    where a chunked autograd graph made F per chunk, zeroed and copied a [rows] result for each
    and summed the chunks' tables."""
    p_count, nf = g.shape[0], g.shape[1] // levels
    gl = g.new_empty(p_count * levels, nf)
    for s in range(0, p_count, chunk):
        e = min(p_count, s + chunk)
        _point_to_level_major(g[s:e], gl[s * levels : e * levels], levels)
    (t,) = row_gather_backward(idx, w, [gl], [rows])  # F <= 4: one weighted bincount per channel
    return t


class _HashGather(torch.autograd.Function):
    """:meth:`HashEncoding.gather` as a function of the table (positions not differentiated):
    the stencils of the whole batch are saved, and the backward pass is :func:`hash_table_grad`."""

    @staticmethod
    def forward(ctx, table: Tensor, xn: Tensor, enc: "HashEncoding") -> Tensor:
        out, idx, w = enc.gather(xn, table, keep=True)
        ctx.save_for_backward(idx, w)
        ctx.levels, ctx.chunk, ctx.rows = enc.levels, enc._chunk_points(), table.shape[0]
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        idx, w = ctx.saved_tensors
        return hash_table_grad(idx, w, g.contiguous(), ctx.levels, ctx.chunk, ctx.rows), None, None


class _TruncExp(torch.autograd.Function):
    """sigma = exp(min(s, 15)); d sigma / d s = exp(min(s, 15)) (never zero, never inf)."""

    @staticmethod
    def forward(ctx, s: Tensor) -> Tensor:
        out = torch.exp(s.clamp(max=TRUNC_EXP_MAX))
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        (out,) = ctx.saved_tensors
        return g * out


def trunc_exp(s: Tensor) -> Tensor:
    return _TruncExp.apply(s)


@register("hash")
class HashGridField(Field):
    """Instant-NGP-style field.  See the module docstring for the recipe and its sources."""

    def __init__(
        self,
        aabb: list | Tensor,
        levels: int = 8,
        features_per_level: int = 4,
        log2_table_size: int = 18,
        base_resolution: int = 16,
        finest_resolution: int = 256,
        geo_features: int = 15,
        density_hidden: int = 64,
        color_hidden: int = 64,
        color_layers: int = 2,
        sh_degree: int = 4,
        sampling_resolution: int | None = None,
        density_activation: str = "trunc_exp",
        alpha_init: float | None = None,
        lr_table: float = 1e-2,
        lr_mlp: float = 1e-2,
        weight_decay_mlp: float = 1e-6,
        adam_eps: float = 1e-15,
    ) -> None:
        super().__init__(aabb)
        if density_activation not in ("trunc_exp", "softplus"):
            raise ValueError(f"hash: density_activation must be 'trunc_exp' or 'softplus', got {density_activation!r}")
        self._init_kwargs = dict(
            aabb=self.aabb.tolist(),
            levels=int(levels),
            features_per_level=int(features_per_level),
            log2_table_size=int(log2_table_size),
            base_resolution=int(base_resolution),
            finest_resolution=int(finest_resolution),
            geo_features=int(geo_features),
            density_hidden=int(density_hidden),
            color_hidden=int(color_hidden),
            color_layers=int(color_layers),
            sh_degree=int(sh_degree),
            sampling_resolution=None if sampling_resolution is None else int(sampling_resolution),
            density_activation=str(density_activation),
            alpha_init=None if alpha_init is None else float(alpha_init),
            lr_table=float(lr_table),
            lr_mlp=float(lr_mlp),
            weight_decay_mlp=float(weight_decay_mlp),
            adam_eps=float(adam_eps),
        )
        self.density_activation = density_activation
        self.sh_degree = int(sh_degree)
        self.lr_table, self.lr_mlp = float(lr_table), float(lr_mlp)
        self.weight_decay_mlp, self.adam_eps = float(weight_decay_mlp), float(adam_eps)
        extent = self.aabb[1] - self.aabb[0]
        if (extent <= 0).any():
            raise ValueError(f"hash: the box must have positive extent, got {self.aabb.tolist()}")
        axis_scale = (extent / extent.max()).tolist()
        if sampling_resolution is None:
            sampling_resolution = max(1, int(finest_resolution) // 2)
        if sampling_resolution < 1:
            raise ValueError(f"hash: sampling_resolution must be >= 1, got {sampling_resolution}")
        self.sampling_grid = [max(1, int(round(sampling_resolution * s))) for s in axis_scale]
        self.encoding = HashEncoding(levels, features_per_level, log2_table_size, base_resolution, finest_resolution, axis_scale)
        self.density_net = MLP([self.encoding.out_dim, density_hidden, 1 + geo_features])
        self.color_net = MLP([1 + geo_features + spherical_harmonics_dim(sh_degree)] + [color_hidden] * color_layers + [3])
        if alpha_init is not None:
            # start the log-density output where alpha over one sampling voxel is alpha_init
            if not 0.0 < alpha_init < 1.0:
                raise ValueError(f"hash: alpha_init must be in (0, 1), got {alpha_init}")
            voxel = float(((self.aabb[1] - self.aabb[0]) / torch.tensor(self.sampling_grid)).mean())
            sigma0 = -math.log1p(-alpha_init) / voxel
            raw0 = math.log(sigma0) if density_activation == "trunc_exp" else math.log(math.expm1(sigma0))
            with torch.no_grad():
                self.density_net[-1].bias[0] = raw0

    # ---- the field -----------------------------------------------------------------------------
    def _density_and_geo(self, x: Tensor) -> tuple[Tensor, Tensor]:
        xn = self.normalize(x)
        inside = (xn.abs() <= 1.0 + _INSIDE_EPS).all(dim=-1)
        h = self.density_net(self.encoding(xn))
        raw = h[:, 0]
        sigma = trunc_exp(raw) if self.density_activation == "trunc_exp" else F.softplus(raw)
        return torch.where(inside, sigma, torch.zeros_like(sigma)), h

    def density(self, x: Tensor) -> Tensor:
        cost.record(self.cost_name + ".density", x.shape[0], self.flops_per_point()["density"])
        return self._density_and_geo(x)[0]

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        cost.record(self.cost_name + ".forward", x.shape[0], self.flops_per_point()["forward"])
        sigma, h = self._density_and_geo(x)
        sh = spherical_harmonics(d.to(h.dtype), self.sh_degree)
        rgb = torch.sigmoid(self.color_net(h, sh))
        return rgb, sigma

    # ---- accounting ----------------------------------------------------------------------------
    def resolution(self) -> dict[str, Any]:
        return {
            "voxel_grid": list(self.sampling_grid),
            "finest_level": list(self.encoding.level_res[-1]),
            "finest_resolution": self.encoding.finest_resolution,
            "base_resolution": self.encoding.base_resolution,
            "levels": self.encoding.levels,
            "log2_table_size": self.encoding.log2_table_size,
            "dense_levels": int(self.encoding.num_dense),
        }

    def flops_per_point(self) -> dict[str, float]:
        density = self.encoding.flops_per_point() + cost.mlp_flops(self.density_net.widths)
        return {"forward": float(density + cost.mlp_flops(self.color_net.widths)), "density": float(density)}

    def param_groups(self) -> list[dict[str, Any]]:
        mlp = list(self.density_net.parameters()) + list(self.color_net.parameters())
        return [
            {"name": "hash_table", "params": [self.encoding.table], "lr": self.lr_table, "eps": self.adam_eps},
            {"name": "mlp", "params": mlp, "lr": self.lr_mlp, "eps": self.adam_eps, "weight_decay": self.weight_decay_mlp},
        ]

    @classmethod
    def scale_capacity(cls, kwargs: dict[str, Any], factor: float) -> dict[str, Any]:
        """About ``factor`` x the parameters: T += round(log2 factor), N_max *= factor^(1/3)."""
        if factor <= 0:
            raise ValueError(f"hash: capacity factor must be positive, got {factor}")
        out = dict(kwargs)
        t = int(kwargs.get("log2_table_size", 19)) + int(round(math.log2(factor)))
        out["log2_table_size"] = max(1, min(30, t))
        n_min = int(kwargs.get("base_resolution", 16))
        grow = factor ** (1.0 / 3.0)
        out["finest_resolution"] = max(n_min, int(round(int(kwargs.get("finest_resolution", 512)) * grow)))
        if kwargs.get("sampling_resolution") is not None:
            out["sampling_resolution"] = max(1, int(round(int(kwargs["sampling_resolution"]) * grow)))
        return out
