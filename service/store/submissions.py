"""Submissions (atomic, idempotent), reads, and cancellation of jobs and sweeps."""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from functools import cached_property
from types import SimpleNamespace
from typing import Any

from sqlalchemy import JSON, Table, bindparam, func, insert, select
from sqlalchemy.engine import Connection, Dialect
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import selectinload

from service.store.base import StoreBase
from service.store.engine import is_transient
from service.store.models import TERMINAL, IdempotencyKey, Job, JobState, Stage, StageState, Sweep, utcnow
from service.store.values import Conflict, IdempotencyConflict, NewJob, NewSubmission, NotFound, Submission


class _Record(SimpleNamespace):
    """A plain record whose JSON columns given only as text are decoded when first read."""

    def __getattr__(self, name: str) -> Any:
        texts = self.__dict__.get("_texts") or {}
        if name not in texts:
            raise AttributeError(name)
        value = json.loads(texts[name])
        setattr(self, name, value)
        return value


def _record(model: type, row: dict[str, Any], texts: dict[str, str] | None = None, **extra: Any) -> SimpleNamespace:
    """A just-inserted row as a plain object with every column attribute of ``model`` (None
    where the row sets none, as the database stores it): what the views read, without the
    ORM's per-attribute instrumentation (an ORM instance per stage cost more than the insert).
    ``texts``: JSON columns the row holds as text only (None in ``row``), decoded on first read."""
    names = _COLUMNS.get(model)
    if names is None:
        names = _COLUMNS[model] = tuple(attr.key for attr in model.__mapper__.column_attrs)
    if not texts:
        return SimpleNamespace(**{name: row.get(name) for name in names}, **extra)
    return _Record(**{name: row.get(name) for name in names if name not in texts}, **extra, _texts=texts)


_COLUMNS: dict[type, tuple[str, ...]] = {}


class _Insert:
    """A multi-row INSERT of one table's given columns, compiled once per dialect and run as
    driver SQL: each value goes through its column type's own bind processor, as
    ``conn.execute(insert(table), rows)`` would send it, except JSON values, which are
    serialised here by the dialect's JSON serialiser (the one SQLAlchemy would call; the
    SQL casts the text to JSON where the dialect needs it).  Compiling, caching and
    processing ~20 rows of a job in SQLAlchemy cost more than the database's own work."""

    def __init__(self, table: Table, columns: tuple[str, ...], dialect: Dialect):
        compiled = insert(table).inline().compile(dialect=dialect, column_keys=list(columns))
        self.sql = compiled.string
        self.positional = compiled.positiontup  # qmark/numeric/format styles: the columns in order; None: named
        dumps = getattr(dialect, "_json_serializer", None) or json.dumps
        self.takes_text = dumps is json.dumps  # text the planner made with json.dumps is what dumps makes
        self.columns = columns
        self.procs: list[Any] = []
        for name in columns:
            kind = table.c[name].type
            if isinstance(kind, JSON):
                self.procs.append(lambda value, dumps=dumps: None if value is None else dumps(value))
            else:
                self.procs.append(kind._cached_bind_processor(dialect))
        # every parameter is one of ours (a column default SQLAlchemy would fill in is not)
        if sorted(compiled.params) != sorted(columns) or sorted(self.positional or columns) != sorted(columns):
            raise ValueError(f"INSERT INTO {table.name}: parameters {sorted(compiled.binds)}, columns {sorted(columns)}")

    def run(self, conn: Connection, rows: list[dict[str, Any]], texts: list[dict[str, str]] | None = None) -> None:
        """``texts``: per row, JSON columns' values already serialised by ``json.dumps``."""
        if not self.takes_text:
            texts = None
        processed = []
        for index, row in enumerate(rows):
            given = texts[index] if texts else {}
            values = {name: given[name] if name in given else row[name] if proc is None else proc(row[name])
                      for name, proc in zip(self.columns, self.procs)}
            processed.append(values if self.positional is None else tuple(values[name] for name in self.positional))
        conn.exec_driver_sql(self.sql, processed if len(processed) > 1 else processed[0])


class _Select:
    """A SELECT of a model's every column where the given columns equal the given values,
    compiled once per dialect and run as driver SQL: each row a plain record (:class:`_Record`)
    with each value through its column type's result processor, as SQLAlchemy would read it,
    except that JSON the driver gives as text (SQLite) stays text until its attribute is
    first read: an idempotent retry's answer reads a few of the columns and none of the
    config's and specs' ~17 kB of JSON."""

    def __init__(self, model: type, where: tuple[str, ...], dialect: Dialect, order_by: str | None = None):
        table = model.__table__
        query = select(table).where(*(table.c[name] == bindparam(name) for name in where))
        if order_by:
            query = query.order_by(table.c[order_by])
        compiled = query.compile(dialect=dialect)
        self.sql, self.positional = compiled.string, compiled.positiontup
        self.names = tuple(column.key for column in table.columns)
        if self.names != tuple(attr.key for attr in model.__mapper__.column_attrs):  # attributes are columns
            raise ValueError(f"{model.__name__}: attributes and columns differ")
        self.procs = [column.type._cached_result_processor(dialect, None) for column in table.columns]
        # JSON text: a column SQLAlchemy decodes itself (no processor: the driver decodes it)
        self.texts = {name for name, column, proc in zip(self.names, table.columns, self.procs)
                      if isinstance(column.type, JSON) and proc is not None}

    def _run(self, conn: Connection, params: dict[str, Any]) -> Any:
        args = params if self.positional is None else tuple(params[name] for name in self.positional)
        return conn.exec_driver_sql(self.sql, args)

    def _record(self, row: Any) -> _Record:
        values, texts = {}, {}
        for name, proc, value in zip(self.names, self.procs, row):
            if name in self.texts and value is not None:
                texts[name] = value
            else:
                values[name] = value if proc is None or value is None else proc(value)
        return _Record(**values, _texts=texts)

    def first(self, conn: Connection, **params: Any) -> _Record | None:
        row = self._run(conn, params).first()
        return None if row is None else self._record(row)

    def all(self, conn: Connection, **params: Any) -> list[_Record]:
        return [self._record(row) for row in self._run(conn, params).all()]


_JOB_COLUMNS = ("id", "owner_hash", "owner_name", "name", "sweep_id", "sweep_index", "state", "request", "overrides",
                "config", "plan_meta", "round", "created_at")
_STAGE_COLUMNS = ("job_id", "position", "name", "kind", "key", "deps", "spec", "state", "attempts")
_KEY_COLUMNS = ("owner_hash", "key", "fingerprint", "job_id", "sweep_id", "created_at")


class _Rows:
    """One submission's rows, ready to insert (ids and timestamps are set here), and the job
    records its answer is built from."""

    def __init__(self, sub: NewSubmission, inserts: dict[str, _Insert]):
        self.sub = sub
        self.sweep_id = str(uuid.uuid4()) if sub.sweep_request is not None else None
        self.job_ids = [str(uuid.uuid4()) for _ in sub.jobs]
        self.now = now = utcnow()
        # a config or spec given as text only stays text where the insert writes text as it is
        text_config, text_spec = inserts["job"].takes_text, inserts["stage"].takes_text
        self.jobs: list[dict[str, Any]] = []
        self.stages: list[list[dict[str, Any]]] = []
        for index, (job_id, new) in enumerate(zip(self.job_ids, sub.jobs)):
            self.jobs.append({
                "id": job_id, "owner_hash": sub.owner_hash, "owner_name": sub.owner_name, "name": new.name,
                "sweep_id": self.sweep_id, "sweep_index": index if self.sweep_id else None,
                "state": JobState.queued.value, "request": new.request, "overrides": list(new.overrides),
                "config": new.config if new.config is not None or text_config else new.config_value(),
                "plan_meta": new.plan_meta, "round": 0, "created_at": now,
            })
            self.stages.append([{"job_id": job_id, "position": i, "name": st.name, "kind": st.kind, "key": st.key,
                                 "deps": list(st.deps),
                                 "spec": st.spec if st.spec is not None or text_spec else st.spec_value(),
                                 "state": StageState.pending.value, "attempts": 0}
                                for i, st in enumerate(new.stages)])

    def insert(self, conn: Connection, inserts: dict[str, _Insert]) -> None:
        sub = self.sub
        if sub.idempotency_key:  # first: a used key fails before the big rows are written
            inserts["key"].run(conn, [{"owner_hash": sub.owner_hash, "key": sub.idempotency_key,
                                       "fingerprint": sub.fingerprint, "job_id": None if self.sweep_id else self.job_ids[0],
                                       "sweep_id": self.sweep_id, "created_at": self.now}])
        if self.sweep_id:
            conn.execute(insert(Sweep.__table__).values(id=self.sweep_id, owner_hash=sub.owner_hash,
                                                        owner_name=sub.owner_name, request=sub.sweep_request,
                                                        created_at=self.now))
        inserts["job"].run(conn, self.jobs, [{"config": new.config_json} if new.config_json else {} for new in sub.jobs])
        stage_rows = [row for rows in self.stages for row in rows]
        if stage_rows:
            inserts["stage"].run(conn, stage_rows, [{"spec": st.spec_json} if st.spec_json else {}
                                                    for new in sub.jobs for st in new.stages])

    def submission(self) -> Submission:
        records = [_record(Job, row, {"config": new.config_json} if row["config"] is None and new.config_json else None,
                           stages=[_record(Stage, st, {"spec": spec.spec_json} if st["spec"] is None and spec.spec_json
                                           else None)
                                   for st, spec in zip(stages, new.stages)])
                   for row, stages, new in zip(self.jobs, self.stages, self.sub.jobs)]
        return Submission(created=True, job_ids=self.job_ids, sweep_id=self.sweep_id, jobs=records)


@contextmanager
def _savepoint(conn: Connection) -> Iterator[None]:
    """A savepoint as driver SQL (SQLAlchemy's ``begin_nested`` cost four times as much): the
    block's writes are rolled back to it, and its exception raised, when it fails."""
    conn.exec_driver_sql("SAVEPOINT submission")
    try:
        yield
    except BaseException:
        conn.exec_driver_sql("ROLLBACK TO SAVEPOINT submission")
        conn.exec_driver_sql("RELEASE SAVEPOINT submission")
        raise
    conn.exec_driver_sql("RELEASE SAVEPOINT submission")


class SubmissionsMixin(StoreBase):

    def submit(
        self,
        *,
        owner_hash: str,
        owner_name: str,
        jobs: Sequence[NewJob],
        idempotency_key: str | None = None,
        fingerprint: str = "",
        sweep_request: dict[str, Any] | None = None,
    ) -> Submission:
        """Persist one job (or a sweep of jobs) atomically; a known Idempotency-Key replays
        (:meth:`submit_many` of one submission; its error raised)."""
        (outcome,) = self.submit_many([NewSubmission(owner_hash, owner_name, list(jobs), idempotency_key, fingerprint,
                                                     sweep_request)])
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    def submit_many(self, submissions: Sequence[NewSubmission]) -> list[Submission | Exception]:
        """Persist several submissions in one transaction (one commit: a group commit), each
        in a savepoint of its own, in order.  Each gets its own outcome: its ``Submission``
        (created, or the earlier one its used Idempotency-Key replays), or the exception that
        refused it (``IdempotencyConflict``, a database error), whose rows are rolled back to
        its savepoint while the others stay (the batch goes in without savepoints first, and
        only when one is refused is it stored again with them).  A transient lock failure
        retries the whole transaction; any other failure of the transaction itself raises
        (nothing is stored).

        The rows go in as a few INSERTs run as driver SQL (:class:`_Insert`; the ORM's unit of
        work spent ~10 ms on a job's 17 stages, SQLAlchemy's Core ~1 ms more than the driver),
        the idempotency key first: a second submission under a used key fails on its primary
        key and replays the first.  A created submission carries its job records
        (``Submission.jobs``: plain objects with the attributes ``get_job`` would read back), so
        the API answers without reading them."""
        inserts = self._inserts
        prepared = [_Rows(sub, inserts) for sub in submissions]  # built before the write lock is taken
        try:  # the usual case: every one goes in, without the savepoints' cost (~0.13 ms a submission)
            with self.writing() as conn:
                for rows in prepared:
                    rows.insert(conn, inserts)
            return [rows.submission() for rows in prepared]
        except Exception as exc:  # noqa: BLE001 - one was refused, and all were rolled back
            if is_transient(exc):
                raise  # the whole transaction is retried
        # again, each in a savepoint of its own: only the refused one is refused
        outcomes: list[Submission | Exception] = []
        with self.writing() as conn:
            for sub, rows in zip(submissions, prepared):
                try:
                    with _savepoint(conn):
                        rows.insert(conn, inserts)
                except Exception as exc:  # noqa: BLE001 - this submission's outcome, not the others'
                    if is_transient(exc):
                        raise  # the whole transaction is retried
                    outcomes.append(self._after_refusal(conn, sub, exc))
                else:
                    outcomes.append(rows.submission())
        return outcomes

    def _after_refusal(self, conn: Connection, sub: NewSubmission, exc: Exception) -> Submission | Exception:
        """A used key fails on its primary key (an earlier or concurrent submission with it,
        or one before it in the same batch): that submission, or the conflict."""
        if isinstance(exc, IntegrityError) and sub.idempotency_key:
            try:
                existing = self._replay_in(conn, sub.owner_hash, sub.idempotency_key, sub.fingerprint)
            except IdempotencyConflict as conflict:
                return conflict
            if existing is not None:
                return existing
        return exc

    @cached_property
    def _inserts(self) -> dict[str, _Insert]:
        """The submission's INSERTs, compiled once for the store's dialect."""
        dialect = self.engine.dialect
        return {
            "key": _Insert(IdempotencyKey.__table__, _KEY_COLUMNS, dialect),
            "job": _Insert(Job.__table__, _JOB_COLUMNS, dialect),
            "stage": _Insert(Stage.__table__, _STAGE_COLUMNS, dialect),
        }

    def replay(self, owner_hash: str, key: str, fingerprint: str) -> Submission | None:
        """The earlier submission under this Idempotency-Key, if any (IdempotencyConflict when
        the key came with another request)."""
        with self.reading_rows() as conn:
            return self._replay_in(conn, owner_hash, key, fingerprint)

    def replays(self, keys: Sequence[tuple[str, str, str] | None]) -> list[Submission | IdempotencyConflict | None]:
        """:meth:`replay` of each ``(owner_hash, key, fingerprint)`` in one read transaction; the
        conflict is returned, not raised (one key's conflict is no other's), and None (no key)
        gives None."""
        out: list[Submission | IdempotencyConflict | None] = []
        if all(item is None for item in keys):
            return [None] * len(keys)
        with self.reading_rows() as conn:
            for item in keys:
                try:
                    out.append(None if item is None else self._replay_in(conn, *item))
                except IdempotencyConflict as conflict:
                    out.append(conflict)
        return out

    def _replay_in(self, conn: Connection, owner_hash: str, key: str, fingerprint: str) -> Submission | None:
        # driver SQL: SQLAlchemy's statement handling cost more than the query
        row = self._selects["key"].first(conn, owner_hash=owner_hash, key=key)
        if row is None:
            return None
        if row.fingerprint != fingerprint:
            raise IdempotencyConflict(key)
        if row.sweep_id:
            ids = conn.scalars(select(Job.id).where(Job.sweep_id == row.sweep_id).order_by(Job.sweep_index)).all()
            return Submission(created=False, job_ids=list(ids), sweep_id=row.sweep_id)
        return Submission(created=False, job_ids=[row.job_id])

    # --- reads -----------------------------------------------------------------------------

    def get_job(self, job_id: str, owner_hash: str | None = None) -> Job:
        with self.reading() as s:
            query = select(Job).options(selectinload(Job.stages)).where(Job.id == job_id)
            if owner_hash is not None:
                query = query.where(Job.owner_hash == owner_hash)
            job = s.scalars(query).first()
            if job is None:
                raise NotFound(job_id)
            return job

    def get_job_record(self, job_id: str, owner_hash: str | None = None) -> SimpleNamespace:
        """``get_job``'s job as a plain record (every column attribute, ``stages`` in position
        order), read with two SELECTs as driver SQL (:class:`_Select`): what an idempotent
        retry answers with, at a sixth of the ORM's cost (its identity map, instrumented
        attributes and selectin loading) and a third of SQLAlchemy Core's (its statement
        handling, and decoding the config and stage specs, which the answer never shows)."""
        selects = self._selects
        with self.reading_rows() as conn:
            if owner_hash is None:
                job = selects["job"].first(conn, id=job_id)
            else:
                job = selects["owned job"].first(conn, id=job_id, owner_hash=owner_hash)
            if job is None:
                raise NotFound(job_id)
            job.stages = selects["stages"].all(conn, job_id=job_id)
        return job

    @cached_property
    def _selects(self) -> dict[str, _Select]:
        """The Idempotency-Key lookup's and the retry read-back's SELECTs, compiled once for the
        store's dialect."""
        dialect = self.engine.dialect
        return {
            "key": _Select(IdempotencyKey, ("owner_hash", "key"), dialect),
            "job": _Select(Job, ("id",), dialect),
            "owned job": _Select(Job, ("id", "owner_hash"), dialect),
            "stages": _Select(Stage, ("job_id",), dialect, order_by="position"),
        }

    def list_jobs(
        self, owner_hash: str, state: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[Job], int]:
        with self.reading() as s:
            where = [Job.owner_hash == owner_hash]
            if state:
                where.append(Job.state == state)
            total = s.scalar(select(func.count()).select_from(Job).where(*where)) or 0
            rows = s.scalars(
                select(Job)
                .options(selectinload(Job.stages))
                .where(*where)
                .order_by(Job.created_at.desc(), Job.id)
                .limit(limit)
                .offset(offset)
            ).all()
            return list(rows), int(total)

    def get_sweep(self, sweep_id: str, owner_hash: str) -> Sweep:
        with self.reading() as s:
            sweep = s.scalars(
                select(Sweep)
                .options(selectinload(Sweep.jobs).selectinload(Job.stages))
                .where(Sweep.id == sweep_id, Sweep.owner_hash == owner_hash)
            ).first()
            if sweep is None:
                raise NotFound(sweep_id)
            return sweep

    # --- cancellation ----------------------------------------------------------------------

    def cancel(self, job_id: str, owner_hash: str | None, reason: str) -> list[str]:
        """Cancel a queued or running job; returns the Celery task ids to revoke."""
        with self.session() as s:
            query = select(Job).where(Job.id == job_id)
            if owner_hash is not None:
                query = query.where(Job.owner_hash == owner_hash)
            job = s.scalars(query.with_for_update()).first()
            if job is None:
                raise NotFound(job_id)
            if job.state in TERMINAL:
                raise Conflict(f"job is already {job.state}")
            return _cancel_in(job, reason)

    def cancel_sweep(self, sweep_id: str, owner_hash: str, reason: str) -> tuple[list[str], list[str]]:
        """Cancel every active job of a sweep; returns (cancelled job ids, task ids to revoke).
        A sweep whose jobs have all ended is a Conflict."""
        with self.session() as s:
            sweep = s.scalars(select(Sweep).where(Sweep.id == sweep_id, Sweep.owner_hash == owner_hash)).first()
            if sweep is None:
                raise NotFound(sweep_id)
            jobs = s.scalars(select(Job).where(Job.sweep_id == sweep_id).with_for_update()).all()
            active = [job for job in jobs if job.state not in TERMINAL]
            if not active:
                raise Conflict("every job of the sweep has already ended")
            task_ids: list[str] = []
            for job in active:
                task_ids += _cancel_in(job, reason)
            return [job.id for job in active], task_ids


def _cancel_in(job: Job, reason: str) -> list[str]:
    now = utcnow()
    job.state, job.reason, job.finished_at = JobState.cancelled.value, reason, now
    task_ids = []
    for stage in job.stages:
        if stage.state in (StageState.pending.value, StageState.running.value):
            stage.state, stage.finished_at = StageState.cancelled.value, now
        if stage.task_id:
            task_ids.append(stage.task_id)
    return task_ids
