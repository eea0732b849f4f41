"""The SQLAlchemy engine of the job database, and the retry that makes SQLite safe to share.

SQLite (embedded mode) is written by several processes at once: the API, its executor and
each stage process (heartbeats, logs).  WAL lets readers go on while one writer writes;
writers take the write lock when they begin (``BEGIN IMMEDIATE``) and wait up to the busy
timeout.  A writer that still finds the database locked (a long checkpoint, a stalled
process) must not fail a job: :func:`retry_when_locked` retries the whole store operation
with backoff.  That is safe because a failed attempt rolled its transaction back, and
every state change is a conditional update.  PostgreSQL's serialization failures and
deadlocks are retried the same way.
"""

from __future__ import annotations

import functools
import logging
import random
import time
from collections.abc import Callable
from typing import Any, TypeVar

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, OperationalError

log = logging.getLogger(__name__)
T = TypeVar("T")

BUSY_TIMEOUT_MS = 30000
RETRY_FOR_SECONDS = 300.0  # beyond this, a locked database is a real outage: let it raise
_TRANSIENT = ("database is locked", "database table is locked", "database is busy", "deadlock detected",
              "could not serialize access")


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": BUSY_TIMEOUT_MS / 1000})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):  # WAL: the API reads while a stage process writes
            dbapi_conn.isolation_level = None  # we emit BEGIN ourselves, below
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")  # WAL: durable at checkpoints, never corrupt
            cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn):
            # Writers take the write lock up front (IMMEDIATE): a deferred read-then-write
            # transaction in two processes would fail with "database is locked" instead of
            # waiting.  Readers begin deferred and never wait for a writer (WAL).
            read_only = conn.get_execution_options().get("moenerf_read_only", False)
            conn.exec_driver_sql("BEGIN" if read_only else "BEGIN IMMEDIATE")

        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)


def is_transient(exc: BaseException) -> bool:
    """A lock/serialization failure that a retry of the same transaction resolves."""
    if not isinstance(exc, (OperationalError, DBAPIError)):
        return False
    text = str(getattr(exc, "orig", exc)).lower()
    return any(marker in text for marker in _TRANSIENT)


def retrying(fn: Callable[..., T]) -> Callable[..., T]:
    """Retry ``fn`` while the database reports a transient lock failure (jittered backoff)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> T:
        deadline = time.monotonic() + RETRY_FOR_SECONDS
        delay = 0.02
        while True:
            try:
                return fn(*args, **kwargs)
            except Exception as exc:
                if not is_transient(exc) or time.monotonic() > deadline:
                    raise
                log.info("%s: %s; retrying in %.2f s", fn.__name__, str(getattr(exc, "orig", exc)), delay)
                time.sleep(delay * (0.5 + random.random()))
                delay = min(delay * 2, 2.0)

    wrapper.__retrying__ = True  # type: ignore[attr-defined]
    return wrapper


def retry_when_locked(cls: type[T]) -> type[T]:
    """Class decorator: every public method of ``cls`` (and its bases) retries on a locked
    database.  ``session``/``reading`` (context managers) are left alone: the retry unit is a
    whole store operation, never a part of one."""
    for klass in cls.__mro__:
        for name, member in vars(klass).items():
            if name.startswith("_") or name in ("session", "reading") or not callable(member):
                continue
            if isinstance(member, (staticmethod, classmethod, type)):
                continue
            current = getattr(cls, name)
            if getattr(current, "__retrying__", False):
                continue
            setattr(cls, name, retrying(current))
    return cls
