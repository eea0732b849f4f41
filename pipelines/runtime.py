"""Process state around a stage run: signals, torch's thread count, the RNG seeds.

A worker process runs many stages one after another; nothing one stage sets (a SIGTERM
handler, a thread count, a seed) may leak into the next."""

from __future__ import annotations

import contextlib
import random
import signal
import sys
import threading
from typing import Iterator


@contextlib.contextmanager
def _sigterm_as_exit() -> Iterator[None]:
    """SIGTERM (``kill``, a cancelled Celery task, a SLURM time-out) becomes ``SystemExit`` while a
    stage runs, so its MLflow run ends KILLED with the reason instead of staying RUNNING.  Only
    where nobody else handles the signal, and only from the main thread (a Python rule)."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def handler(signum, frame):
        raise SystemExit(f"terminated by signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _restore_torch_threads() -> Iterator[None]:
    """A stage may set torch's thread count (``runtime.threads``); the next job in the same
    process must not inherit it."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    try:
        yield
    finally:
        torch = sys.modules.get("torch")
        if torch is not None and before is not None and torch.get_num_threads() != before:
            torch.set_num_threads(before)


def seed_everything(seed: int) -> None:
    """Python, numpy and torch generators (what a job resets before it starts)."""
    random.seed(seed)
    with contextlib.suppress(ImportError):
        import numpy as np

        np.random.seed(seed % 2**32)
    if "torch" in sys.modules:  # only if loaded: a torch-free caller stays torch-free
        sys.modules["torch"].manual_seed(seed)
