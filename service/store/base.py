"""The store's engine and transactions, shared by the parts of :class:`service.store.JobStore`."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy import select
from sqlalchemy.engine import Connection
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError
from sqlalchemy.orm import Session, sessionmaker

from service.store.engine import make_engine
from service.store.models import Base


class StoreBase:
    def __init__(self, url: str):
        self.engine = make_engine(url)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._read_engine = self.engine.execution_options(moenerf_read_only=True)
        self._read_sessions = sessionmaker(self._read_engine, expire_on_commit=False)

    def create_schema(self) -> None:
        # API and workers start at once in the stack: a concurrent CREATE TABLE may lose the race.
        for attempt in range(5):
            try:
                Base.metadata.create_all(self.engine)
                return
            except (IntegrityError, ProgrammingError, OperationalError):
                if attempt == 4:
                    raise
                time.sleep(0.5 * (attempt + 1))

    def dispose(self) -> None:
        self.engine.dispose()

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A read-write transaction (on SQLite: holds the write lock from its start)."""
        with self._sessions() as session, session.begin():
            yield session

    @contextmanager
    def writing(self) -> Iterator[Connection]:
        """A read-write transaction on a bare connection, for Core statements (no ORM session:
        the submit path's few statements cost less than the session around them)."""
        with self.engine.begin() as conn:
            yield conn

    @contextmanager
    def reading_rows(self) -> Iterator[Connection]:
        """A read-only transaction on a bare connection (on SQLite: never waits for a writer)."""
        with self._read_engine.connect() as conn, conn.begin():
            yield conn

    @contextmanager
    def reading(self) -> Iterator[Session]:
        """A transaction that only reads (on SQLite: never waits for a writer)."""
        with self._read_sessions() as session, session.begin():
            yield session

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(select(1))
