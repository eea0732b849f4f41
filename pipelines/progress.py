"""Progress of a running pipeline: "stage i/N, its name, step/total, ETA, loss, PSNR".

On a terminal one live line (rewritten in place); otherwise (a log file, CI, a container) a plain
line at most every ``every_s`` seconds with the same fields.  The trainer already reports each
``log_every`` step through its ``on_log(step, record)`` callback (``moenerf.train.train_field``);
:func:`tee` hangs this reporter on that callback, so nothing in the trainer changes.

A process-wide "current stage" (set by :func:`stage`) because ``run_stage`` is also called by the
service's workers, where nothing is reported: without a current stage :func:`tee` is a no-op.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from typing import Any, Callable, Iterator, TextIO

EVERY_ENV = "MOENERF_PROGRESS_EVERY"  # seconds between plain lines (not a terminal); default 30
DEFAULT_EVERY_S = 30.0


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


def stage_total_steps(config: dict[str, Any]) -> int | None:
    """The step a training stage ends at (the baseline continues its expert's steps)."""
    steps = (config.get("train") or {}).get("steps")
    if steps is None:
        return None
    return int(steps) + int(config.get("extra_steps") or 0)


class Reporter:
    def __init__(self, stream: TextIO, live: bool | None = None, every_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream
        self.live = stream.isatty() if live is None else live
        self.every_s = float(os.environ.get(EVERY_ENV, DEFAULT_EVERY_S)) if every_s is None else every_s
        self.clock = clock
        self.index = self.count = 0
        self.name = ""
        self.total: int | None = None
        self._first: tuple[float, int] | None = None
        self._last_line = -float("inf")
        self._width = 0

    # ---- one stage -----------------------------------------------------------------------------
    def begin(self, index: int, count: int, name: str, total_steps: int | None) -> None:
        self.index, self.count, self.name, self.total = index, count, name, total_steps
        self._first, self._last_line = None, -float("inf")
        self._show(f"{self.prefix()} started")

    def end(self) -> None:
        if self.live and self._width:
            self.stream.write("\r" + " " * self._width + "\r")  # the caller prints the stage's outcome here
            self.stream.flush()
        self._width = 0

    def prefix(self) -> str:
        return f"[stage {self.index}/{self.count} {self.name}]"

    def line(self, step: int, record: dict[str, Any]) -> str:
        now = self.clock()
        if self._first is None:
            self._first = (now, step)
        parts = [self.prefix(), f"step {step}" + (f"/{self.total}" if self.total else "")]
        t0, s0 = self._first
        if self.total and step > s0 and now > t0:
            rate = (step - s0) / (now - t0)
            parts.append(f"ETA {_duration(max(self.total - step, 0) / rate)}")
        if record.get("loss") is not None:
            parts.append(f"loss {record['loss']:.4g}")
        if record.get("psnr") is not None:
            parts.append(f"PSNR {record['psnr']:.2f} dB")
        return "  ".join(parts)

    def on_log(self, step: int, record: dict[str, Any]) -> None:
        text = self.line(step, record)
        if self.live:
            self._show(text)
        elif self.clock() - self._last_line >= self.every_s or (self.total and step >= self.total):
            self._show(text)

    def _show(self, text: str) -> None:
        self._last_line = self.clock()
        if self.live:
            pad = max(self._width - len(text), 0)
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


_CURRENT: Reporter | None = None


@contextlib.contextmanager
def stage(reporter: Reporter | None, index: int, count: int, spec: Any) -> Iterator[None]:
    """Report ``spec``'s training steps through ``reporter`` while the block runs."""
    global _CURRENT
    if reporter is None:
        yield
        return
    reporter.begin(index, count, spec.name, stage_total_steps(spec.config))
    _CURRENT = reporter
    try:
        yield
    finally:
        _CURRENT = None
        reporter.end()


def tee(on_log: Callable[[int, dict[str, Any]], None]) -> Callable[[int, dict[str, Any]], None]:
    """``on_log`` plus the current stage's reporter, if any."""
    reporter = _CURRENT
    if reporter is None:
        return on_log

    def both(step: int, record: dict[str, Any]) -> None:
        on_log(step, record)
        reporter.on_log(step, record)

    return both


def default_reporter(enabled: bool, tqdm_bar: bool) -> Reporter | None:
    """stderr's reporter for the CLI; none when the trainer's own bar (``progress=true``) draws on
    the same terminal (two live lines would overwrite each other)."""
    if not enabled:
        return None
    if tqdm_bar and sys.stderr.isatty():
        return None
    return Reporter(sys.stderr)
