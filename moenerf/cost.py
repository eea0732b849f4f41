"""Counting what actually ran: points per component times that component's cost.

Fields call :func:`record` from their forward passes.  Outside a
:class:`FlopMeter` context a record is a no-op costing one attribute lookup, so
training pays nothing for the bookkeeping.

Convention (written into every results.json as ``flops_convention``):

* FLOPs = 2 x multiply-accumulates of the dense layers (the same convention as
  ``torch.utils.flop_counter.FlopCounterMode``; tests cross-check it);
* a trilinear grid lookup costs 2 x 8 x C per point (8 corners, C channels, one
  multiply and one add each); a bilinear plane lookup 2 x 4 x C; a linear line
  lookup 2 x 2 x C; a hash level 2 x 8 x F plus 8 x 3 x 2 for the spatial hash
  (three multiplies and two xors per corner);
* element-wise activations, encodings and the compositing arithmetic are not
  counted (they are a few FLOPs per point against hundreds).
"""

from __future__ import annotations

import threading
from collections import defaultdict
from dataclasses import dataclass, field

FLOPS_CONVENTION = {
    "name": "moenerf-flops-v1",
    "unit": "FLOP = 2 x MAC",
    "counted": [
        "dense layers: 2 * in * out per point",
        "trilinear grid lookup: 2 * 8 * C per point",
        "bilinear plane lookup: 2 * 4 * C per point; linear line lookup: 2 * 2 * C per point",
        "hash level: 2 * 8 * F (interpolation) + 48 (spatial hash of 8 corners) per point",
    ],
    "not_counted": ["activations", "positional / spherical-harmonics encodings", "compositing", "sampling"],
    "points": "as processed: after occupancy skipping, density filtering and top-k routing",
}

_state = threading.local()


@dataclass
class FlopMeter:
    """Accumulates per-component points and FLOPs while active (a context manager)."""

    points: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    flops: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    def __enter__(self) -> "FlopMeter":
        self._previous = getattr(_state, "meter", None)
        _state.meter = self
        return self

    def __exit__(self, *exc) -> None:
        _state.meter = self._previous

    def add(self, component: str, num_points: int, flops_per_point: float) -> None:
        self.points[component] += int(num_points)
        self.flops[component] += float(num_points) * float(flops_per_point)

    @property
    def total_flops(self) -> float:
        return float(sum(self.flops.values()))

    def summary(self) -> dict:
        return {
            "total_flops": self.total_flops,
            "by_component": {k: {"points": self.points[k], "flops": self.flops[k]} for k in sorted(self.flops)},
        }


def record(component: str, num_points: int, flops_per_point: float) -> None:
    meter = getattr(_state, "meter", None)
    if meter is not None:
        meter.add(component, num_points, flops_per_point)


def mlp_flops(layer_sizes: list[int]) -> int:
    """FLOPs per point of an MLP with the given widths, e.g. [39, 128, 128, 3]."""
    return sum(2 * a * b for a, b in zip(layer_sizes[:-1], layer_sizes[1:]))


def trilinear_flops(channels: int) -> int:
    return 2 * 8 * channels


def bilinear_flops(channels: int) -> int:
    return 2 * 4 * channels


def linear_flops(channels: int) -> int:
    return 2 * 2 * channels


HASH_FLOPS_PER_LEVEL_OVERHEAD = 8 * 3 * 2
