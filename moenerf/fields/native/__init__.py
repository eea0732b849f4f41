"""Native (C) kernels for the CPU, each with a pure-PyTorch fallback: trilinear lookups of dense
grids (``trilinear.c``), and the renderer's ray sampling through an occupancy grid and per-ray
exclusive sums (``render.c``, :func:`sample_occupied`, :func:`segment_exclusive_sum`: the
PyTorch path's operations in the same order, so the same values), and the router's top-k order
(:func:`top_k_order`: the stable descending sort's indices).

A dense expert's two lookups per point -- the density grid (one channel, ``grid_sample``) and
the 12-channel feature grid (``embedding_bag`` forward, a sort and eight weighted bags
backward) -- are about a third of its training step on the CPU.  ``trilinear.c`` does each in
one pass over the points: forward a weighted sum of 8 vertex rows, backward the same 8 rows
incremented in place in a zeroed gradient.  The math is the PyTorch path's
(``grid_sample(align_corners=True, padding_mode="zeros")``); only the order of the float sums
differs (``tests/test_native.py`` compares the two).

The library is compiled on first use with the C compiler (``$CC``, else ``cc`` or ``gcc``;
about a second) into ``$MOENERF_NATIVE_DIR`` (default ``~/.cache/moenerf/native``), under a
name keyed by the sources, the flags, the compiler and the machine, and loaded with ctypes.
``make setup`` builds it; ``python -m moenerf.fields.native`` does too and says which path
runs.  Without a compiler, or with ``MOENERF_NATIVE=0``, :func:`available` is False and
callers keep the PyTorch path (one warning says why, when building failed).

Used only where it applies: CPU float32 tensors, coordinates that need no gradient.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from moenerf.guards import certify_finite

SOURCES = tuple(Path(__file__).with_name(n) for n in ("trilinear.c", "render.c"))
# no fused multiply-adds (clang contracts even in ISO C modes): the read record must repeat the
# PyTorch path's separately rounded double operations exactly
FLAGS = ("-O3", "-shared", "-fPIC", "-std=c99", "-ffp-contract=off")

_lib: ctypes.CDLL | None = None
_tried = False
_reason: str | None = None


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    return None


def library_path(cc: str) -> Path:
    """Where the library for this source, these flags, this compiler and machine is kept."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout.splitlines()[:1]
    key = hashlib.sha256()
    for part in (*(src.read_bytes() for src in SOURCES), " ".join(FLAGS).encode(), cc.encode(), "".join(version).encode(),
                 platform.machine().encode()):
        key.update(part)
        key.update(b"\0")
    root = Path(os.environ.get("MOENERF_NATIVE_DIR") or Path.home() / ".cache" / "moenerf" / "native")
    return root / f"libmoenerf_native-{key.hexdigest()[:16]}.so"


def _build(cc: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        done = subprocess.run([cc, *FLAGS, "-o", tmp, *map(str, SOURCES), "-lm"], capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            raise RuntimeError(f"{Path(cc).name} failed: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode}")
        os.replace(tmp, target)  # atomic: a concurrent process loads a whole file or builds its own
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load() -> ctypes.CDLL | None:
    """The library, built if needed; None (with :func:`reason` set) where it cannot be had."""
    global _lib, _tried, _reason
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("MOENERF_NATIVE", "1") == "0":
        _reason = "disabled by MOENERF_NATIVE=0"
        return None
    cc = _compiler()
    if cc is None:
        _reason = "no C compiler (set CC, or install gcc)"
        return None
    try:
        target = library_path(cc)
        if not target.is_file():
            _build(cc, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        _reason = f"building {', '.join(src.name for src in SOURCES)} failed: {exc}"
        warnings.warn(f"moenerf: native kernels unavailable ({_reason}); using the PyTorch path", stacklevel=2)
        return None
    ptrs = ctypes.POINTER(ctypes.c_void_p)
    args = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
            ctypes.c_int32, ptrs, ctypes.POINTER(ctypes.c_int64), ptrs]
    for fn in (lib.moenerf_trilinear_forward, lib.moenerf_trilinear_backward):
        fn.argtypes = args
        fn.restype = None
    lib.moenerf_mark_reads.argtypes = args[:5] + [ctypes.c_double, ctypes.c_void_p]
    lib.moenerf_mark_reads.restype = None
    vp, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.moenerf_sample_occupied.argtypes = [vp, vp, vp, vp, vp, i64, ctypes.c_float, vp, i64, vp, vp, vp, vp, vp, vp, vp]
    lib.moenerf_sample_occupied.restype = i64
    lib.moenerf_encoding_rows.argtypes = [i64, i64, i64, vp, ptrs, ptrs, vp]
    lib.moenerf_encoding_rows.restype = None
    lib.moenerf_top_k_order.argtypes = [vp, i64, i64, i64, vp]
    lib.moenerf_top_k_order.restype = None
    for fn in (lib.moenerf_segment_exclusive_sum, lib.moenerf_segment_exclusive_sum_backward):
        fn.argtypes = [vp, vp, i64, vp]
        fn.restype = None
    _lib = lib
    return _lib


def available() -> bool:
    return load() is not None


def reason() -> str | None:
    """Why the native path is not in use (None when it is)."""
    load()
    return _reason


def applies(xn: Tensor, *grids: Tensor) -> bool:
    """Whether :func:`trilinear` can serve this lookup: CPU float32, no gradient for ``xn``."""
    if xn.device.type != "cpu" or xn.dtype != torch.float32 or xn.requires_grad:
        return False
    if any(g.device.type != "cpu" or g.dtype != torch.float32 for g in grids):
        return False
    return available()


def _pointers(tensors: list[Tensor | None]):
    return (ctypes.c_void_p * len(tensors))(*[t.data_ptr() if t is not None else None for t in tensors])


def _run(fn, xn: Tensor, shape: tuple[int, int, int], ins: list[Tensor | None], channels: list[int],
         outs: list[Tensor | None]) -> None:
    nx, ny, nz = shape
    fn(ctypes.c_void_p(xn.data_ptr()), xn.shape[0], nx, ny, nz, len(channels), _pointers(ins),
       (ctypes.c_int64 * len(channels))(*channels), _pointers(outs))


class _Trilinear(torch.autograd.Function):
    """Lookups of grids [nx, ny, nz, C_g] (contiguous) at xn [P, 3]; gradients for the grids only."""

    @staticmethod
    def forward(ctx, xn: Tensor, *grids: Tensor):
        xn = xn.contiguous()
        shape = tuple(int(s) for s in grids[0].shape[:3])
        channels = [int(g.shape[3]) for g in grids]
        outs = [xn.new_empty(xn.shape[0], c) for c in channels]
        _run(_lib.moenerf_trilinear_forward, xn, shape, [g.detach().contiguous() for g in grids], channels, outs)
        ctx.save_for_backward(xn)
        ctx.shape, ctx.channels = shape, channels
        return tuple(outs)

    @staticmethod
    @once_differentiable
    def backward(ctx, *gouts: Tensor):
        (xn,) = ctx.saved_tensors
        wanted = [g.contiguous() if g is not None and ctx.needs_input_grad[1 + i] else None for i, g in enumerate(gouts)]
        grads = [xn.new_zeros(*ctx.shape, c) if g is not None else None for g, c in zip(wanted, ctx.channels)]
        _run(_lib.moenerf_trilinear_backward, xn, ctx.shape, wanted, ctx.channels, grads)
        for g, grad in zip(wanted, grads):
            if grad is not None:
                # every cell: from zero, at most 8 additions a point of g times a corner weight
                # (a point's weights on one cell sum to at most 1); finite when g's absolute sum
                # says so, and the training guard then skips its norm over the whole grid
                # (moenerf.guards.certify_finite)
                certify_finite(grad, float(torch.linalg.vector_norm(g, 1, dtype=torch.float64)), 8 * g.shape[0])
        return (None, *grads)


def trilinear(xn: Tensor, *grids: Tensor) -> tuple[Tensor, ...]:
    """For each grid [nx, ny, nz, C] (all of one spatial shape): its trilinear lookup [P, C] at
    xn [P, 3] in [-1, 1] (x indexes the first axis).  Differentiable in the grids.  Call only
    where :func:`applies`."""
    if any(tuple(g.shape[:3]) != tuple(grids[0].shape[:3]) for g in grids):
        raise ValueError("trilinear: the grids must share one spatial shape")
    if xn.shape[0] == 0:
        return tuple(xn.new_zeros(0, g.shape[3]) for g in grids)
    return _Trilinear.apply(xn, *grids)


def mark_reads(xn: Tensor, shape: tuple[int, int, int], tolerance: float, starts: Tensor) -> None:
    """The read record's marks (moenerf/moe/prune.py, ``DenseGridReads.mark``) in one C pass:
    ``starts`` is the contiguous bool [27, nx, ny, nz] of box starts by box shape.  Call only
    where :func:`applies` holds for ``xn``."""
    if starts.dtype != torch.bool or not starts.is_contiguous() or tuple(starts.shape) != (27, *shape):
        raise ValueError("mark_reads: starts must be a contiguous bool tensor [27, nx, ny, nz]")
    xn = xn.contiguous()
    nx, ny, nz = shape
    _lib.moenerf_mark_reads(ctypes.c_void_p(xn.data_ptr()), xn.shape[0], nx, ny, nz, float(tolerance),
                            ctypes.c_void_p(starts.data_ptr()))


def _ptr(t: Tensor | None) -> ctypes.c_void_p:
    return ctypes.c_void_p(t.data_ptr() if t is not None else None)


def sample_occupied(origins: Tensor, dirs: Tensor, t_start: Tensor, t_end: Tensor, counts: Tensor, step: float,
                    occupied: Tensor | None = None, box: Tensor | None = None) -> tuple[Tensor, ...]:
    """The packed samples of :func:`moenerf.render.sample_uniform` from the rays' spans (``t_start``
    with any jitter, ``t_end``, ``counts``), minus those an occupancy grid (``occupied``: bool
    [r, r, r] over ``box`` [2, 3]) leaves out, in one C pass: (positions, directions, ray_ids,
    t, deltas).  Call only where :func:`applies_to_rays`."""
    origins, dirs = origins.contiguous(), dirs.contiguous()
    t_start, t_end, counts = t_start.contiguous(), t_end.contiguous(), counts.contiguous()
    total = int(counts.sum())
    positions, out_dirs = origins.new_empty(total, 3), origins.new_empty(total, 3)
    ray_ids = counts.new_empty(total)
    t, deltas = origins.new_empty(total), origins.new_empty(total)
    if occupied is not None:
        occupied = occupied.contiguous()
        box = box.detach().to(torch.float32).contiguous()
    res = int(occupied.shape[0]) if occupied is not None else 0
    n = _lib.moenerf_sample_occupied(
        _ptr(origins), _ptr(dirs), _ptr(t_start), _ptr(t_end), _ptr(counts), origins.shape[0], float(step),
        _ptr(occupied), res, _ptr(box[0] if box is not None else None), _ptr(box[1] if box is not None else None),
        _ptr(positions), _ptr(out_dirs), _ptr(ray_ids), _ptr(t), _ptr(deltas))
    return positions[:n], out_dirs[:n], ray_ids[:n], t[:n], deltas[:n]


def applies_to_rays(origins: Tensor, dirs: Tensor, occupied: Tensor | None = None, box: Tensor | None = None) -> bool:
    """Whether :func:`sample_occupied` can serve these rays: CPU float32 rays, a CPU bool grid of
    three equal sides over a CPU box."""
    if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in (origins, dirs)):
        return False
    if occupied is not None:
        if occupied.device.type != "cpu" or occupied.dtype != torch.bool or occupied.dim() != 3:
            return False
        if len(set(occupied.shape)) != 1 or box is None or box.device.type != "cpu" or tuple(box.shape) != (2, 3):
            return False
    return available()


class _SegmentExclusiveSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor, ray_ids: Tensor) -> Tensor:
        values, ray_ids = values.contiguous(), ray_ids.contiguous()
        out = torch.empty_like(values)
        _lib.moenerf_segment_exclusive_sum(_ptr(values), _ptr(ray_ids), values.shape[0], _ptr(out))
        ctx.save_for_backward(ray_ids)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        (ray_ids,) = ctx.saved_tensors
        g = g.contiguous()
        out = torch.empty_like(g)
        _lib.moenerf_segment_exclusive_sum_backward(_ptr(g), _ptr(ray_ids), g.shape[0], _ptr(out))
        return out, None


def segment_exclusive_sum(values: Tensor, ray_ids: Tensor) -> Tensor:
    """:func:`moenerf.render.segmented_exclusive_sum` of float64 ``values`` [S] (``ray_ids`` [S]
    int64, sorted) in one C pass, differentiable in the values.  Call only where
    :func:`applies_to_sums`."""
    return _SegmentExclusiveSum.apply(values, ray_ids)


def applies_to_sums(values: Tensor, ray_ids: Tensor) -> bool:
    """CPU float64 values [S] and CPU int64 ray ids [S]."""
    if values.device.type != "cpu" or values.dtype != torch.float64 or values.dim() != 1:
        return False
    if ray_ids.device.type != "cpu" or ray_ids.dtype != torch.int64 or ray_ids.shape != values.shape:
        return False
    return available()


def encoding_rows(x: Tensor, sins: list[Tensor], coss: list[Tensor], out: Tensor) -> None:
    """Write ``out`` [P, D * (1 + 2L)] as [x, sines, cosines] in the layout of
    :func:`moenerf.fields.encoding.positional_encoding` from ``x`` and the L sines and cosines,
    each [P, D], in one pass (copies only).  Call only where :func:`applies_to_encoding`."""
    parts = [t.contiguous() for t in (x, *sins, *coss)]
    p, d, n = x.shape[0], x.shape[1], len(sins)
    _lib.moenerf_encoding_rows(p, d, n, _ptr(parts[0]), _pointers(parts[1 : 1 + n]), _pointers(parts[1 + n :]),
                               _ptr(out))


TOP_K_MAX_EXPERTS = 64


def top_k_order(probs: Tensor, k: int) -> Tensor:
    """The int64 [N, k] indices of each row's k largest values of ``probs`` [N, M], descending,
    ties in index order and NaN first: ``torch.sort(probs, descending=True, stable=True)``'s first
    k indices, in one C pass (each entry's place in its row counted by comparisons).  Call only where
    :func:`applies_to_top_k`."""
    probs = probs.detach().contiguous()
    n, m = probs.shape
    out = torch.empty(n, k, dtype=torch.int64)
    _lib.moenerf_top_k_order(_ptr(probs), n, m, k, _ptr(out))
    return out


def applies_to_top_k(probs: Tensor) -> bool:
    """CPU float32 [N, M] with M <= 64."""
    return (probs.device.type == "cpu" and probs.dtype == torch.float32 and probs.dim() == 2
            and probs.shape[1] <= TOP_K_MAX_EXPERTS and available())


def applies_to_encoding(x: Tensor, out: Tensor) -> bool:
    """CPU float32 ``x`` [P, D] and a contiguous CPU float32 ``out``."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or x.dim() != 2:
        return False
    if out.device.type != "cpu" or out.dtype != torch.float32 or not out.is_contiguous():
        return False
    return available()
