"""Samples along rays and packed volume rendering (the paper's Eq. 1).

The renderer takes any :class:`~moenerf.fields.base.Field` as a callback and
knows nothing about experts or gates.  Samples stay *packed*: one flat list of
points with the id of the ray each lies on (sorted by ray), a variable number
per ray, never padded to the longest ray.

Numerics.  alpha_i = -expm1(-sigma_i * delta_i) is exact for tiny optical
depths.  Transmittance T_i = exp(-sum_{j<i} sigma_j delta_j) is computed from
an exclusive per-ray sum of optical depths taken in float64 and exponentiated
-- a sum of non-negative numbers and an exp of a non-positive one, so it lies
in [0, 1] and cannot underflow into NaN the way a cumulative *product* of
(1 - alpha) followed by a division can.

The exclusive sum is *segmented*: each ray's optical depths are laid out in
their own row and summed along it, so a ray's transmittance is a function of
that ray's samples alone, in value and in rounding -- a NaN or a very opaque
ray elsewhere in the batch cannot reach it (a single cumulative sum over the
batch with each ray's start subtracted lets both through).  The optical depth
of a zero-length interval is 0 even where sigma is infinite (the integral over
an empty interval), not inf * 0 = NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from moenerf.cameras import ray_aabb_intersect
from moenerf.fields import native

# Optical depth above which a sample is opaque to float64 precision (exp(-800) == 0);
# clamping keeps sigma=inf or 1e30 finite without changing a rendered value.
MAX_OPTICAL_DEPTH = 800.0


@dataclass
class Samples:
    """Packed samples.  positions/directions: [S, 3]; ray_ids, t, deltas: [S]; ray_ids sorted."""

    positions: Tensor
    directions: Tensor
    ray_ids: Tensor
    t: Tensor
    deltas: Tensor
    num_rays: int

    def __len__(self) -> int:
        return int(self.ray_ids.shape[0])

    def select(self, keep: Tensor) -> "Samples":
        """Keep a subset (a boolean mask or sorted indices); order, hence ray sorting, is preserved.
        A mask becomes indices once: indexing five tensors with a mask would find them five times."""
        if keep.dtype == torch.bool:
            keep = keep.nonzero().squeeze(1)
        return Samples(
            self.positions.index_select(0, keep), self.directions.index_select(0, keep), self.ray_ids.index_select(0, keep),
            self.t.index_select(0, keep), self.deltas.index_select(0, keep), self.num_rays
        )


@dataclass
class RenderSettings:
    """How rays are sampled and composited.

    step_size:       world units between samples (see :func:`step_from_voxels`)
    skip_threshold:  samples whose alpha, or whose rendering weight under ``field.skip_density``,
                     is at or below this are dropped before the full forward (empty space and
                     spent rays); 0 disables skipping
    max_samples:     cap per ray (a safety net for tiny steps)
    """

    step_size: float
    near: float
    far: float
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    skip_threshold: float = 1e-4
    max_samples: int = 1024


@dataclass
class RenderOutput:
    rgb: Tensor  # [R, 3], background composited
    depth: Tensor  # [R], expected ray depth over the rendered weights
    opacity: Tensor  # [R], accumulated alpha
    weights: Tensor  # [S], per-sample rendering weight
    samples: Samples  # what was actually evaluated


def step_from_voxels(aabb: Tensor, grid_shape: list[int] | tuple[int, ...], ratio: float) -> float:
    """A step of ``ratio`` voxels of the given grid, as DVGO's ``stepsize`` (0.5 by default)."""
    voxel = ((aabb[1] - aabb[0]) / torch.as_tensor(grid_shape, dtype=aabb.dtype)).mean()
    return float(voxel) * ratio


def _ray_spans(origins: Tensor, dirs: Tensor, aabb: Tensor, near: float, far: float, step: float,
               max_samples: int, jitter: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Each ray's first sample start (with its jitter), its end, and its sample count [R]."""
    if step <= 0:
        raise ValueError(f"step size must be positive, got {step}")
    t_box_near, t_box_far = ray_aabb_intersect(origins, dirs, aabb.to(origins.dtype))
    t_start = t_box_near.clamp(min=near)
    t_end = t_box_far.clamp(max=far)
    if jitter is not None:
        t_start = t_start + jitter.to(t_start.dtype) * step
    length = (t_end - t_start).clamp(min=0)
    counts = torch.ceil(length / step).clamp(max=max_samples).to(torch.long)
    counts = torch.where(length > 0, counts, torch.zeros_like(counts))
    return t_start, t_end, counts


def sample_uniform(
    origins: Tensor,
    dirs: Tensor,
    aabb: Tensor,
    near: float,
    far: float,
    step: float,
    max_samples: int = 1024,
    jitter: Tensor | None = None,
) -> Samples:
    """Uniform samples inside [near, far] clipped to the box, at interval midpoints.

    A ray that misses the box gets no sample.  ``jitter`` ([R] in [0, 1)) shifts each
    ray's samples by a fraction of a step (training-time anti-aliasing).
    """
    t_start, t_end, counts = _ray_spans(origins, dirs, aabb, near, far, step, max_samples, jitter)
    num_rays = origins.shape[0]
    total = int(counts.sum())
    ray_ids = torch.repeat_interleave(torch.arange(num_rays, device=origins.device), counts)
    starts = torch.cumsum(counts, 0) - counts
    # index_select, not t_start[ray_ids]: advanced indexing of a 1-D tensor by a long index is
    # several times slower on the CPU (0.18 against 0.03 ms for 60k points), the same values
    k = torch.arange(total, device=origins.device) - starts.index_select(0, ray_ids)
    t0 = t_start.index_select(0, ray_ids) + k.to(origins.dtype) * step
    t1 = torch.minimum(t0 + step, t_end.index_select(0, ray_ids))
    deltas = (t1 - t0).clamp(min=0)
    t_mid = 0.5 * (t0 + t1)
    sample_dirs = dirs.index_select(0, ray_ids)
    positions = origins.index_select(0, ray_ids) + sample_dirs * t_mid[:, None]
    return Samples(positions, sample_dirs, ray_ids, t_mid, deltas, num_rays)


def sample_occupied(
    origins: Tensor,
    dirs: Tensor,
    aabb: Tensor,
    near: float,
    far: float,
    step: float,
    max_samples: int = 1024,
    jitter: Tensor | None = None,
    occupancy=None,
) -> Samples:
    """:func:`sample_uniform`'s samples that ``occupancy`` (an
    :class:`~moenerf.occupancy.OccupancyGrid`, or None for all) keeps.  On the CPU one native
    pass (moenerf/fields/native/render.c) generates and filters them, writing only the kept
    samples, with the same float operations, so the same values; elsewhere, or without the
    native library, :func:`sample_uniform` then the grid's query."""
    occupied = box = None
    if occupancy is not None:
        occupied, box = occupancy.occupied, occupancy.aabb
    if native.applies_to_rays(origins, dirs, occupied, box):
        t_start, t_end, counts = _ray_spans(origins, dirs, aabb, near, far, step, max_samples, jitter)
        return Samples(*native.sample_occupied(origins, dirs, t_start, t_end, counts, step, occupied, box), origins.shape[0])
    samples = sample_uniform(origins, dirs, aabb, near, far, step, max_samples, jitter)
    if occupancy is not None and len(samples):
        samples = samples.select(occupancy.query(samples.positions))
    return samples


def optical_depth(sigma: Tensor, deltas: Tensor) -> Tensor:
    """tau = sigma * delta clamped to [0, MAX_OPTICAL_DEPTH]; 0 over a zero-length interval
    even for sigma = +-inf (which would give inf * 0 = NaN).  A NaN sigma stays NaN so the
    trainer's non-finite guard sees it."""
    tau = sigma * deltas
    tau = torch.where((deltas == 0) & torch.isinf(sigma), torch.zeros_like(tau), tau)
    return tau.clamp(min=0, max=MAX_OPTICAL_DEPTH)


def alpha_from_density(sigma: Tensor, deltas: Tensor) -> Tensor:
    return -torch.expm1(-optical_depth(sigma, deltas))


def segmented_exclusive_sum(values: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    """sum_{j<i, same ray} values_j for packed values sorted by ray, one row per ray.

    The values fill a [num_rays, longest + 1] zero matrix row by row, sample k of a ray in
    column k + 1, and are summed along the rows: column k then holds the sum of the ray's
    first k samples, added in order, from that ray's values only -- no batch-wide running
    total is subtracted, whose rounding and NaNs would leak between rays.  The padding costs
    num_rays * longest elements, a few times the samples of a batch after skipping.
    """
    if values.numel() == 0:
        return values.clone()
    if native.applies_to_sums(values, ray_ids):  # one C pass, the same additions in the same order
        return native.segment_exclusive_sum(values, ray_ids)
    return _segmented_exclusive_sum_table(values, ray_ids, num_rays)


def _segmented_exclusive_sum_table(values: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    """:func:`segmented_exclusive_sum` in PyTorch operations (the table)."""
    counts = torch.bincount(ray_ids, minlength=num_rays)
    columns = torch.arange(int(counts.max()) + 1, device=values.device)
    filled = columns[None, :] < counts[:, None]  # [R, W]: column k holds the ray's sample k
    # sample k written one column later; masked_scatter fills row-major, i.e. in packed order
    shifted = torch.zeros_like(filled)
    shifted[:, 1:] = filled[:, :-1]
    table = values.new_zeros(filled.shape).masked_scatter(shifted, values)
    return table.cumsum(1).masked_select(filled)


def transmittance_from_depth(tau: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    """T_i = exp(-sum_{j<i, same ray} tau_j), the sum taken in float64, returned in tau's dtype."""
    if tau.numel() == 0:
        return tau.clone()
    return torch.exp(-segmented_exclusive_sum(tau.to(torch.float64), ray_ids, num_rays)).to(tau.dtype)


def transmittance(sigma: Tensor, deltas: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    """T_i = exp(-sum_{j<i, same ray} sigma_j delta_j) for packed samples sorted by ray."""
    return transmittance_from_depth(optical_depth(sigma, deltas), ray_ids, num_rays)


def segment_sum(values: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    out = values.new_zeros((num_rays,) + tuple(values.shape[1:]))
    return out.index_add_(0, ray_ids, values)


def composite(
    rgb: Tensor, sigma: Tensor, samples: Samples, background: Tensor | tuple[float, float, float]
) -> RenderOutput:
    """Eq. 1 over packed samples, plus depth, opacity and background compositing."""
    n = samples.num_rays
    tau = optical_depth(sigma, samples.deltas)
    weights = transmittance_from_depth(tau, samples.ray_ids, n) * -torch.expm1(-tau)
    color = segment_sum(weights[:, None] * rgb, samples.ray_ids, n)
    opacity = segment_sum(weights, samples.ray_ids, n)
    depth = segment_sum(weights * samples.t, samples.ray_ids, n)
    bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
    color = color + (1.0 - opacity).clamp(min=0)[:, None] * bg
    return RenderOutput(color, depth, opacity, weights, samples)


@torch.no_grad()
def skip_empty(field, samples: Samples, threshold: float) -> Samples:
    """Drop samples whose alpha under ``field.skip_density`` is <= threshold, then those whose
    rendering weight is <= threshold (a spent ray): DVGO's two-stage fast skip."""
    if threshold <= 0 or len(samples) == 0:
        return samples
    alpha = alpha_from_density(field.skip_density(samples.positions), samples.deltas)
    keep = (alpha > threshold) | torch.isnan(alpha)  # a NaN is kept, to surface in the render, not skipped as empty
    keep = keep.nonzero().squeeze(1)
    samples, alpha = samples.select(keep), alpha.index_select(0, keep)
    if len(samples) == 0:
        return samples
    sigma_proxy = -torch.log1p(-alpha.clamp(max=1 - 1e-7)) / samples.deltas.clamp(min=1e-30)
    weights = transmittance(sigma_proxy, samples.deltas, samples.ray_ids, samples.num_rays) * alpha
    return samples.select((weights > threshold) | torch.isnan(weights))


def render_rays(
    field,
    origins: Tensor,
    dirs: Tensor,
    settings: RenderSettings,
    occupancy=None,
    jitter: Tensor | None = None,
) -> RenderOutput:
    """Sample, skip, evaluate the field on what is left, composite."""
    samples = sample_occupied(
        origins, dirs, field.aabb, settings.near, settings.far, settings.step_size, settings.max_samples, jitter, occupancy
    )
    samples = skip_empty(field, samples, settings.skip_threshold)
    rgb, sigma = field(samples.positions, samples.directions)
    return composite(rgb, sigma, samples, settings.background)


@torch.no_grad()
def render_image(
    field, origins: Tensor, dirs: Tensor, settings: RenderSettings, occupancy=None, chunk: int = 8192
) -> dict[str, Tensor]:
    """Render many rays in chunks without gradients.  Returns rgb [R,3], depth [R], opacity [R]
    and the number of samples the field evaluated."""
    rgbs, depths, opacities, evaluated = [], [], [], 0
    for s in range(0, origins.shape[0], chunk):
        out = render_rays(field, origins[s : s + chunk], dirs[s : s + chunk], settings, occupancy)
        rgbs.append(out.rgb)
        depths.append(out.depth)
        opacities.append(out.opacity)
        evaluated += len(out.samples)
    return {
        "rgb": torch.cat(rgbs),
        "depth": torch.cat(depths),
        "opacity": torch.cat(opacities),
        "num_samples": evaluated,
    }
