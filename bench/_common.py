"""Helpers the benchmarks share: the machine's matmul ceiling, peak memory, timing, tables.

Scripts in ``bench/`` import it as ``from _common import ...`` when run as
``python bench/<script>.py`` (their own folder is on ``sys.path``), or as
``bench._common`` from the repository root.
"""

from __future__ import annotations

import resource
import sys
import time
from typing import Any

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_ceiling_gflops(n: int = 2048, repeats: int = 5, dtype: torch.dtype = torch.float32,
                          device: str | torch.device = "cpu") -> float:
    """Best-of-``repeats`` achieved GFLOP/s of an [n, n] x [n, n] ``torch.mm`` (2 n^3 FLOPs) with
    the current thread count: the denominator that turns a FLOP/s figure into a utilisation."""
    if n < 1 or repeats < 1:
        raise ValueError(f"matmul_ceiling_gflops needs n >= 1 and repeats >= 1, got n={n}, repeats={repeats}")
    device = torch.device(device)
    g = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=g, dtype=dtype).to(device)
    b = torch.randn(n, n, generator=g, dtype=dtype).to(device)
    out = torch.empty(n, n, dtype=dtype, device=device)
    torch.mm(a, b, out=out)  # warm-up: first call pays for allocation and kernel selection
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / max(best, 1e-12) / 1e9


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (ru_maxrss: KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


class Timer:
    """``with Timer() as t: ...`` then ``t.seconds`` (wall clock, perf_counter; syncs CUDA if given)."""

    def __init__(self, device: str | torch.device | None = None) -> None:
        self.device = torch.device(device) if device is not None else None
        self.seconds = float("nan")

    def __enter__(self) -> "Timer":
        if self.device is not None:
            _sync(self.device)
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.device is not None:
            _sync(self.device)
        self.seconds = time.perf_counter() - self._t0


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if v != v:
            return "nan"
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:,.0f}"
    return str(v)


def format_table(rows: list[dict[str, Any]], title: str = "") -> str:
    """Rows of dicts as an aligned text table; columns in first-seen order, numbers right-aligned."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    cells = [[_cell(r.get(c)) for c in cols] for r in rows]
    numeric = [all(isinstance(r.get(c), (int, float)) or r.get(c) is None for r in rows) for c in cols]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]

    def line(vals: list[str]) -> str:
        return "  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(vals, widths, numeric)).rstrip()

    out = [title] if title else []
    if cols:
        out += [line(cols), "  ".join("-" * w for w in widths)]
        out += [line(row) for row in cells]
    return "\n".join(out)


def print_table(rows: list[dict[str, Any]], title: str = "") -> None:
    print(format_table(rows, title), flush=True)
