"""The stage cache: which stage keys have finished, and what they produced.

An SQLite file in the work folder (``<workdir>/stage-cache.sqlite``) maps a stage key to
its outputs (JSON), written in one transaction when the stage ends -- a stage killed
before that leaves no entry, so it is run again (and resumes from its checkpoint).
SQLite serialises writers across processes (joblib jobs, Celery workers on one host).

Each stage runs in its own folder ``<workdir>/stages/<kind>/<key[:16]>`` and holds an
exclusive ``flock`` on ``<workdir>/locks/<key>.lock`` while it runs, so two processes
never run one stage at once: the second waits, then finds the first one's entry.  The
kernel drops the lock when its holder dies (even by SIGKILL).  Both need a file system
with working POSIX locks (local disks do; for NFS use a lock-capable mount).

Output paths are stored relative to the work folder so a shared work folder mounted at
different places on different workers still resolves.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sqlite3
import time
from pathlib import Path
from typing import Any, Iterator

INDEX_NAME = "stage-cache.sqlite"
_SCHEMA = """
CREATE TABLE IF NOT EXISTS stages (
    key TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    kind TEXT NOT NULL,
    outputs TEXT NOT NULL,
    seconds REAL NOT NULL,
    finished_at REAL NOT NULL
)
"""


class StageCache:
    def __init__(self, workdir: str | Path) -> None:
        self.workdir = Path(workdir).resolve()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.path = self.workdir / INDEX_NAME
        with self._connect() as con:
            con.execute(_SCHEMA)

    @contextlib.contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        # a fresh connection per operation: safe across fork and threads
        con = sqlite3.connect(self.path, timeout=60.0, isolation_level=None)
        try:
            con.execute("BEGIN IMMEDIATE")
            yield con
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
        finally:
            con.close()

    # ---- the index --------------------------------------------------------------------------------
    def get(self, key: str) -> dict[str, Any] | None:
        with self._connect() as con:
            row = con.execute("SELECT outputs FROM stages WHERE key = ?", (key,)).fetchone()
        return json.loads(row[0]) if row else None

    def put(self, key: str, name: str, kind: str, outputs: dict[str, Any], seconds: float) -> None:
        blob = json.dumps(outputs, sort_keys=True)
        with self._connect() as con:
            con.execute("INSERT OR REPLACE INTO stages (key, name, kind, outputs, seconds, finished_at) VALUES (?, ?, ?, ?, ?, ?)",
                        (key, name, kind, blob, float(seconds), time.time()))

    def forget(self, key: str) -> bool:
        with self._connect() as con:
            return con.execute("DELETE FROM stages WHERE key = ?", (key,)).rowcount > 0

    def entries(self) -> list[dict[str, Any]]:
        with self._connect() as con:
            rows = con.execute("SELECT key, name, kind, outputs, seconds, finished_at FROM stages ORDER BY finished_at").fetchall()
        return [{"key": k, "name": n, "kind": kd, "outputs": json.loads(o), "seconds": s, "finished_at": f}
                for k, n, kd, o, s, f in rows]

    # ---- folders and locks ----------------------------------------------------------------------------
    def stage_dir(self, kind: str, key: str) -> Path:
        return self.workdir / "stages" / kind / key[:16]

    def relative(self, path: str | Path) -> str:
        p = Path(path).resolve()
        try:
            return p.relative_to(self.workdir).as_posix()
        except ValueError:
            return str(p)  # outside the work folder (a user's dataset): keep it absolute

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else self.workdir / p

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive, blocking, per-key lock held for the stage's whole run."""
        locks = self.workdir / "locks"
        locks.mkdir(parents=True, exist_ok=True)
        fd = os.open(locks / f"{key}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
