"""Progress of a running pipeline: "stage i/N, its name, step/total, ETA, loss, PSNR".

On a terminal one live line (rewritten in place); otherwise (a log file, CI, a container) a plain
line at most every ``every_s`` seconds with the same fields.  The trainer already reports each
``log_every`` step through its ``on_log(step, record)`` callback (``moenerf.train.train_field``);
:func:`tee` hangs this reporter on that callback, so nothing in the trainer changes.

A process-wide "current stage" (set by :func:`stage`) because ``run_stage`` is also called by the
service's workers and by the pipeline's own worker processes (``jobs > 1``): without a current
stage :func:`tee` is a no-op.  With ``jobs > 1`` each worker reports through a
:class:`QueueReporter` to the parent process, whose :class:`Board` shows one line per running
stage; the service records the latest figures with a :class:`Recorder` (its job view's step/ETA).
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import sys
import threading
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
    """The step a training stage ends at (the baseline continues its expert's steps); None for
    the equal-time control, which trains to a CPU-seconds budget, so no step count ends it."""
    steps = (config.get("train") or {}).get("steps")
    if steps is None or "eval_every_steps" in config:
        return None
    return int(steps) + int(config.get("extra_steps") or 0)


class StageClock:
    """One stage's step rate, measured from its first report: its ETA and its fields."""

    def __init__(self, index: int, count: int, name: str, total: int | None, clock: Callable[[], float]) -> None:
        self.index, self.count, self.name, self.total, self.clock = index, count, name, total, clock
        self._first: tuple[float, int] | None = None

    def prefix(self) -> str:
        return f"[stage {self.index}/{self.count} {self.name}]"

    def fields(self, step: int, record: dict[str, Any]) -> dict[str, Any]:
        now = self.clock()
        if self._first is None:
            self._first = (now, step)
        t0, s0 = self._first
        eta = None
        if self.total and step > s0 and now > t0:
            eta = max(self.total - step, 0) / ((step - s0) / (now - t0))
        return {"stage": self.name, "index": self.index, "count": self.count, "step": int(step), "total": self.total,
                "eta_seconds": eta, "loss": _num(record.get("loss")), "psnr": _num(record.get("psnr"))}

    def line(self, step: int, record: dict[str, Any]) -> str:
        return format_fields(self.prefix(), self.fields(step, record))


def _num(v: Any) -> float | None:
    try:
        return None if v is None else float(v)
    except (TypeError, ValueError):
        return None


def format_fields(prefix: str, f: dict[str, Any]) -> str:
    parts = [prefix, f"step {f['step']}" + (f"/{f['total']}" if f.get("total") else "")]
    if f.get("eta_seconds") is not None:
        parts.append(f"ETA {_duration(f['eta_seconds'])}")
    if f.get("loss") is not None:
        parts.append(f"loss {f['loss']:.4g}")
    if f.get("psnr") is not None:
        parts.append(f"PSNR {f['psnr']:.2f} dB")
    return "  ".join(parts)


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
        self._stage = StageClock(0, 0, "", None, clock)
        self._last_line = -float("inf")
        self._width = 0

    # ---- one stage -----------------------------------------------------------------------------
    def begin(self, index: int, count: int, name: str, total_steps: int | None) -> None:
        self.index, self.count, self.name, self.total = index, count, name, total_steps
        self._stage = StageClock(index, count, name, total_steps, self.clock)
        self._last_line = -float("inf")
        self._show(f"{self.prefix()} started")

    def end(self) -> None:
        if self.live and self._width:
            self.stream.write("\r" + " " * self._width + "\r")  # the caller prints the stage's outcome here
            self.stream.flush()
        self._width = 0

    def prefix(self) -> str:
        return f"[stage {self.index}/{self.count} {self.name}]"

    def line(self, step: int, record: dict[str, Any]) -> str:
        return self._stage.line(step, record)

    def on_log(self, step: int, record: dict[str, Any]) -> None:
        text = self.line(step, record)
        if self.live:
            self._show(text)
        elif self.clock() - self._last_line >= self.every_s or (self.total and step >= self.total):
            self._show(text)

    def _show(self, text: str) -> None:
        self._last_line = self.clock()
        if self.live:
            text = text[: shutil.get_terminal_size((100, 24)).columns - 1]  # a wrapped line cannot be rewritten by \r
            pad = max(self._width - len(text), 0)
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


class QueueReporter:
    """A worker process's reporter (``jobs > 1``): sends each event to the parent's :class:`Board`
    through a multiprocessing queue (never blocks the stage: a full or closed queue drops it)."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue
        self.name = ""

    def _put(self, *event: Any) -> None:
        with contextlib.suppress(Exception):
            self.queue.put_nowait(event)

    def begin(self, index: int, count: int, name: str, total_steps: int | None) -> None:
        self.name = name
        self._put("begin", name, index, count, total_steps)

    def on_log(self, step: int, record: dict[str, Any]) -> None:
        self._put("log", self.name, int(step), {k: _num(record.get(k)) for k in ("loss", "psnr")})

    def end(self) -> None:
        self._put("end", self.name)


class QueueStream(io.TextIOBase):
    """A worker's ``sys.stdout`` / ``sys.stderr`` while a :class:`Board` draws the terminal: each
    line it is given goes through the queue and is printed above the live lines (a line a worker
    wrote straight to the terminal would shift them and leave stale copies behind)."""

    def __init__(self, queue: Any) -> None:
        super().__init__()
        self.queue = queue
        self._partial = ""

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return False  # nothing in a worker may draw in place

    def write(self, text: str) -> int:
        *lines, self._partial = (self._partial + text).split("\n")
        for line in lines:
            with contextlib.suppress(Exception):
                self.queue.put_nowait(("print", "", line))
        return len(text)

    def flush(self) -> None:
        pass


class Recorder:
    """Keeps the latest figures of the current stage (:meth:`snapshot`: stage, index, count, step,
    total, eta_seconds, loss, psnr), for a caller that shows them elsewhere (the service's job view);
    thread-safe, so a heartbeat thread may read while the stage trains."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._lock = threading.Lock()
        self._stage: StageClock | None = None
        self._latest: dict[str, Any] | None = None
        self._changed = False

    def begin(self, index: int, count: int, name: str, total_steps: int | None) -> None:
        with self._lock:
            self._stage = StageClock(index, count, name, total_steps, self.clock)

    def on_log(self, step: int, record: dict[str, Any]) -> None:
        with self._lock:
            if self._stage is not None:
                self._latest, self._changed = self._stage.fields(step, record), True

    def end(self) -> None:
        pass

    def snapshot(self, *, only_new: bool = False) -> dict[str, Any] | None:
        """The latest figures (None before the first step); ``only_new``: None unless they changed
        since the last such call."""
        with self._lock:
            if only_new and not self._changed:
                return None
            self._changed = False
            return dict(self._latest) if self._latest else None


class Board:
    """The parent process's view of stages running at once (``jobs > 1``): on a terminal one live
    line per running stage, redrawn in place; otherwise a plain line per stage at most every
    ``every_s`` seconds.  Fed by :meth:`event` with what the workers' :class:`QueueReporter` sent."""

    def __init__(self, stream: TextIO, live: bool | None = None, every_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic, width: int | None = None) -> None:
        self.stream = stream
        self.live = stream.isatty() if live is None else live
        self.every_s = float(os.environ.get(EVERY_ENV, DEFAULT_EVERY_S)) if every_s is None else every_s
        self.clock = clock
        self.width = width
        self._stages: dict[str, StageClock] = {}
        self._text: dict[str, str] = {}
        self._last_line: dict[str, float] = {}
        self._drawn = 0  # lines of the live block now on the terminal
        self._ended: set[str] = set()  # a late event of a finished stage is dropped

    def event(self, kind: str, name: str, *args: Any) -> None:
        if kind == "print":  # a line a worker printed
            with self.above():
                self.stream.write(args[0] + "\n")
                self.stream.flush()
            return
        if name in self._ended:
            return
        if kind == "begin":
            index, count, total = args
            st = self._stages[name] = StageClock(index, count, name, total, self.clock)
            self._text[name] = f"{st.prefix()} started"
            self._last_line[name] = -float("inf")
            self._emit(name)
        elif kind == "log" and name in self._stages:
            step, record = args
            st = self._stages[name]
            self._text[name] = st.line(step, record)
            if self.live or self.clock() - self._last_line[name] >= self.every_s or (st.total and step >= st.total):
                self._emit(name)
        elif kind == "end":
            self._ended.add(name)
            self._stages.pop(name, None)
            self._text.pop(name, None)
            self._last_line.pop(name, None)
            if self.live:
                self._redraw()

    def drain(self, queue: Any, *, until_ended: str | None = None, timeout_s: float = 2.0) -> None:
        """Show every event waiting in ``queue``; with ``until_ended``, first wait (up to
        ``timeout_s``) for that stage's own "end" if it has not come yet."""
        import queue as _queue

        deadline = self.clock() + timeout_s
        while True:
            wait = until_ended is not None and until_ended not in self._ended and self.clock() < deadline
            try:
                event = queue.get(timeout=max(0.01, deadline - self.clock())) if wait else queue.get_nowait()
            except (_queue.Empty, OSError, ValueError, EOFError):
                return
            self.event(*event)

    def finish(self, queue: Any, name: str, timeout_s: float = 2.0) -> None:
        """``name``'s result came back: show all it reported first.  Its events cross another pipe
        than its result, so a stage of a few milliseconds (one served from the cache) can return
        before its start or its last steps are read; the worker's own "end" closes them, so wait
        for that (up to ``timeout_s``), then drop whatever of the stage comes later."""
        self.drain(queue, until_ended=name, timeout_s=timeout_s)
        self.event("end", name)

    @contextlib.contextmanager
    def above(self) -> Iterator[None]:
        """Print something (a finished stage's line) above the live block."""
        if self.live:
            self._clear()
        try:
            yield
        finally:
            if self.live:
                self._redraw()

    def close(self) -> None:
        if self.live:
            self._clear()
        self._stages.clear()
        self._text.clear()

    def _emit(self, name: str) -> None:
        self._last_line[name] = self.clock()
        if self.live:
            self._redraw()
        else:
            self.stream.write(self._text[name] + "\n")
            self.stream.flush()

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")  # up to the block's first line, erase to the end
            self.stream.flush()
        self._drawn = 0

    def _redraw(self) -> None:
        width = (self.width or shutil.get_terminal_size((100, 24)).columns) - 1  # never wrap: the cursor counts lines
        rows = [self._text[n][:width] for n in sorted(self._text, key=lambda n: self._stages[n].index)]
        out = f"\x1b[{self._drawn}F" if self._drawn else ""
        out += "".join(f"\x1b[2K{r}\n" for r in rows)
        if len(rows) < self._drawn:
            out += "\x1b[J"
        self.stream.write(out)
        self.stream.flush()
        self._drawn = len(rows)


_CURRENT: Any = None  # a Reporter, QueueReporter or Recorder while a stage runs


def _name_and_config(spec: Any) -> tuple[str, dict[str, Any]]:
    if isinstance(spec, dict):
        return spec["name"], spec.get("config") or {}
    return spec.name, spec.config


@contextlib.contextmanager
def stage(reporter: Any, index: int, count: int, spec: Any) -> Iterator[None]:
    """Report ``spec``'s (a StageSpec or its dict) training steps through ``reporter`` (anything
    with ``begin``, ``on_log`` and ``end``) while the block runs."""
    global _CURRENT
    if reporter is None:
        yield
        return
    name, config = _name_and_config(spec)
    reporter.begin(index, count, name, stage_total_steps(config))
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


def _bar_on_terminal(tqdm_bar: bool) -> bool:
    return tqdm_bar and sys.stderr.isatty()


def default_board(enabled: bool, tqdm_bar: bool) -> Board | None:
    """stderr's board for stages run in parallel (``jobs > 1``); none when disabled or when the
    trainer's own bars (``progress=true``) draw on the same terminal."""
    if not enabled or _bar_on_terminal(tqdm_bar):
        return None
    return Board(sys.stderr)


def default_reporter(enabled: bool, tqdm_bar: bool) -> Reporter | None:
    """stderr's reporter for the CLI; none when the trainer's own bar (``progress=true``) draws on
    the same terminal (two live lines would overwrite each other)."""
    if not enabled or _bar_on_terminal(tqdm_bar):
        return None
    return Reporter(sys.stderr)
