"""||w||_0 of a mixture after pruning the grid entries no routed point ever reads.

In a sparse mixture most of an expert's grid is never read: the gate sends that
region to another expert, or the density filter drops it.  ``prune_unread`` renders
the given rays through the mixture (the routed evaluation), records which vertices
of which grids were read, zeroes all the others and returns the counts.  The
mixture then renders *identically* on those rays (every value it reads is
untouched), while ||w||_0 drops.  This is our reading of the paper's small MoE
||w||_0 (reference/authors-code.md section 7: "reachable" parameters).

What is pruned, by encoding type (a registry: a new encoding adds one tracker), exactly:

* :class:`~moenerf.fields.encoding.DenseGrid` (dense experts' density and feature grids)
  and the dense gate's channels-last V_G (rows of its stencils, as below): a trilinear read touches the 8 vertices of the point's cell; we
  mark them with a small tolerance (a third vertex per axis when a point sits within
  1e-3 voxel of a cell face), which only ever keeps more;
* TensoRF's ``VMEncoding`` (factorized experts and gates): the plane and line rows of
  every stencil its ``corners`` computes; the appearance VM reads through the density
  VM's stencils, a per-family link (``FAMILY_SHARED_STENCILS``);
* ``HashEncoding`` (hash experts and gates): the table rows of every corner of every
  level, collisions included;
* MLP weights are read by every point and are never pruned;
* V_D (the density filter) is not pruned: the renderer's empty-space skip and the
  occupancy grid read it everywhere in the box, and zero is not "empty" for a raw density;
* any other module with parameters is left whole and listed under ``not_pruned``.

A second render of the same rays checks the claim (``verify``): if any output moved, every
pruned tensor is restored and the report says ``verified: False``.  The evaluator renders
only a few of its views again (``EvalConfig.check_views``, ``verified_views`` in the report):
a second render of every view would cost as much as the evaluation.

Renders agree only under the same occupancy grid: pass the one the evaluation uses, or
``occupancy_resolution`` to build it the evaluator's way from ``skip_density`` (V_D, which
pruning leaves intact, so a rebuilt grid is the same).  Pruning is in place: prune a
``copy.deepcopy`` of a mixture you still want to train or to picture expert by expert.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import torch
from torch import Tensor, nn

from moenerf.data.scene import Scene
from moenerf.fields import native
from moenerf.fields.encoding import DenseGrid
from moenerf.metrics.params import count_nonzero
from moenerf.occupancy import OccupancyGrid
from moenerf.render import RenderSettings, render_image

# Vertices within this many voxels of a point's cell are marked read as well (rounding slack).
READ_TOLERANCE = 1e-3
_MARK_CHUNK = 1 << 16


class DenseGridReads:
    """Which vertices of a DenseGrid were read by trilinear lookups (hooked on its forward).

    A lookup reads, along each axis, the vertices from ``a = floor(u - tol)`` to
    ``b = floor(u + tol) + 1`` that lie in the grid (b is a + 1, or a + 2 within ``tol`` of a
    cell face), i.e. a box of 1 to 3 vertices per axis.  :meth:`mark` records only each box's
    first vertex, in one of 27 grids by the box's shape (1, 2 or 3 vertices per axis): one
    write per point instead of 27.  :attr:`read` spreads the boxes out when it is read."""

    def __init__(self, grid: DenseGrid) -> None:
        self.grid = grid
        self._read = torch.zeros(grid.shape, dtype=torch.bool, device=grid.grid.device)
        self._starts: Tensor | None = None  # [27, *shape]: box starts by box shape, not yet spread
        self.seconds = 0.0  # time spent marking

    @property
    def read(self) -> Tensor:
        if self._starts is not None:
            nx, ny, nz = self.grid.shape
            for pattern in range(27):
                starts = self._starts[pattern]
                if not bool(starts.any()):
                    continue
                sx, sy, sz = pattern // 9, (pattern // 3) % 3, pattern % 3
                for ox in range(sx + 1):
                    for oy in range(sy + 1):
                        for oz in range(sz + 1):
                            self._read[ox:, oy:, oz:] |= starts[: nx - ox, : ny - oy, : nz - oz]
            self._starts = None
        return self._read

    @read.setter
    def read(self, value: Tensor) -> None:
        _ = self.read  # spread what is pending before it is replaced
        self._read = value

    def install(self) -> Callable[[], None]:
        handle = self.grid.register_forward_pre_hook(lambda mod, args: self.mark(args[0]))
        return handle.remove

    @torch.no_grad()
    def mark(self, xn: Tensor) -> None:
        """xn: [P, 3] in [-1, 1]: x indexes the grid's first spatial axis (DenseGrid's layout)."""
        t0 = time.perf_counter()
        xn = xn.detach().reshape(-1, 3)
        if self._starts is None:
            self._starts = torch.zeros((27, *self.grid.shape), dtype=torch.bool, device=self._read.device)
        if xn.shape[0] and native.applies(xn):  # the same double arithmetic in one C pass
            native.mark_reads(xn, self.grid.shape, READ_TOLERANCE, self._starts)
            self.seconds += time.perf_counter() - t0
            return
        xn = xn[torch.isfinite(xn).all(dim=-1)]
        if xn.shape[0]:
            shape = torch.tensor(self.grid.shape, device=xn.device)
            strides = torch.tensor([self.grid.shape[1] * self.grid.shape[2], self.grid.shape[2], 1], device=xn.device)
            flat = self._starts.view(-1)
            cells = self._read.numel()
            for s in range(0, xn.shape[0], _MARK_CHUNK):
                u = (xn[s : s + _MARK_CHUNK].double() + 1.0) * 0.5 * (shape - 1).double()  # align_corners=True
                lo = torch.floor(u - READ_TOLERANCE).long().clamp(min=0)
                hi = (torch.floor(u + READ_TOLERANCE).long() + 1).clamp(max=shape - 1)
                inside = (lo <= hi).all(dim=-1)
                lo, span = lo[inside], (hi - lo)[inside]  # span: 0, 1 or 2 more vertices per axis
                pattern = (span[:, 0] * 3 + span[:, 1]) * 3 + span[:, 2]
                flat[pattern * cells + (lo * strides).sum(dim=-1)] = True
        self.seconds += time.perf_counter() - t0

    def absorb(self, other: "DenseGridReads") -> None:
        self.read |= other.read

    @torch.no_grad()
    def prune(self) -> dict[str, int]:
        read = self.read
        self.grid.grid.data[:, ~read] = 0  # [1, nx, ny, nz, C]: the read mask covers the spatial axes
        return {"entries": int(read.numel()), "read_entries": int(read.sum()), "channels": self.grid.channels}


class _RowReads:
    """Rows of [R, C] tables read through an encoding's ``corners`` stencils (VM, hash): every
    stencil row counts as read, whatever its weight, so the gathered sums are bit-identical."""

    tables: tuple[str, ...] = ()

    def __init__(self, encoding: nn.Module) -> None:
        self.encoding = encoding
        self.read = {name: torch.zeros(getattr(encoding, name).shape[0], dtype=torch.bool) for name in self.tables}
        self.seconds = 0.0  # time spent marking

    def _rows(self, stencil) -> dict[str, Tensor]:  # pragma: no cover - per encoding
        raise NotImplementedError

    def install(self) -> Callable[[], None]:
        original = self.encoding.corners  # the bound method

        def corners(xn, *args, **kwargs):
            stencil = original(xn, *args, **kwargs)
            t0 = time.perf_counter()
            for name, rows in self._rows(stencil).items():
                self.read[name][rows.reshape(-1).cpu()] = True
            self.seconds += time.perf_counter() - t0
            return stencil

        self.encoding.corners = corners  # an instance attribute shadows the method
        return lambda: delattr(self.encoding, "corners")

    def absorb(self, other: "_RowReads") -> None:
        for name in self.tables:
            self.read[name] |= other.read[name]

    @torch.no_grad()
    def prune(self) -> dict[str, int]:
        out = {"entries": 0, "read_entries": 0}
        for name in self.tables:
            table = getattr(self.encoding, name)
            table.data[~self.read[name].to(table.device)] = 0
            out["entries"] += int(self.read[name].numel())
            out["read_entries"] += int(self.read[name].sum())
        out["channels"] = int(getattr(self.encoding, self.tables[0]).shape[1])
        return out


class VMReads(_RowReads):
    tables = ("planes", "lines")

    def _rows(self, c) -> dict[str, Tensor]:
        return {"planes": c.plane_idx, "lines": c.line_idx}


class DenseTableReads(_RowReads):
    tables = ("table",)

    def _rows(self, stencil) -> dict[str, Tensor]:
        return {"table": stencil[0]}


class HashReads(_RowReads):
    tables = ("table",)

    def _rows(self, stencil) -> dict[str, Tensor]:
        return {"table": stencil[0]}


def _trackers() -> dict[type, Callable[[nn.Module], Any]]:
    """Encoding type -> read tracker."""
    from moenerf.fields.hash_grid import HashEncoding
    from moenerf.fields.tensorf import VMEncoding
    from moenerf.moe.gate import DenseTable

    return {DenseGrid: DenseGridReads, DenseTable: DenseTableReads, VMEncoding: VMReads, HashEncoding: HashReads}


# Family -> (reader, source): the reader's tables are indexed by the source's stencils, so it
# has read exactly what the source read (TensoRF's appearance VM shares the density VM's corners).
FAMILY_SHARED_STENCILS: dict[str, tuple[tuple[str, str], ...]] = {"tensorf": (("app_vm", "density_vm"),)}
_MLP_TYPES = (nn.Linear, nn.LayerNorm)


def _rays_of(rays, splits: tuple[str, ...]) -> tuple[Tensor, Tensor]:
    if isinstance(rays, Scene):
        os_, ds_ = [], []
        for name in splits:
            o, d = rays.split(name).rays()
            os_.append(o.reshape(-1, 3))
            ds_.append(d.reshape(-1, 3))
        return torch.cat(os_), torch.cat(ds_)
    if isinstance(rays, (tuple, list)) and len(rays) == 2:
        return rays[0].reshape(-1, 3), rays[1].reshape(-1, 3)
    raise TypeError(f"prune_unread needs a Scene or (origins, dirs), got {type(rays).__name__}")


def _build_trackers(moe) -> tuple[dict[str, Any], dict[str, str]]:
    """(module name -> read tracker, module name -> type of the modules kept whole)."""
    skip = set()
    if getattr(moe, "density_filter", None) is not None:
        skip = {id(m) for m in moe.density_filter.modules()}
    factories = _trackers()
    trackers: dict[str, Any] = {}
    not_pruned: dict[str, str] = {}
    for name, module in moe.named_modules():
        if id(module) in skip or module is moe:
            continue
        factory = next((f for t, f in factories.items() if isinstance(module, t)), None)
        if factory is not None:
            trackers[name] = factory(module)
        elif not isinstance(module, _MLP_TYPES) and any(True for _ in module.parameters(recurse=False)):
            not_pruned[name] = type(module).__name__
    # parameters nested inside a tracked encoding are its own tables
    not_pruned = {n: t for n, t in not_pruned.items() if not any(n.startswith(tn + ".") for tn in trackers)}
    return trackers, not_pruned


class ReadRecorder:
    """Records which grid entries a mixture reads while active (a context manager around its
    renders): the evaluator's own renders of the views it measures, so that pruning needs no
    render of its own to find what was read.  ``seconds``: the time the marking took (what the
    evaluator leaves out of its render timings)."""

    def __init__(self, moe) -> None:
        self.trackers, self.not_pruned = _build_trackers(moe)
        self._removers: list[Callable[[], None]] = []
        self.used = False

    @property
    def seconds(self) -> float:
        return float(sum(t.seconds for t in self.trackers.values()))

    def __enter__(self) -> "ReadRecorder":
        self._removers = [t.install() for t in self.trackers.values()]
        self.used = True
        return self

    def __exit__(self, *exc) -> None:
        for remove in self._removers:
            remove()
        self._removers = []

    def moved_to(self, moe) -> "ReadRecorder":
        """The same reads on another mixture with the same module names (a ``copy.deepcopy``)."""
        other = ReadRecorder(moe)
        if set(other.trackers) != set(self.trackers):
            raise ValueError("moved_to: the mixture's grids differ from the recorded one's")
        for name, tracker in self.trackers.items():
            target = other.trackers[name]
            if isinstance(tracker, DenseGridReads):
                target.read = tracker.read.clone()
            else:
                target.read = {k: v.clone() for k, v in tracker.read.items()}
        other.used = self.used
        return other


_OUTPUT_KEYS = ("rgb", "opacity", "depth")


@torch.no_grad()
def prune_recorded(
    moe,
    recorder: ReadRecorder,
    reference: list[dict[str, Tensor]],
    render_again: Callable[[], list[dict[str, Tensor]]] | None,
    num_rays: int,
) -> dict[str, Any]:
    """Zero every grid entry of ``moe`` that ``recorder`` (recorded on ``moe``: see
    :meth:`ReadRecorder.moved_to`) did not see read while ``reference`` was rendered, and
    return the report of :func:`prune_unread`.  ``render_again()`` renders the same rays the
    same way (a list of render_image outputs, as ``reference``, which may be a few of the
    recorded renders: a spot check): if any output moved, every pruned tensor is restored and
    ``verified`` is False; None skips the check (``verified``: None)."""
    trackers, not_pruned = recorder.trackers, recorder.not_pruned
    for i, expert in enumerate(getattr(moe, "experts", [])):
        for reader, source in FAMILY_SHARED_STENCILS.get(expert.family, ()):
            r, src = trackers.get(f"experts.{i}.{reader}"), trackers.get(f"experts.{i}.{source}")
            if r is not None and src is not None:
                r.absorb(src)

    before = count_nonzero(moe)
    backup = {name: [p.detach().clone() for p in t_mod.parameters()] for name, t_mod in _tracked_modules(trackers).items()}
    grids = {name: tracker.prune() for name, tracker in trackers.items()}
    verified = None
    if render_again is not None:
        was_training = moe.training
        moe.eval()
        try:
            again = render_again()
        finally:
            moe.train(was_training)
        verified = len(again) == len(reference) and all(
            torch.equal(ref[k], new[k]) for ref, new in zip(reference, again) for k in _OUTPUT_KEYS)
        if not verified:
            for name, module in _tracked_modules(trackers).items():
                for p, saved in zip(module.parameters(), backup[name]):
                    p.data.copy_(saved)
    after = count_nonzero(moe)
    return {
        "rays": int(num_rays),
        "nonzero_before": before["nonzero"],
        "nonzero_after": after["nonzero"],
        "total": after["total"],
        "grids": grids,
        "not_pruned": not_pruned,
        "verified": verified,
        "verified_views": len(reference) if render_again is not None else 0,  # renders compared (all rays: 1)
        "convention": (
            "grid entries (dense vertices, VM plane/line rows, hash-table rows) not read by any routed point "
            "of these rays are zeroed; MLPs and the density filter V_D are kept whole; modules listed in "
            "not_pruned are kept whole"
        ),
    }


@torch.no_grad()
def prune_unread(
    moe,
    rays: Scene | tuple[Tensor, Tensor],
    settings: RenderSettings,
    occupancy: OccupancyGrid | None = None,
    occupancy_resolution: int = 0,
    splits: tuple[str, ...] = ("test",),
    chunk: int = 8192,
    verify: bool = True,
) -> dict[str, Any]:
    """Render ``rays`` (a Scene's ``splits``, or (origins, dirs)) through ``moe``, zero every grid
    entry not read, and return {"rays", "nonzero_before", "nonzero_after", "total", "grids",
    "not_pruned", "verified", "convention"}.  With ``verify`` the rays are rendered again: if
    anything changed (a read no tracker saw), every pruned tensor is restored and ``verified``
    is False.  See the module docstring for what is pruned."""
    origins, dirs = _rays_of(rays, splits)
    device = moe.aabb.device
    origins, dirs = origins.to(device), dirs.to(device)
    was_training = moe.training
    moe.eval()
    if occupancy is None and occupancy_resolution > 0:
        occupancy = OccupancyGrid(moe.aabb, occupancy_resolution)
        occupancy.update(moe.skip_density, settings.step_size, settings.skip_threshold)

    def render() -> list[dict[str, Tensor]]:
        return [render_image(moe, origins, dirs, settings, occupancy, chunk)]

    recorder = ReadRecorder(moe)
    try:
        with recorder:
            reference = render()
    finally:
        moe.train(was_training)
    return prune_recorded(moe, recorder, reference, render if verify else None, origins.shape[0])


def _tracked_modules(trackers: dict[str, Any]) -> dict[str, nn.Module]:
    return {name: (t.grid if isinstance(t, DenseGridReads) else t.encoding) for name, t in trackers.items()}
