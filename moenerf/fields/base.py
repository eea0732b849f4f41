"""The one interface: a field.

``rgb, sigma = field(x, d)`` for points ``x: [P, 3]`` and unit directions
``d: [P, 3]``; ``rgb`` in [0, 1], ``sigma >= 0`` (activated, physical units:
per world unit of length).  Plus what the system needs to account for it: its
resolution, its parameter groups, the FLOPs it spends per point, and the
constructor arguments that rebuild it from a checkpoint.

A field may *report* auxiliary losses and statistics from its forward pass
(the mixture of experts reports its L_rw-aux and per-expert point counts); the
trainer adds every reported loss and logs every reported statistic without
knowing which field produced them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor, nn

if TYPE_CHECKING:  # render.py imports no field code; the hint only
    from moenerf.render import RenderSettings


class Field(nn.Module):
    """Base class of every radiance field (experts and mixtures alike)."""

    family: ClassVar[str] = "field"

    def __init__(self, aabb: Tensor | list) -> None:
        super().__init__()
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).reshape(2, 3).clone())
        self.cost_name = self.family
        self._reported_losses: dict[str, Tensor] = {}
        self._reported_stats: dict[str, float] = {}
        self._init_kwargs: dict[str, Any] = {}

    # ---- the contract -------------------------------------------------------------------------
    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def density(self, x: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Activated density alone, [P]: cheaper than a full forward for most fields."""
        raise NotImplementedError

    def skip_density(self, x: Tensor) -> Tensor:
        """A density the renderer may use to skip empty space and spent rays before the full
        forward pass.  Defaults to :meth:`density`; the mixture answers with its density filter."""
        return self.density(x)

    def resolution(self) -> dict[str, Any]:  # pragma: no cover - abstract
        """What "resolution" means for this family.  Must hold ``voxel_grid``: [nx, ny, nz] of the
        finest grid the field resolves; the sampling step is set in units of its voxels."""
        raise NotImplementedError

    @classmethod
    def scale_capacity(cls, kwargs: dict[str, Any], factor: float) -> dict[str, Any]:  # pragma: no cover
        """Constructor kwargs for a field of this family with about ``factor`` times the
        parameters of one built from ``kwargs`` (how the M experts of a mixture are sized)."""
        raise NotImplementedError(f"{cls.__name__} does not say how to scale its capacity")

    def flops_per_point(self) -> dict[str, float]:  # pragma: no cover - abstract
        """{"forward": FLOPs of one full evaluation, "density": FLOPs of ``density`` alone}."""
        raise NotImplementedError

    def param_groups(self) -> list[dict[str, Any]]:
        """Optimizer groups: dicts with ``name``, ``params`` and ``lr``."""
        return [{"name": "all", "params": list(self.parameters()), "lr": 1e-3}]

    def regularization(self) -> dict[str, Tensor]:
        """Losses that depend on the parameters alone (TV, L1 on factors), already weighted."""
        return {}

    def update_schedule(self, step: int) -> bool:
        """Called by the trainer before each step.  Returns True if the set or shape of
        parameters changed (e.g. a grid was upsampled), so the optimizer must be rebuilt."""
        return False

    def counted_tensors(self) -> dict[str, Tensor]:
        """Tensors whose non-zero entries make ||w||_0: every parameter, by default."""
        return dict(self.named_parameters())

    def extra_images(self, render_view) -> dict[str, Tensor]:
        """Pictures beside the renders of a test view ([H, W, 3] in [0, 1], by name).
        ``render_view(field)`` renders the current view with any field; none by default."""
        return {}

    # ---- hooks for what only some fields have (all no-ops here) ---------------------------------
    # A caller that knows nothing about a field's kind calls these at fixed points; a field with
    # something to add (a mixture: its filter's step, its routing shares) overrides them.  No
    # layer above the fields needs to name a kind of field.
    def adopt_render_settings(self, settings: "RenderSettings") -> "RenderSettings":
        """The settings every render of this field will use (called by ``render_settings_for``,
        hence by the trainer and the evaluator).  A field may keep what it needs from them and
        return adjusted ones (e.g. its own sampling step).  Default: unchanged."""
        return settings

    def begin_evaluation(self) -> None:
        """Called before the evaluator renders the views it measures (reset per-evaluation counters)."""

    def evaluation_observer(self) -> Any:
        """A context manager the evaluator enters around each render of the views it measures
        (and only those), with a ``seconds`` attribute: the time it took of those renders, which
        the render timings leave out; or None (the default) for nothing to observe."""
        return None

    def extra_results(self, rays: tuple[Tensor, Tensor], settings: "RenderSettings", occupancy: Any,
                      chunk: int, views: list | None = None) -> dict[str, Any]:
        """Sections for results.json after the evaluator rendered ``rays`` (origins, directions:
        [R, 3] each) with ``settings`` and ``occupancy``; ``views``: a few of the same renders, view
        by view, (origins, dirs, ``render_image`` output) each, made under :meth:`evaluation_observer`,
        which the field may render again to check what it reports (the evaluator's spot check,
        ``EvalConfig.check_views`` of them, spread over the split).  Each key becomes a top-level section,
        except ``metrics``, whose entries join the metrics.  A ``metrics["point_shares"]``
        mapping (sub-model name -> share of the points it evaluated) is what the report plots.
        None by default."""
        return {}

    # ---- checkpoints -----------------------------------------------------------------------------
    def init_kwargs(self) -> dict[str, Any]:
        """Constructor arguments that rebuild a field of the current shapes."""
        return dict(self._init_kwargs)

    # ---- reports -----------------------------------------------------------------------------------
    def report_loss(self, name: str, value: Tensor) -> None:
        self._reported_losses[name] = value

    def report_stat(self, name: str, value: float) -> None:
        self._reported_stats[name] = float(value)

    def collect_reports(self) -> tuple[dict[str, Tensor], dict[str, float]]:
        """Losses and statistics reported since the last call (and forget them)."""
        losses, stats = self._reported_losses, self._reported_stats
        self._reported_losses, self._reported_stats = {}, {}
        return losses, stats

    # ---- helpers for subclasses ------------------------------------------------------------------
    def normalize(self, x: Tensor) -> Tensor:
        """World coordinates to [-1, 1]^3 over the field's box (the grid_sample convention)."""
        lo, hi = self.aabb[0].to(x.dtype), self.aabb[1].to(x.dtype)
        return (x - lo) / (hi - lo) * 2.0 - 1.0

    def num_parameters(self) -> int:
        return sum(t.numel() for t in self.counted_tensors().values())
