"""A TensoRF expert: the vector-matrix (VM) decomposition (Chen et al., "TensoRF", ECCV 2022).

Density and appearance are each a sum of three plane x line factor pairs: for the
axis pairs (x,y), (x,z), (y,z) a C-channel plane over the pair times a C-channel
line along the remaining axis (z, y, x).  Density sums every component; appearance
concatenates the 3C products and projects them with a basis matrix to ``app_dim``
features, decoded to view-dependent colour by TensoRF's default "MLP_Fea" decoder
(an MLP on [features, PE(features), view, PE(view)]).

Choices, and where they come from:

* density: sigma = distance_scale * softplus(f + density_shift), TensoRF's
  ``fea2denseAct="softplus"`` with its ``distance_scale`` 25 folded into sigma so that
  it is in physical units (per world unit) like every other field.  The shift is
  TensoRF's -10 only when asked for (``density_shift=-10``): by default it is set, as
  DVGO sets its own, so that zero factors give ``alpha_init`` (1e-2) over one final
  voxel.  TensoRF evaluates density at every sample, but our renderer drops samples
  whose alpha is <= 1e-4 *before* the forward pass, and -10 starts at an alpha of about
  1e-5 per step: every sample would be skipped and nothing would train;
* resolution from a voxel budget ``num_voxels`` (cubic voxels over the box, as the
  dense expert), optionally grown from ``num_voxels_init`` at ``upsample_steps``
  with TensoRF's log-spaced voxel counts; factors are resampled bilinearly
  (planes) and linearly (lines) with aligned corners;
* init: factors ~ N(0, init_scale^2), init_scale 0.1; learning rates: factors
  0.02, basis matrix and MLP 1e-3 (TensoRF's ``lr_init`` / ``lr_basis``);
* optional L1 on the density factors (TensoRF's ``density_L1``; weight
  ``l1_weight``, off by default);
* points outside the box read zero factors and have zero density.

Capacity: :meth:`TensoRFField.scale_capacity` scales the *parameters* by a
factor (what the mixture asks for).  A VM's parameters grow as the plane area,
i.e. as ``num_voxels ** (2/3)``, so the voxel budget grows by about
``factor ** 1.5``; the budget is solved for exactly from the parameter count.

Speed on the CPU: the plane/line lookups are not ``grid_sample`` calls but one
fused gather-and-weigh (``embedding_bag``) per factor table over all three
planes at once, on channels-last tables, with the corner indices (int32) and
weights computed once and shared by density and appearance, laid out point-major
so the products are the [P, 3C] the basis reads.  Gathers, products, the density
sum and the basis projection are one autograd function (:func:`vm_features`)
whose backward pass reuses the saved factors' memory for their gradients (a
fresh large tensor costs about as much in page faults as the arithmetic that
fills it) and shares one sort of the stencil rows between the two tables.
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
from moenerf.fields.dense_grid import grid_shape_for_budget
from moenerf.fields.encoding import MLP, positional_encoding, positional_encoding_dim, bag_sum, row_gather_backward, weighted_row_gather

# Plane i spans axes PLANE_AXES[i] = (width axis, height axis); its line runs along LINE_AXES[i].
PLANE_AXES = ((0, 1), (0, 2), (1, 2))
LINE_AXES = (2, 1, 0)
# A point is inside the box when |xn| <= 1 up to this slack (rounding of the normalisation).
_INSIDE_EPS = 1e-6


class VMCorners:
    """Shared interpolation stencils for every VM table of one resolution.

    plane_idx / plane_w: [3P, 4] rows into the flattened planes, point-major (row 3p + i is
    point p's stencil in plane i, so the gathered [3P, C] is the [P, 3C] concatenation the basis
    reads, with no copy); line_idx / line_w: [3P, 2]; inside: [P] bool.  Indices are int32 while
    the tables have < 2^31 rows (sorting them for the backward pass is about twice as fast).
    """

    __slots__ = ("plane_idx", "plane_w", "line_idx", "line_w", "inside", "num_points", "plane_stencil", "line_stencil")

    def __init__(self, plane_idx, plane_w, line_idx, line_w, inside, num_points, plane_stencil=None, line_stencil=None):
        self.plane_idx, self.plane_w = plane_idx, plane_w
        self.line_idx, self.line_w = line_idx, line_w
        self.inside, self.num_points = inside, num_points
        # the stencils of weighted_row_gather: each plane's 4 corners and each line's 2 at fixed
        # offsets from the first (every cell inside its plane or line, see vm_corners)
        self.plane_stencil, self.line_stencil = plane_stencil, line_stencil


class VMEncoding(nn.Module):
    """TensoRF's VM factors over [-1, 1]^3: xn [P, 3] -> [P, 3C] (the three plane x line products).

    Values sit on grid vertices with aligned corners (xn = -1 and 1 are the first and last
    vertex, as ``grid_sample(align_corners=True)``).  Points outside the box read zeros.
    Tables are channels-last: ``planes`` [sum_i n_a(i) n_b(i), C], ``lines`` [sum_i n_l(i), C].
    """

    def __init__(self, resolution: list[int] | tuple[int, int, int], channels: int, init_scale: float = 0.1) -> None:
        super().__init__()
        self.resolution = _check_resolution(resolution)
        self.channels = int(channels)
        if self.channels < 1:
            raise ValueError(f"VMEncoding needs at least one channel, got {channels}")
        self.out_dim = 3 * self.channels
        self.planes = nn.Parameter(init_scale * torch.randn(self._plane_rows(self.resolution), self.channels))
        self.lines = nn.Parameter(init_scale * torch.randn(self._line_rows(self.resolution), self.channels))

    # ---- layout --------------------------------------------------------------------------------
    @staticmethod
    def _plane_sizes(res: list[int]) -> list[int]:
        return [res[a] * res[b] for a, b in PLANE_AXES]

    @staticmethod
    def _line_sizes(res: list[int]) -> list[int]:
        return [res[v] for v in LINE_AXES]

    @classmethod
    def _plane_rows(cls, res: list[int]) -> int:
        return sum(cls._plane_sizes(res))

    @classmethod
    def _line_rows(cls, res: list[int]) -> int:
        return sum(cls._line_sizes(res))

    @staticmethod
    def num_parameters_for(resolution: list[int], channels: int) -> int:
        res = _check_resolution(resolution)
        return channels * (VMEncoding._plane_rows(res) + VMEncoding._line_rows(res))

    # ---- lookups -------------------------------------------------------------------------------
    def corners(self, xn: Tensor) -> VMCorners:
        """Corner indices and bilinear / linear weights of every plane and line, [P, 3] -> stencils."""
        return vm_corners(xn, self.resolution, self.planes.dtype)

    def lookup(self, c: VMCorners) -> Tensor:
        """The per-pair products, [P, 3C] (pair i = plane i x line i: columns [iC, (i+1)C))."""
        return vm_products(c, self.planes, self.lines)

    def forward(self, xn: Tensor) -> Tensor:
        """xn: [P, 3] in [-1, 1] -> [P, 3C]: pair 0's C channels, then pair 1's, then pair 2's."""
        return self.lookup(self.corners(xn))

    def flops_per_point(self) -> int:
        """Three bilinear plane lookups, three linear line lookups and the 3C products."""
        c = self.channels
        return 3 * (cost.bilinear_flops(c) + cost.linear_flops(c) + c)

    # ---- resolution ----------------------------------------------------------------------------
    def plane_views(self) -> list[Tensor]:
        """Each plane as [C, n_b, n_a] (a view, channels first)."""
        out, start = [], 0
        for (a, b), size in zip(PLANE_AXES, self._plane_sizes(self.resolution)):
            block = self.planes[start : start + size]
            out.append(block.t().reshape(self.channels, self.resolution[b], self.resolution[a]))
            start += size
        return out

    def line_views(self) -> list[Tensor]:
        """Each line as [C, n_l]."""
        out, start = [], 0
        for size in self._line_sizes(self.resolution):
            out.append(self.lines[start : start + size].t())
            start += size
        return out

    @torch.no_grad()
    def resample(self, resolution: list[int] | tuple[int, int, int]) -> None:
        """Resample the factors to a new resolution (TensoRF's upsampling), in place."""
        new = _check_resolution(resolution)
        planes = []
        for (a, b), p in zip(PLANE_AXES, self.plane_views()):
            q = F.interpolate(p[None], size=(new[b], new[a]), mode="bilinear", align_corners=True)[0]
            planes.append(q.reshape(self.channels, -1).t())
        lines = []
        for v, line in zip(LINE_AXES, self.line_views()):
            q = F.interpolate(line[None], size=new[v], mode="linear", align_corners=True)[0]
            lines.append(q.t())
        self.resolution = new
        self.planes = nn.Parameter(torch.cat(planes).contiguous())
        self.lines = nn.Parameter(torch.cat(lines).contiguous())

    def l1(self) -> Tensor:
        """TensoRF's density_L1: the sum over planes and lines of each one's mean |value|."""
        total = self.planes.new_zeros(())
        for part, sizes in ((self.planes, self._plane_sizes(self.resolution)), (self.lines, self._line_sizes(self.resolution))):
            for block in torch.split(part, sizes):
                total = total + block.abs().mean()
        return total


def _check_resolution(resolution) -> list[int]:
    res = [int(r) for r in resolution]
    if len(res) != 3 or min(res) < 2:
        raise ValueError(f"a VM resolution is three sizes >= 2, got {list(resolution)}")
    return res


def vm_corners(xn: Tensor, resolution: list[int], dtype: torch.dtype = torch.float32) -> VMCorners:
    """Stencils of the three planes and lines for points xn [P, 3] (see :class:`VMCorners`).

    The arithmetic runs on [P] vectors, axis by axis, and each stencil column is written in
    place into the point-major [P, 3, K] result (as :func:`~moenerf.fields.encoding.trilinear_corners`
    does): elementwise ops over a trailing axis of size 2 or 4 do not vectorise on the CPU.
    Weights are differentiable in xn when it requires a gradient."""
    p_count = xn.shape[0]
    device = xn.device
    xn = xn.to(dtype)
    inside = (xn.abs() <= 1.0 + _INSIDE_EPS).all(dim=-1).to(dtype)
    plane_sizes, line_sizes = VMEncoding._plane_sizes(resolution), VMEncoding._line_sizes(resolution)
    itype = torch.int32 if sum(plane_sizes) < 2**31 else torch.int64
    xc = xn.clamp(-1.0, 1.0).t()
    base, frac = [], []
    for axis, n in enumerate(resolution):
        pos = (xc[axis] + 1.0) * (0.5 * (n - 1))  # vertex units
        lo = pos.floor().clamp_(max=n - 2)  # the last vertex interpolates from its left cell
        frac.append(pos - lo)
        base.append(lo.to(itype))
    plane_idx = torch.empty(p_count, 3, 4, dtype=itype, device=device)
    line_idx = torch.empty(p_count, 3, 2, dtype=itype, device=device)
    plane_w, line_w = [], []
    plane_off = line_off = 0
    for i, ((a, b), v) in enumerate(zip(PLANE_AXES, LINE_AXES)):
        width = resolution[a]
        origin = torch.addcmul(base[a] + plane_off, base[b], torch.tensor(width, dtype=itype, device=device))
        for k, step in enumerate((0, 1, width, width + 1)):  # corners (b, a): 00, 01, 10, 11
            torch.add(origin, step, out=plane_idx[:, i, k])
        il = base[v] + line_off
        torch.add(il, 0, out=line_idx[:, i, 0])
        torch.add(il, 1, out=line_idx[:, i, 1])
        fa, fb = frac[a], frac[b] * inside  # zero weights outside the box
        gb = inside - fb
        plane_w.append(((gb, 1.0 - fa), (gb, fa), (fb, 1.0 - fa), (fb, fa)))  # factor pairs
        line_w.append(((1.0 - frac[v],), (frac[v],)))
        plane_off += plane_sizes[i]
        line_off += line_sizes[i]
    plane_w = _stack_columns(plane_w, 4)
    line_w = _stack_columns(line_w, 2)
    plane_stencil, line_stencil, p0, l0 = [], [], 0, 0
    for (a, _), size, lsize in zip(PLANE_AXES, plane_sizes, line_sizes):
        width = resolution[a]
        plane_stencil.append((p0, p0 + size, (0, 1, width, width + 1)))
        line_stencil.append((l0, l0 + lsize, (0, 1)))
        p0, l0 = p0 + size, l0 + lsize
    return VMCorners(plane_idx.view(3 * p_count, 4), plane_w, line_idx.view(3 * p_count, 2), line_w, inside > 0, p_count,
                     tuple(plane_stencil), tuple(line_stencil))


def _stack_columns(columns: list[tuple[tuple[Tensor, ...], ...]], k: int) -> Tensor:
    """[3P, k] from three tuples of k columns, each the product of one or two [P] factors
    (pair i's column j is the product of columns[i][j]), point-major.  Without autograd each
    product is written straight into its strided column (no temporary, no copy)."""
    first = columns[0][0][0]
    if torch.is_grad_enabled() and any(f.requires_grad for cols in columns for col in cols for f in col):
        prod = [[col[0] * col[1] if len(col) == 2 else col[0] for col in cols] for cols in columns]
        return torch.stack([torch.stack(c, dim=-1) for c in prod], dim=1).view(-1, k)
    out = torch.empty(first.shape[0], 3, k, dtype=first.dtype, device=first.device)
    for i, cols in enumerate(columns):
        for j, col in enumerate(cols):
            if len(col) == 2:
                torch.mul(col[0], col[1], out=out[:, i, j])
            else:
                out[:, i, j] = col[0]
    return out.view(-1, k)


def vm_products(c: VMCorners, *tables: Tensor) -> Tensor | tuple[Tensor, ...]:
    """plane x line products [P, 3C] for (planes, lines) table pairs given flat:
    ``vm_products(c, planes, lines)`` or ``vm_products(c, planes_a, lines_a, planes_b, lines_b)``
    (the latter gathers both in one pass over the shared stencils and returns a tuple).
    The plain autograd composition; :func:`vm_features` is the fused form the field uses."""
    planes, lines = tables[0::2], tables[1::2]
    pf = weighted_row_gather(c.plane_idx, c.plane_w, *planes)
    lf = weighted_row_gather(c.line_idx, c.line_w, *lines)
    out = tuple((p * l).view(c.num_points, 3 * p.shape[1]) for p, l in zip(pf, lf))
    return out[0] if len(out) == 1 else out


def vm_features(c: VMCorners, density: tuple[Tensor, Tensor], app: tuple[Tensor, Tensor, Tensor] | None = None):
    """TensoRF's two reads of shared stencils: the density feature [P] (the sum of every
    product of the density factors) and, given ``app = (planes, lines, basis)``, the appearance
    features [P, D] = products @ basis^T.  The same values as :func:`vm_products` followed by a
    sum and a matmul; one autograd function (:class:`_VMFeatures`) when only the tables need
    gradients, the plain composition when the stencil weights do (gradients in positions)."""
    if c.num_points == 0 or c.plane_w.requires_grad or c.line_w.requires_grad:
        if app is None:
            return vm_products(c, *density).sum(dim=1), None
        dens, prod = vm_products(c, *density, *app[:2])
        return dens.sum(dim=1), prod @ app[2].t()
    tables = (*density, *(app if app is not None else (None, None, None)))
    return _VMFeatures.apply(c.plane_idx, c.plane_w, c.line_idx, c.line_w, (c.plane_stencil, c.line_stencil), *tables)


class _VMFeatures(torch.autograd.Function):
    """Forward: the four gathers (``embedding_bag``), the density products summed per point, the
    appearance products and their projection.  Backward without a fresh [P, 3C] tensor: the
    gradient of each gathered factor is written over its partner (d/dp (p l) = l), the
    projection's input gradient over the saved products, and the table gradients are sorted
    segment sums sharing one sort of the plane rows and one of the line rows
    (:func:`~moenerf.fields.encoding.row_gather_backward`).  The saved factors are overwritten,
    so a second backward through one graph fails autograd's version check."""

    @staticmethod
    def forward(ctx, plane_idx, plane_w, line_idx, line_w, stencils, planes_d, lines_d, planes_a, lines_a, basis):
        p_count = plane_idx.shape[0] // 3
        ctx.stencils = stencils
        ctx.plane_rows = [t.shape[0] for t in (planes_d, planes_a) if t is not None]
        ctx.line_rows = [t.shape[0] for t in (lines_d, lines_a) if t is not None]
        pf_d = bag_sum(plane_idx, plane_w, planes_d).view(p_count, -1)
        lf_d = bag_sum(line_idx, line_w, lines_d).view(p_count, -1)
        dens = (pf_d * lf_d).sum(dim=1)
        if planes_a is None:
            ctx.save_for_backward(plane_idx, plane_w, line_idx, line_w, pf_d, lf_d)
            feat = plane_w.new_zeros(p_count, 0)
            ctx.mark_non_differentiable(feat)
            return dens, feat
        pf_a = bag_sum(plane_idx, plane_w, planes_a).view(p_count, -1)
        lf_a = bag_sum(line_idx, line_w, lines_a).view(p_count, -1)
        prod = pf_a * lf_a
        feat = prod.mm(basis.t())
        ctx.save_for_backward(plane_idx, plane_w, line_idx, line_w, pf_d, lf_d, pf_a, lf_a, prod, basis)
        return dens, feat

    @staticmethod
    @once_differentiable
    def backward(ctx, g_dens, g_feat):
        plane_idx, plane_w, line_idx, line_w, pf_d, lf_d, *app = ctx.saved_tensors
        needs = ctx.needs_input_grad
        plane_grads, line_grads = [None] * len(ctx.plane_rows), [None] * len(ctx.line_rows)
        if g_dens is not None and (needs[5] or needs[6]):
            gd = g_dens[:, None]
            plane_grads[0], line_grads[0] = lf_d.mul_(gd), pf_d.mul_(gd)  # d/dp = g l, d/dl = g p
        grad_basis = None
        if app and g_feat is not None:
            pf_a, lf_a, prod, basis = app
            if needs[9]:
                grad_basis = g_feat.t().mm(prod)
            if needs[7] or needs[8]:
                g_prod = torch.mm(g_feat, basis, out=prod)
                plane_grads[1], line_grads[1] = lf_a.mul_(g_prod), pf_a.mul_(g_prod)
        plane_stencil, line_stencil = ctx.stencils
        out_planes = row_gather_backward(plane_idx, plane_w, [_flat(g) for g in plane_grads], ctx.plane_rows, plane_stencil)
        out_lines = row_gather_backward(line_idx, line_w, [_flat(g) for g in line_grads], ctx.line_rows, line_stencil)
        out_planes += [None] * (2 - len(out_planes))
        out_lines += [None] * (2 - len(out_lines))
        return (None, None, None, None, None, out_planes[0], out_lines[0], out_planes[1], out_lines[1], grad_basis)


def _flat(g: Tensor | None) -> Tensor | None:
    """A [P, 3C] gradient as the [3P, C] rows of the gathered stencils."""
    return None if g is None else g.view(-1, g.shape[1] // 3)


def voxel_schedule(num_voxels_init: int, num_voxels: int, num_stages: int) -> list[int]:
    """TensoRF's voxel counts: log-spaced from init to final over ``num_stages`` upsamplings."""
    if num_stages == 0:
        return [int(num_voxels)]
    lo, hi = math.log(num_voxels_init), math.log(num_voxels)
    return [int(round(math.exp(lo + (hi - lo) * k / num_stages))) for k in range(num_stages + 1)]


@register("tensorf")
class TensoRFField(Field):
    """TensoRF VM field.  See the module docstring for the recipe and its sources."""

    def __init__(
        self,
        aabb: list | Tensor,
        num_voxels: int = 128**3,
        density_components: int = 16,
        app_components: int = 48,
        app_dim: int = 27,
        mlp_hidden: int = 128,
        feature_freqs: int = 2,
        view_freqs: int = 2,
        density_shift: float | None = None,
        alpha_init: float = 1e-2,
        distance_scale: float = 25.0,
        init_scale: float = 0.1,
        upsample_steps: list[int] | tuple[int, ...] = (200, 400, 600, 800),
        num_voxels_init: int | None = 32**3,
        current_num_voxels: int | None = None,
        l1_weight: float = 0.0,
        lr_factors: float = 0.02,
        lr_mlp: float = 1e-3,
    ) -> None:
        super().__init__(aabb)
        upsample_steps = sorted(int(s) for s in upsample_steps)
        if num_voxels_init is None:
            # without a stated start, upsampling begins at a third of the final size per axis
            num_voxels_init = num_voxels if not upsample_steps else max(8, int(num_voxels) // 27)
        num_voxels_init = min(int(num_voxels_init), int(num_voxels))  # a schedule only grows
        if current_num_voxels is None:
            current_num_voxels = voxel_schedule(num_voxels_init, num_voxels, len(upsample_steps))[0]
        for name, value in (("num_voxels", num_voxels), ("num_voxels_init", num_voxels_init), ("current_num_voxels", current_num_voxels)):
            if int(value) < 8:
                raise ValueError(f"tensorf: {name} must be at least 8, got {value}")
        self._init_kwargs = dict(
            aabb=self.aabb.tolist(),
            num_voxels=int(num_voxels),
            density_components=int(density_components),
            app_components=int(app_components),
            app_dim=int(app_dim),
            mlp_hidden=int(mlp_hidden),
            feature_freqs=int(feature_freqs),
            view_freqs=int(view_freqs),
            density_shift=None if density_shift is None else float(density_shift),
            alpha_init=float(alpha_init),
            distance_scale=float(distance_scale),
            init_scale=float(init_scale),
            upsample_steps=upsample_steps,
            num_voxels_init=int(num_voxels_init),
            current_num_voxels=int(current_num_voxels),
            l1_weight=float(l1_weight),
            lr_factors=float(lr_factors),
            lr_mlp=float(lr_mlp),
        )
        self.num_voxels = int(num_voxels)
        self.upsample_steps = upsample_steps
        self.voxel_counts = voxel_schedule(int(num_voxels_init), self.num_voxels, len(upsample_steps))
        self.distance_scale = float(distance_scale)
        final_shape = grid_shape_for_budget(self.aabb, self.num_voxels)
        self.voxel_size = float(((self.aabb[1] - self.aabb[0]) / torch.tensor(final_shape)).mean())
        if density_shift is None:
            if not 0.0 < alpha_init < 1.0:
                raise ValueError(f"tensorf: alpha_init must be in (0, 1), got {alpha_init}")
            # zero factors give sigma0 with alpha_init over one final voxel: -log(1 - a) = sigma0 * voxel
            sigma0 = -math.log1p(-alpha_init) / self.voxel_size
            density_shift = math.log(math.expm1(sigma0 / self.distance_scale))
        self.density_shift = float(density_shift)
        self.feature_freqs, self.view_freqs = int(feature_freqs), int(view_freqs)
        self.l1_weight, self.lr_factors, self.lr_mlp = float(l1_weight), float(lr_factors), float(lr_mlp)

        shape = grid_shape_for_budget(self.aabb, int(current_num_voxels))
        self.density_vm = VMEncoding(shape, density_components, init_scale)
        self.app_vm = VMEncoding(shape, app_components, init_scale)
        self.basis = nn.Linear(self.app_vm.out_dim, app_dim, bias=False)
        mlp_in = positional_encoding_dim(app_dim, feature_freqs) + positional_encoding_dim(3, view_freqs)
        self.rgbnet = MLP([mlp_in, mlp_hidden, mlp_hidden, 3])
        with torch.no_grad():
            self.rgbnet[-1].bias.zero_()

    # ---- the field -----------------------------------------------------------------------------
    def _sigma(self, feature: Tensor, inside: Tensor) -> Tensor:
        sigma = self.distance_scale * F.softplus(feature + self.density_shift)
        return torch.where(inside, sigma, torch.zeros_like(sigma))

    def density(self, x: Tensor) -> Tensor:
        cost.record(self.cost_name + ".density", x.shape[0], self.flops_per_point()["density"])
        c = self.density_vm.corners(self.normalize(x))
        feature, _ = vm_features(c, (self.density_vm.planes, self.density_vm.lines))
        return self._sigma(feature, c.inside)

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        cost.record(self.cost_name + ".forward", x.shape[0], self.flops_per_point()["forward"])
        c = self.density_vm.corners(self.normalize(x))
        dens, feat = vm_features(
            c, (self.density_vm.planes, self.density_vm.lines), (self.app_vm.planes, self.app_vm.lines, self.basis.weight)
        )
        sigma = self._sigma(dens, c.inside)
        d = d.to(feat.dtype)
        rgb = torch.sigmoid(self.rgbnet(positional_encoding(feat, self.feature_freqs), positional_encoding(d, self.view_freqs)))
        return rgb, sigma

    # ---- accounting ----------------------------------------------------------------------------
    def resolution(self) -> dict[str, Any]:
        return {
            "voxel_grid": list(self.density_vm.resolution),
            "final_voxel_grid": grid_shape_for_budget(self.aabb, self.num_voxels),
            "num_voxels": self.num_voxels,
            "density_components": self.density_vm.channels,
            "app_components": self.app_vm.channels,
        }

    def flops_per_point(self) -> dict[str, float]:
        density = self.density_vm.flops_per_point() + self.density_vm.out_dim  # + the sum over components
        forward = (
            density
            + self.app_vm.flops_per_point()
            + 2 * self.basis.in_features * self.basis.out_features
            + cost.mlp_flops(self.rgbnet.widths)
        )
        return {"forward": float(forward), "density": float(density)}

    def param_groups(self) -> list[dict[str, Any]]:
        return [
            {"name": "density_factors", "params": [self.density_vm.planes, self.density_vm.lines], "lr": self.lr_factors},
            {"name": "app_factors", "params": [self.app_vm.planes, self.app_vm.lines], "lr": self.lr_factors},
            {"name": "basis", "params": [self.basis.weight], "lr": self.lr_mlp},
            {"name": "rgbnet", "params": list(self.rgbnet.parameters()), "lr": self.lr_mlp},
        ]

    def regularization(self) -> dict[str, Tensor]:
        if self.l1_weight <= 0:
            return {}
        return {"l1_density": self.l1_weight * self.density_vm.l1()}

    def update_schedule(self, step: int) -> bool:
        if step not in self.upsample_steps:
            return False
        current = self.voxel_counts[self.upsample_steps.index(step) + 1]
        if current == self._init_kwargs["current_num_voxels"]:
            return False  # resumed past this upsampling already
        shape = grid_shape_for_budget(self.aabb, current)
        self.density_vm.resample(shape)
        self.app_vm.resample(shape)
        self._init_kwargs["current_num_voxels"] = int(current)
        return True

    @classmethod
    def scale_capacity(cls, kwargs: dict[str, Any], factor: float) -> dict[str, Any]:
        """A field with about ``factor`` x the parameters: the final voxel budget solved for from
        the parameter count (factors grow as num_voxels^(2/3), so roughly factor^1.5 voxels);
        an upsampling schedule keeps its initial-to-final ratio."""
        if factor <= 0:
            raise ValueError(f"tensorf: capacity factor must be positive, got {factor}")
        out = dict(kwargs)
        out.pop("current_num_voxels", None)
        base_voxels = int(kwargs.get("num_voxels", 128**3))
        target = factor * _parameter_count(kwargs, base_voxels)
        lo, hi = 8.0, max(16.0, base_voxels * max(factor, 1.0) ** 1.5 * 4)
        for _ in range(60):  # bisection on log(num_voxels); parameters grow monotonically
            mid = math.sqrt(lo * hi)
            if _parameter_count(kwargs, int(round(mid))) < target:
                lo = mid
            else:
                hi = mid
        out["num_voxels"] = int(round(hi))
        if kwargs.get("num_voxels_init") is not None:
            out["num_voxels_init"] = max(8, int(round(kwargs["num_voxels_init"] * out["num_voxels"] / base_voxels)))
        return out


def _parameter_count(kwargs: dict[str, Any], num_voxels: int) -> int:
    """Parameters of a TensoRF field with these kwargs at a final budget of ``num_voxels``."""
    aabb = torch.as_tensor(kwargs["aabb"], dtype=torch.float32).reshape(2, 3)
    shape = grid_shape_for_budget(aabb, max(8, num_voxels))
    dc, ac = int(kwargs.get("density_components", 16)), int(kwargs.get("app_components", 48))
    app_dim, hidden = int(kwargs.get("app_dim", 27)), int(kwargs.get("mlp_hidden", 128))
    mlp_in = positional_encoding_dim(app_dim, int(kwargs.get("feature_freqs", 2))) + positional_encoding_dim(
        3, int(kwargs.get("view_freqs", 2))
    )
    mlp = mlp_in * hidden + hidden + hidden * hidden + hidden + hidden * 3 + 3
    return VMEncoding.num_parameters_for(shape, dc) + VMEncoding.num_parameters_for(shape, ac) + 3 * ac * app_dim + mlp
