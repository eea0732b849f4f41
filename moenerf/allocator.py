"""The process's C allocator, set for training: large tensors reuse freed heap memory.

On the CPU torch allocates every tensor with the C library's ``malloc``.  glibc serves a
block of more than 32 MiB (less before its threshold adapts) with a fresh ``mmap`` and
unmaps it when it is freed, so each large tensor of a training step -- a batch's
activations, its gradients, the gathers of a grid -- is new memory whose pages fault in
one at a time, zeroed by the kernel, on every step.  On the 2-core machines this project is
measured on that cost is of the order of the arithmetic filling the tensor: with large
blocks kept on the heap the families' training throughput rose by 1.05-1.5x in side-by-side
runs (``bench/bench_families.py --allocator``; figures in docs/core.md).

:func:`keep_heap` tells glibc (``mallopt``) to serve every block from its heap and to keep
freed memory up to ``trim_bytes`` instead of returning it to the kernel, so the next step's
tensors land on pages already mapped.  The price is resident memory: the process keeps its
peak instead of shrinking between steps (the bench prints peak RSS both ways).

It is process-wide, so it is called where a process starts training: the ``moenerf`` CLI
and each pipeline stage (``pipelines.stages``), never on import.  ``MOENERF_MALLOC=system``
leaves the allocator as it is.  Elsewhere than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

DEFAULT_TRIM_BYTES = 2**31 - 1  # mallopt takes a C int: 2 GiB is its largest
ENV = "MOENERF_MALLOC"

_applied: str | None = None  # what keep_heap set in this process: "heap" or "unsupported"


def _libc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def keep_heap(trim_bytes: int = DEFAULT_TRIM_BYTES) -> str:
    """Serve large blocks from the heap and keep up to ``trim_bytes`` of freed memory.

    Returns what the process's allocator now is: ``"heap"`` (set now or earlier),
    ``"system"`` (``MOENERF_MALLOC=system``) or ``"unsupported"`` (not glibc)."""
    global _applied
    choice = os.environ.get(ENV, "heap").strip().lower()
    if choice not in ("heap", "system"):
        raise ValueError(f"{ENV} must be 'heap' or 'system', got {choice!r}")
    if choice == "system":
        return "system"
    if _applied is None:
        libc = _libc()
        trim = max(0, min(int(trim_bytes), DEFAULT_TRIM_BYTES))
        ok = libc is not None and libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, trim) == 1
        _applied = "heap" if ok else "unsupported"
    return _applied


def current() -> str:
    """What :func:`keep_heap` set in this process: ``heap``, ``unsupported`` or ``system`` (untouched)."""
    return _applied or "system"
