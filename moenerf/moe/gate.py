"""Sec. 3.3: the trainable gate G(x) = softmax(MLP(interpolate(x, V_G))) (Eq. 5-7),
and the two alternatives of the ablation (Sec. 4.7, Table 2): a linear gate and a
Switch-NeRF-style MLP gate.

Every gate maps normalised positions xn in [-1, 1]^3 over the mixture's box (and,
optionally, unit view directions: the authors' code feeds them, the paper does not)
to M logits; :meth:`Gate.forward` turns them into probabilities with a softmax taken
in the logits' dtype but never below float32, so half-precision logits cannot
overflow it and a float64 mixture keeps float64 probabilities (a float32 softmax
would leave ~1e-7 relative error in every output of a float64 render).

Spec keys (``MoEConfig.gate``), all optional:

``kind``      "grid" (paper) | "linear" | "switch"
``grid``      for kind "grid": "dense" | "factorized" | "hash" (the experts' family)
``resolution`` voxels per axis of V_G (int or [nx, ny, nz]).  Unset, a mixture sizes it from
              its lowest expert: ``GATE_RESOLUTION_RATIO`` (0.8) of that expert's voxels per axis,
              which is the paper's 128^3 for its 160^3..350^3 experts and keeps the gate smaller
              than any expert at CPU scale (a fixed 128^3 gate would dwarf 48^3..76^3 experts).
              A gate built on its own defaults to 64 (dense) / 128 (factorized)
``channels``  C, features per point (12, as DVGO's feature grid)
``hidden``, ``layers``  the MLP: ``layers`` hidden layers of width ``hidden``.  Default: one
              hidden layer (the authors' code; the paper says 2 x 64: ``layers=2 hidden=64``)
              whose width a mixture chooses so that the gate costs at most ``max_cost_ratio``
              of its cheapest expert per point (:func:`auto_gate_hidden`; a gate built on its
              own: 64).  Switch gate: width 256 (Switch-NeRF's code)
``max_cost_ratio`` 0.15: the gate's FLOPs per point over the cheapest expert's, for the automatic
              width.  The authors' gate (39 -> 64 -> M in front of 128-wide DVGO decoders) is
              about 0.13 of an expert; a 2 x 64 gate in front of our 64-wide decoders was 0.75
``use_dirs``  append the DVGO view encoding of d (27 dims) to the MLP input
``init``      "random": V_G ~ N(0, init_std), MLP biases 0 (see ``_zero_biases``) | "expert": the
              lowest expert's feature grid, resampled (authors; dense experts, matching channels)
``init_std``  0.1
``pe_freqs``  positional-encoding frequencies of xyz for the linear (4) and switch (12) gates
``lr_grid``, ``lr_mlp``  0.1 and 1e-3 (authors' finetune)
``temperature`` 1.0: the softmax is taken of logits / temperature (> 1 flattens the routing)
``noise``     0.0: std of Gaussian noise added to the logits while training (noisy top-k gating,
              Shazeer et al.); never at evaluation
``straight_through`` "top1" (default) | True | False: the top-k weights the experts see are the
              renormalised ones (1 for k = 1) in the forward pass, with the gradient of the raw
              probabilities (a straight-through estimator), so a Top-1 expert's colour and
              density are not scaled by p < 1 and the gate still learns from the photometric
              loss.  "top1": for k = 1 only (measured: +1.07 dB for Top-1 over the raw p of
              Eq. 9, docs/moe.md); False: the paper's raw probabilities for every k
``hash_levels`` (6, the paper's L), ``hash_log2_size`` (17), ``hash_features`` (2),
``hash_base_resolution`` (16), ``hash_max_resolution`` (None: the largest of ``resolution``)
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moenerf import cost
from moenerf.fields import native
from moenerf.fields.encoding import MLP, DenseGrid, positional_encoding, positional_encoding_dim, trilinear_corners, weighted_row_gather

GATE_KINDS = ("grid", "linear", "switch")
GRID_KINDS = ("dense", "factorized", "hash")
VIEW_FREQS = 4  # DVGO's view encoding: 3 + 3*2*4 = 27 dims

GATE_DEFAULTS: dict[str, Any] = {
    "kind": "grid",
    "grid": "dense",
    "resolution": None,  # per grid kind, below
    "channels": 12,
    "hidden": None,  # grid gate: sized by the mixture (auto_gate_hidden); switch: 256
    "layers": None,  # grid gate: 1 (the authors'); the paper's is 2
    "max_cost_ratio": 0.15,
    "use_dirs": False,
    "init": "random",
    "init_std": 0.1,
    "pe_freqs": None,
    "lr_grid": 0.1,
    "lr_mlp": 1e-3,
    "temperature": 1.0,
    "noise": 0.0,
    "straight_through": "top1",
    "hash_levels": 6,
    "hash_log2_size": 17,
    "hash_features": 2,
    "hash_base_resolution": 16,
    "hash_max_resolution": None,  # the gate's resolution (auto: 0.8 x the lowest expert's)
}
_RESOLUTION_DEFAULTS = {"dense": 64, "factorized": 128, "hash": 128}
GATE_RESOLUTION_RATIO = 0.8  # the paper's gate / lowest expert: 128 / 160 per axis


def auto_gate_resolution(lowest_voxel_grid: list[int]) -> list[int]:
    """V_G's voxels per axis for a mixture whose lowest expert has ``lowest_voxel_grid``."""
    return [max(2, int(round(GATE_RESOLUTION_RATIO * int(n)))) for n in lowest_voxel_grid]


STANDALONE_HIDDEN = 64  # a grid gate's width when no mixture sized it
_WIDTH_QUANTUM = 8


def auto_gate_hidden(spec: dict[str, Any], num_experts: int, cheapest_expert_flops: float) -> int:
    """The widest hidden layer (a multiple of 8, between 8 and 64) for which a grid gate of this
    spec costs at most ``spec["max_cost_ratio"]`` x ``cheapest_expert_flops`` per point; 8 when
    even that does not fit (tiny experts)."""
    full = gate_spec({**spec, "hidden": None})
    _, channels, lookup = _build_grid_encoding({**full, "init_std": 0.0})  # a throwaway V_G: its exact cost
    inputs = channels + (positional_encoding_dim(3, VIEW_FREQS) if full["use_dirs"] else 0)
    budget = float(full["max_cost_ratio"]) * float(cheapest_expert_flops)
    best = _WIDTH_QUANTUM
    for width in range(_WIDTH_QUANTUM, STANDALONE_HIDDEN + 1, _WIDTH_QUANTUM):
        widths = [inputs] + [width] * int(full["layers"]) + [int(num_experts)]
        if lookup + cost.mlp_flops(widths) <= budget:
            best = width
    return best


def gate_spec(spec: dict[str, Any] | None) -> dict[str, Any]:
    """The full gate spec: defaults filled in, unknown keys and bad values rejected."""
    spec = {k: v for k, v in dict(spec or {}).items() if v is not None}  # null: the default
    unknown = sorted(set(spec) - set(GATE_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown gate option(s) {', '.join(unknown)}; known: {', '.join(sorted(GATE_DEFAULTS))}")
    out = {**GATE_DEFAULTS, **spec}
    if out["kind"] not in GATE_KINDS:
        raise ValueError(f"unknown gate kind {out['kind']!r}; expected one of {', '.join(GATE_KINDS)}")
    if out["grid"] not in GRID_KINDS:
        raise ValueError(f"unknown gate grid {out['grid']!r}; expected one of {', '.join(GRID_KINDS)}")
    if out["init"] not in ("random", "expert"):
        raise ValueError(f"unknown gate init {out['init']!r}; expected 'random' or 'expert'")
    if out["resolution"] is None:
        out["resolution"] = _RESOLUTION_DEFAULTS[out["grid"]]
    if out["hidden"] is None and out["kind"] != "grid":
        out["hidden"] = 256 if out["kind"] == "switch" else STANDALONE_HIDDEN
    if out["layers"] is None:
        out["layers"] = 1
    if not float(out["max_cost_ratio"]) > 0:
        raise ValueError(f"gate max_cost_ratio must be > 0, got {out['max_cost_ratio']}")
    out["max_cost_ratio"] = float(out["max_cost_ratio"])
    if not float(out["temperature"]) > 0:
        raise ValueError(f"gate temperature must be > 0, got {out['temperature']}")
    if not float(out["noise"]) >= 0:
        raise ValueError(f"gate noise must be >= 0, got {out['noise']}")
    out["temperature"], out["noise"] = float(out["temperature"]), float(out["noise"])
    if out["straight_through"] not in (True, False, "top1"):
        raise ValueError(f"gate straight_through must be true, false or 'top1', got {out['straight_through']!r}")
    if out["pe_freqs"] is None:
        out["pe_freqs"] = 12 if out["kind"] == "switch" else 4
    for key in ("channels", "hidden", "layers"):
        if out[key] is not None and int(out[key]) < 1:
            raise ValueError(f"gate {key} must be >= 1, got {out[key]}")
    res = out["resolution"]
    res = [int(res)] * 3 if isinstance(res, (int, float)) else [int(r) for r in res]
    if len(res) != 3 or min(res) < 2:
        raise ValueError(f"gate resolution must be an int >= 2 or three of them, got {out['resolution']}")
    out["resolution"] = res
    return out


def _probabilities(logits: Tensor) -> Tensor:
    """The softmax over the M experts of [P, M] logits, taken over dim 0 of the [M, P] view and
    returned as its [P, M] view: the CPU kernel over a last dimension of 3-5 entries runs one
    short row at a time, 5-6x slower forward (30k x 3: 2.0 ms against 0.36) and 3-6x forward and
    backward; the other layout vectorises along P.  The same sums and exps per point (rounding
    may differ in the last bit: tests/test_moe_gate.py)."""
    logits = logits.to(torch.promote_types(logits.dtype, torch.float32))
    return torch.softmax(logits.t(), dim=0).t()


class Gate(nn.Module):
    """Common part of the gates: optional view input, cost record, probabilities."""

    cost_name = "gate"

    def __init__(self, num_experts: int, use_dirs: bool, temperature: float = 1.0, noise: float = 0.0) -> None:
        super().__init__()
        if num_experts < 1:
            raise ValueError(f"a gate needs at least one expert, got {num_experts}")
        self.num_experts = int(num_experts)
        self.use_dirs = bool(use_dirs)
        self.temperature, self.noise = float(temperature), float(noise)

    def _dir_features(self, d: Tensor | None, like: Tensor) -> list[Tensor]:
        if not self.use_dirs:
            return []
        if d is None:
            raise ValueError("this gate reads view directions (use_dirs=True) but none were given")
        return [positional_encoding(d.to(like.dtype), VIEW_FREQS)]

    def _dir_dim(self) -> int:
        return positional_encoding_dim(3, VIEW_FREQS) if self.use_dirs else 0

    def logits(self, xn: Tensor, d: Tensor | None = None) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, xn: Tensor, d: Tensor | None = None) -> Tensor:
        """xn: [N, 3] in [-1, 1], d: [N, 3] -> probabilities [N, M] (float32 or float64)."""
        cost.record(self.cost_name, xn.shape[0], self.flops_per_point())
        if xn.shape[0] == 0:
            return xn.new_zeros(0, self.num_experts, dtype=torch.promote_types(xn.dtype, torch.float32))
        logits = self.logits(xn, d)
        if self.temperature != 1.0:
            logits = logits / self.temperature
        if self.noise > 0 and self.training and torch.is_grad_enabled():
            logits = logits + self.noise * torch.randn_like(logits)
        return _probabilities(logits)

    def flops_per_point(self) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def param_groups(self, lr_grid: float, lr_mlp: float) -> list[dict[str, Any]]:
        return [{"name": "gate/mlp", "params": list(self.parameters()), "lr": lr_mlp}]

    def describe(self) -> dict[str, Any]:
        return {"kind": type(self).__name__}


def _zero_biases(mlp: nn.Sequential) -> None:
    """All biases 0: the logits are then a positively homogeneous function of the features, so
    routing at initialisation follows the random V_G point by point.  With PyTorch's default
    biases (the authors zero only the last) their point-independent part dominates a small
    random V_G and every point starts routed to the same one or two experts (measured)."""
    with torch.no_grad():
        for layer in mlp:
            if isinstance(layer, nn.Linear) and layer.bias is not None:
                layer.bias.zero_()


class GridGate(Gate):
    """V_G (dense, factorized or hash, the experts' family) + a shallow ReLU MLP (the paper's gate)."""

    def __init__(self, num_experts: int, spec: dict[str, Any]) -> None:
        super().__init__(num_experts, spec["use_dirs"], spec["temperature"], spec["noise"])
        self.grid_kind = spec["grid"]
        self.resolution_ = list(spec["resolution"])
        self.encoding, channels, self._grid_flops = _build_grid_encoding(spec)
        hidden = int(spec["hidden"]) if spec["hidden"] is not None else STANDALONE_HIDDEN
        widths = [channels + self._dir_dim()] + [hidden] * int(spec["layers"]) + [self.num_experts]
        self.mlp = MLP(widths)
        _zero_biases(self.mlp)

    def logits(self, xn: Tensor, d: Tensor | None = None) -> Tensor:
        feat = self.encoding(xn)
        return self.mlp(torch.cat([feat] + self._dir_features(d, feat), dim=-1))

    def flops_per_point(self) -> float:
        return float(self._grid_flops + cost.mlp_flops(self.mlp.widths))

    def param_groups(self, lr_grid: float, lr_mlp: float) -> list[dict[str, Any]]:
        return [
            {"name": "gate/grid", "params": list(self.encoding.parameters()), "lr": lr_grid},
            {"name": "gate/mlp", "params": list(self.mlp.parameters()), "lr": lr_mlp},
        ]

    def describe(self) -> dict[str, Any]:
        return {"kind": "grid", "grid": self.grid_kind, "resolution": self.resolution_, "mlp": self.mlp.widths}

    @torch.no_grad()
    def init_from_grid(self, grid: DenseGrid) -> None:
        """Warm-start V_G from a feature grid over the same box (the authors' trick), resampled."""
        if not isinstance(self.encoding, DenseTable):
            raise ValueError(f"gate init 'expert' needs a dense gate grid, this gate's is {self.grid_kind!r}")
        if grid.channels != self.encoding.channels:
            raise ValueError(
                f"gate init 'expert': the expert's feature grid has {grid.channels} channels, the gate {self.encoding.channels}"
            )
        src = grid.channels_first().detach().to(self.encoding.table.dtype)
        self.encoding.load_grid(F.interpolate(src, size=self.encoding.shape, mode="trilinear", align_corners=True))


class DenseTable(nn.Module):
    """A dense C-channel vertex grid over [-1, 1]^3 (the dense gate's V_G), stored channels-last.

    The same trilinear interpolation as :class:`~moenerf.fields.encoding.DenseGrid` (values on
    vertices, aligned corners; vertex (i, j, k) is row (i * ny + j) * nz + k of ``table``), read
    with one fused gather-and-weigh (:func:`~moenerf.fields.encoding.weighted_row_gather`).  On
    the CPU, with 12 channels, that is ~4x faster forward + backward than ``grid_sample`` on a
    channels-first grid (bench figures in the report).  Points outside the box read zeros.
    """

    def __init__(self, channels: int, shape: list[int] | tuple[int, int, int], init_std: float = 0.0) -> None:
        super().__init__()
        self.channels = int(channels)
        self.shape = tuple(int(n) for n in shape)
        if len(self.shape) != 3 or min(self.shape) < 2:
            raise ValueError(f"a dense gate grid needs three sizes >= 2, got {list(shape)}")
        table = torch.zeros(self.shape[0] * self.shape[1] * self.shape[2], self.channels)
        if init_std > 0:
            table.normal_(0.0, init_std)
        self.table = nn.Parameter(table)

    def corners(self, xn: Tensor) -> tuple[Tensor, Tensor]:
        """Rows [P, 8] of the 8 vertices of each point's cell and their trilinear weights [P, 8]:
        :func:`~moenerf.fields.encoding.trilinear_corners` on the point clamped into the box, with
        zero weights for a point outside it (a gate reads nothing there, not a blend with zero)."""
        xn = xn.to(self.table.dtype)
        inside = (xn.abs() <= 1.0).all(dim=-1).to(xn.dtype)
        idx, w = trilinear_corners(xn.clamp(-1.0, 1.0), self.shape)
        return idx, w * inside[:, None]

    def forward(self, xn: Tensor) -> Tensor:
        """xn: [P, 3] in [-1, 1] -> [P, C].  One native pass (moenerf/fields/native) where it
        applies; a read record that wrapped :meth:`corners` still gets the stencils, and the
        values come from the same pass as without it (a pruned render must equal the recorded)."""
        xn = xn.to(self.table.dtype)
        if native.applies(xn, self.table):
            if "corners" in self.__dict__:  # an instance attribute: a read record's wrapper
                self.corners(xn)
            inside = (xn.abs() <= 1.0).all(dim=-1).to(xn.dtype)
            out = native.trilinear(xn.clamp(-1.0, 1.0), self.table.view(*self.shape, self.channels))[0]
            return out * inside[:, None]
        idx, w = self.corners(xn)
        return weighted_row_gather(idx, w, self.table)[0]

    def as_grid(self) -> Tensor:
        """The values as a DenseGrid-layout tensor [1, C, nx, ny, nz] (a copy)."""
        return self.table.detach().t().reshape(1, self.channels, *self.shape).clone()

    @torch.no_grad()
    def load_grid(self, grid: Tensor) -> None:
        """Set from a [1, C, nx, ny, nz] tensor of this shape."""
        self.table.copy_(grid.reshape(self.channels, -1).t().to(self.table.dtype))


def _build_grid_encoding(spec: dict[str, Any]) -> tuple[nn.Module, int, float]:
    """(module mapping xn [N,3] -> [N,C], C, FLOPs per point of the lookup)."""
    kind, res, channels = spec["grid"], spec["resolution"], int(spec["channels"])
    if kind == "dense":
        return DenseTable(channels, res, init_std=float(spec["init_std"])), channels, float(cost.trilinear_flops(channels))
    if kind == "factorized":
        from moenerf.fields.tensorf import VMEncoding

        enc = VMEncoding(res, channels)
        _small_random_(enc, float(spec["init_std"]))
        return enc, _out_dim(enc, channels), _encoding_flops(enc, channels)
    from moenerf.fields.hash_grid import HashEncoding

    finest = spec["hash_max_resolution"] or max(spec["resolution"])
    enc = HashEncoding(
        levels=int(spec["hash_levels"]),
        features_per_level=int(spec["hash_features"]),
        log2_table_size=int(spec["hash_log2_size"]),
        base_resolution=min(int(spec["hash_base_resolution"]), int(finest)),
        finest_resolution=int(finest),
    )
    _small_random_(enc, float(spec["init_std"]))
    dim = int(spec["hash_levels"]) * int(spec["hash_features"])
    return enc, _out_dim(enc, dim), _encoding_flops(enc, dim)


def _out_dim(enc: nn.Module, fallback: int) -> int:
    for attr in ("out_dim", "output_dim", "channels"):
        if hasattr(enc, attr):
            return int(getattr(enc, attr))
    return fallback


def _encoding_flops(enc: nn.Module, channels: int) -> float:
    fn = getattr(enc, "flops_per_point", None)
    if callable(fn):
        return float(fn())
    return float(cost.trilinear_flops(channels))


@torch.no_grad()
def _small_random_(module: nn.Module, std: float) -> None:
    if std > 0:
        for p in module.parameters():
            p.normal_(0.0, std)


class LinearGate(Gate):
    """logits = W [gamma(xn) (, gamma(d))] + b: the "linear gating" of Table 2."""

    def __init__(self, num_experts: int, spec: dict[str, Any]) -> None:
        super().__init__(num_experts, spec["use_dirs"], spec["temperature"], spec["noise"])
        self.pe_freqs = int(spec["pe_freqs"])
        self.linear = nn.Linear(positional_encoding_dim(3, self.pe_freqs) + self._dir_dim(), self.num_experts)
        with torch.no_grad():
            self.linear.bias.zero_()

    def logits(self, xn: Tensor, d: Tensor | None = None) -> Tensor:
        h = positional_encoding(xn.to(self.linear.weight.dtype), self.pe_freqs)
        return self.linear(torch.cat([h] + self._dir_features(d, h), dim=-1))

    def flops_per_point(self) -> float:
        return float(cost.mlp_flops([self.linear.in_features, self.num_experts]))

    def describe(self) -> dict[str, Any]:
        return {"kind": "linear", "pe_freqs": self.pe_freqs}


class SwitchGate(Gate):
    """Switch-NeRF's gate as its code has it: gamma(xn) -> Linear(W) -> [Linear(W), ReLU,
    Linear(W)] -> LayerNorm -> Linear(M, no bias).  Width ``hidden`` (256 by default)."""

    def __init__(self, num_experts: int, spec: dict[str, Any]) -> None:
        super().__init__(num_experts, spec["use_dirs"], spec["temperature"], spec["noise"])
        self.pe_freqs, width = int(spec["pe_freqs"]), int(spec["hidden"])
        in_dim = positional_encoding_dim(3, self.pe_freqs) + self._dir_dim()
        self.net = nn.Sequential(
            nn.Linear(in_dim, width), nn.Linear(width, width), nn.ReLU(inplace=True), nn.Linear(width, width), nn.LayerNorm(width)
        )
        self.head = nn.Linear(width, self.num_experts, bias=False)
        self._widths = [in_dim, width, width, width]

    def logits(self, xn: Tensor, d: Tensor | None = None) -> Tensor:
        h = positional_encoding(xn.to(self.head.weight.dtype), self.pe_freqs)
        return self.head(self.net(torch.cat([h] + self._dir_features(d, h), dim=-1)))

    def flops_per_point(self) -> float:
        return float(cost.mlp_flops(self._widths) + cost.mlp_flops([self._widths[-1], self.num_experts]))

    def describe(self) -> dict[str, Any]:
        return {"kind": "switch", "pe_freqs": self.pe_freqs, "widths": self._widths + [self.num_experts]}


def build_gate(spec: dict[str, Any] | None, num_experts: int) -> Gate:
    """A gate from a (possibly partial) spec; see the module docstring for the keys."""
    full = gate_spec(spec)
    cls = {"grid": GridGate, "linear": LinearGate, "switch": SwitchGate}[full["kind"]]
    return cls(num_experts, full)
