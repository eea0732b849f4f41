"""Job records: what was asked, and where it is.  MLflow stays the record of what ran.

SQLAlchemy 2 models plus a small repository (``JobStore``) that the API and the workers
share.  SQLite in the embedded mode, PostgreSQL in the stack; every state change is a
conditional ``UPDATE ... WHERE state IN (...)`` so that concurrent writers (the API
cancelling, two workers racing on a redelivered task) cannot move a job backwards.

Job state machine::

    queued -> running -> succeeded | failed | cancelled      (queued -> failed|cancelled too)

Terminal states are final.  A stage row goes pending -> running -> succeeded | failed and
counts its ``attempts``: every start after taking the stage lock is one attempt, so a task
that kills its worker again and again is stopped at ``stage_max_attempts``.
"""

from __future__ import annotations

import datetime as dt
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    ForeignKey,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    create_engine,
    delete,
    event,
    func,
    select,
    update,
)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship, selectinload, sessionmaker


class JobState(str, Enum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


class StageState(str, Enum):
    pending = "pending"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


TERMINAL = (JobState.succeeded.value, JobState.failed.value, JobState.cancelled.value)
ACTIVE = (JobState.queued.value, JobState.running.value)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator):
    """Stored naive in UTC (SQLite keeps no zone), returned aware."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(dt.timezone.utc).replace(tzinfo=None)
        return value

    def process_result_value(self, value, dialect):
        return None if value is None else value.replace(tzinfo=dt.timezone.utc)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, dt.datetime: UTCDateTime}


class Sweep(Base):
    __tablename__ = "sweeps"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    owner_hash: Mapped[str] = mapped_column(String(64), index=True)
    owner_name: Mapped[str] = mapped_column(String(64))
    request: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    mlflow_run_id: Mapped[str | None] = mapped_column(String(64))
    jobs: Mapped[list[Job]] = relationship(back_populates="sweep", order_by="Job.sweep_index")


class Job(Base):
    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    owner_hash: Mapped[str] = mapped_column(String(64), index=True)
    owner_name: Mapped[str] = mapped_column(String(64))
    name: Mapped[str | None] = mapped_column(String(200))
    sweep_id: Mapped[str | None] = mapped_column(ForeignKey("sweeps.id"), index=True)
    sweep_index: Mapped[int | None]
    state: Mapped[str] = mapped_column(String(16), index=True, default=JobState.queued.value)
    reason: Mapped[str | None] = mapped_column(Text)
    request: Mapped[dict[str, Any]]  # what the caller sent (normalised)
    overrides: Mapped[list[Any]]  # the Hydra overrides composed
    config: Mapped[dict[str, Any]]  # the resolved config
    round: Mapped[int] = mapped_column(Integer, default=0)  # bumped on each re-dispatch
    dispatched_at: Mapped[dt.datetime | None]
    dispatch_claim_until: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    heartbeat_at: Mapped[dt.datetime | None]
    mlflow_parent_run_id: Mapped[str | None] = mapped_column(String(64))
    mlflow_experiment_id: Mapped[str | None] = mapped_column(String(64))
    results: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    stages: Mapped[list[Stage]] = relationship(
        back_populates="job", order_by="Stage.position", cascade="all, delete-orphan"
    )
    sweep: Mapped[Sweep | None] = relationship(back_populates="jobs")


class Stage(Base):
    __tablename__ = "stages"
    __table_args__ = (UniqueConstraint("job_id", "name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    position: Mapped[int]
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(64))
    key: Mapped[str] = mapped_column(String(128), index=True)
    deps: Mapped[list[Any]]
    spec: Mapped[dict[str, Any]]
    state: Mapped[str] = mapped_column(String(16), default=StageState.pending.value)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    outputs: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    mlflow_run_id: Mapped[str | None] = mapped_column(String(64))
    error: Mapped[str | None] = mapped_column(Text)
    task_id: Mapped[str | None] = mapped_column(String(200))
    job: Mapped[Job] = relationship(back_populates="stages")


class IdempotencyKey(Base):
    __tablename__ = "idempotency_keys"
    owner_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    key: Mapped[str] = mapped_column(String(255), primary_key=True)
    fingerprint: Mapped[str] = mapped_column(String(64))
    job_id: Mapped[str | None] = mapped_column(String(36))
    sweep_id: Mapped[str | None] = mapped_column(String(36))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class StageLock(Base):
    """One row per stage key being executed: never two copies of one stage at once."""

    __tablename__ = "stage_locks"
    key: Mapped[str] = mapped_column(String(128), primary_key=True)
    owner: Mapped[str] = mapped_column(String(200))
    expires_at: Mapped[dt.datetime]


class LogLine(Base):
    __tablename__ = "job_logs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(String(36), index=True)
    stage: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    line: Mapped[str] = mapped_column(Text)


# --- plain values crossing the repository boundary ---------------------------------------


@dataclass
class NewStage:
    name: str
    kind: str
    key: str
    deps: list[str]
    spec: dict[str, Any]


@dataclass
class NewJob:
    request: dict[str, Any]
    overrides: list[str]
    config: dict[str, Any]
    stages: list[NewStage]
    name: str | None = None


@dataclass
class Submission:
    created: bool
    job_ids: list[str]
    sweep_id: str | None = None


@dataclass
class StartDecision:
    """What a stage task does next: run | done | wait | stale | skip | give_up."""

    action: str
    reason: str = ""
    outputs: dict[str, Any] | None = None
    attempt: int = 0
    inputs: dict[str, dict[str, Any]] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with a different request."""


class NotFound(Exception):
    pass


class Conflict(Exception):
    pass


# --- the repository ------------------------------------------------------------------------


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):  # WAL: the API reads while a worker writes
            dbapi_conn.isolation_level = None  # we emit BEGIN ourselves, below
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")  # WAL: durable at checkpoints, never corrupt
            cur.execute("PRAGMA busy_timeout=30000")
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


class JobStore:
    def __init__(self, url: str):
        self.engine = make_engine(url)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._read_sessions = sessionmaker(self.engine.execution_options(moenerf_read_only=True), expire_on_commit=False)

    def create_schema(self) -> None:
        # API and workers start at once in the stack: a concurrent CREATE TABLE may lose the race.
        for attempt in range(5):
            try:
                Base.metadata.create_all(self.engine)
                return
            except (IntegrityError, ProgrammingError, OperationalError):
                if attempt == 4:
                    raise
                import time

                time.sleep(0.5 * (attempt + 1))

    def dispose(self) -> None:
        self.engine.dispose()

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self._sessions() as session, session.begin():
            yield session

    @contextmanager
    def reading(self) -> Iterator[Session]:
        """A transaction that only reads (on SQLite: never waits for a writer)."""
        with self._read_sessions() as session, session.begin():
            yield session

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(select(1))

    # --- submission ----------------------------------------------------------------------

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
        """Persist one job (or a sweep of jobs) atomically; a known Idempotency-Key replays."""
        if idempotency_key:
            existing = self.replay(owner_hash, idempotency_key, fingerprint)
            if existing is not None:
                return existing
        sweep_id = str(uuid.uuid4()) if sweep_request is not None else None
        job_ids = [str(uuid.uuid4()) for _ in jobs]
        try:
            with self.session() as s:
                if sweep_id:
                    s.add(Sweep(id=sweep_id, owner_hash=owner_hash, owner_name=owner_name, request=sweep_request))
                    s.flush()
                for index, (job_id, new) in enumerate(zip(job_ids, jobs)):
                    job = Job(
                        id=job_id,
                        owner_hash=owner_hash,
                        owner_name=owner_name,
                        name=new.name,
                        sweep_id=sweep_id,
                        sweep_index=index if sweep_id else None,
                        state=JobState.queued.value,
                        request=new.request,
                        overrides=list(new.overrides),
                        config=new.config,
                        round=0,
                        created_at=utcnow(),
                    )
                    job.stages = [
                        Stage(position=i, name=st.name, kind=st.kind, key=st.key, deps=list(st.deps), spec=st.spec)
                        for i, st in enumerate(new.stages)
                    ]
                    s.add(job)
                if idempotency_key:
                    s.add(
                        IdempotencyKey(
                            owner_hash=owner_hash,
                            key=idempotency_key,
                            fingerprint=fingerprint,
                            job_id=None if sweep_id else job_ids[0],
                            sweep_id=sweep_id,
                        )
                    )
        except IntegrityError:
            # A concurrent retry with the same key committed first: return its job.
            if idempotency_key:
                existing = self.replay(owner_hash, idempotency_key, fingerprint)
                if existing is not None:
                    return existing
            raise
        return Submission(created=True, job_ids=job_ids, sweep_id=sweep_id)

    def replay(self, owner_hash: str, key: str, fingerprint: str) -> Submission | None:
        """The earlier submission under this Idempotency-Key, if any (IdempotencyConflict when
        the key came with another request)."""
        with self.reading() as s:
            row = s.get(IdempotencyKey, (owner_hash, key))
            if row is None:
                return None
            if row.fingerprint != fingerprint:
                raise IdempotencyConflict(key)
            if row.sweep_id:
                ids = s.scalars(select(Job.id).where(Job.sweep_id == row.sweep_id).order_by(Job.sweep_index)).all()
                return Submission(created=False, job_ids=list(ids), sweep_id=row.sweep_id)
            return Submission(created=False, job_ids=[row.job_id])

    # --- reads ---------------------------------------------------------------------------

    def get_job(self, job_id: str, owner_hash: str | None = None) -> Job:
        with self.reading() as s:
            query = select(Job).options(selectinload(Job.stages)).where(Job.id == job_id)
            if owner_hash is not None:
                query = query.where(Job.owner_hash == owner_hash)
            job = s.scalars(query).first()
            if job is None:
                raise NotFound(job_id)
            return job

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

    def count_jobs(self) -> int:
        with self.reading() as s:
            return int(s.scalar(select(func.count()).select_from(Job)) or 0)

    # --- dispatch bookkeeping (outbox) ----------------------------------------------------

    def claim_undispatched(self, limit: int = 50, lease_seconds: float = 30.0) -> list[tuple[str, int]]:
        """Jobs committed but not yet published to the broker, claimed for ``lease_seconds``."""
        now = utcnow()
        with self.session() as s:
            candidates = s.execute(
                select(Job.id, Job.round)
                .where(Job.dispatched_at.is_(None), Job.state.in_(ACTIVE))
                .where((Job.dispatch_claim_until.is_(None)) | (Job.dispatch_claim_until < now))
                .order_by(Job.created_at)
                .limit(limit)
            ).all()
        claimed = []
        for job_id, round_ in candidates:
            with self.session() as s:
                result = s.execute(
                    update(Job)
                    .where(Job.id == job_id, Job.dispatched_at.is_(None))
                    .where((Job.dispatch_claim_until.is_(None)) | (Job.dispatch_claim_until < now))
                    .values(dispatch_claim_until=now + dt.timedelta(seconds=lease_seconds))
                )
                if result.rowcount == 1:
                    claimed.append((job_id, round_))
        return claimed

    def mark_dispatched(self, job_id: str, round_: int, task_ids: dict[str, str]) -> None:
        with self.session() as s:
            s.execute(
                update(Job).where(Job.id == job_id, Job.round == round_).values(dispatched_at=utcnow())
            )
            for name, task_id in task_ids.items():
                s.execute(update(Stage).where(Stage.job_id == job_id, Stage.name == name).values(task_id=task_id))

    def release_claim(self, job_id: str) -> None:
        with self.session() as s:
            s.execute(update(Job).where(Job.id == job_id).values(dispatch_claim_until=None))

    def redispatch_active(self) -> list[str]:
        """Bump the round of every active job and queue it for dispatch again.

        For brokers that lose in-flight messages (the embedded SQLite one): tasks of older
        rounds are dropped as stale, finished stages are skipped, a stage that was running
        resumes from its checkpoint.
        """
        with self.session() as s:
            ids = s.scalars(select(Job.id).where(Job.state.in_(ACTIVE))).all()
            for job_id in ids:
                s.execute(
                    update(Job)
                    .where(Job.id == job_id)
                    .values(round=Job.round + 1, dispatched_at=None, dispatch_claim_until=None)
                )
            return list(ids)

    # --- stage execution (called by workers) --------------------------------------------

    def start_stage(self, job_id: str, name: str, round_: int, max_attempts: int) -> StartDecision:
        now = utcnow()
        with self.session() as s:
            job = s.get(Job, job_id, with_for_update=True)
            if job is None:
                return StartDecision("skip", reason="job not found")
            if job.round != round_:
                return StartDecision("stale", reason=f"round {round_} superseded by {job.round}")
            if job.state in TERMINAL:
                return StartDecision("skip", reason=f"job is {job.state}")
            stage = s.scalars(select(Stage).where(Stage.job_id == job_id, Stage.name == name)).one()
            if stage.state == StageState.succeeded.value:
                return StartDecision("done", outputs=stage.outputs or {})
            by_name = {st.name: st for st in job.stages}
            missing = [d for d in stage.deps if by_name[d].state != StageState.succeeded.value]
            if missing:
                # Only a duplicate delivery gets here before its inputs finished: wait for them.
                return StartDecision("wait", reason=f"inputs not finished: {', '.join(missing)}")
            stage.attempts += 1
            if stage.attempts > max_attempts:
                reason = f"stage {name} started {stage.attempts - 1} times without finishing (worker lost each time)"
                stage.state, stage.error, stage.finished_at = StageState.failed.value, reason, now
                job.state, job.reason, job.finished_at = JobState.failed.value, reason, now
                return StartDecision("give_up", reason=reason)
            stage.state, stage.started_at, stage.error = StageState.running.value, now, None
            if job.state == JobState.queued.value:
                job.state = JobState.running.value
            job.started_at = job.started_at or now
            job.heartbeat_at = now
            inputs = {d: dict(by_name[d].outputs or {}) for d in stage.deps}
            return StartDecision("run", attempt=stage.attempts, inputs=inputs, spec=dict(stage.spec))

    def finish_stage(self, job_id: str, name: str, outputs: dict[str, Any], mlflow_run_id: str | None) -> None:
        with self.session() as s:
            s.execute(
                update(Stage)
                .where(Stage.job_id == job_id, Stage.name == name)
                .values(
                    state=StageState.succeeded.value,
                    outputs=outputs,
                    mlflow_run_id=mlflow_run_id,
                    finished_at=utcnow(),
                    error=None,
                )
            )
            s.execute(update(Job).where(Job.id == job_id).values(heartbeat_at=utcnow()))

    def fail_stage(self, job_id: str, name: str, reason: str) -> None:
        with self.session() as s:
            s.execute(
                update(Stage)
                .where(Stage.job_id == job_id, Stage.name == name, Stage.state != StageState.succeeded.value)
                .values(state=StageState.failed.value, error=reason, finished_at=utcnow())
            )
        self.fail_job(job_id, f"stage {name} failed: {reason}")

    def fail_job(self, job_id: str, reason: str) -> bool:
        with self.session() as s:
            result = s.execute(
                update(Job)
                .where(Job.id == job_id, Job.state.in_(ACTIVE))
                .values(state=JobState.failed.value, reason=reason, finished_at=utcnow())
            )
            return result.rowcount == 1

    def finalize(self, job_id: str, round_: int, results: dict[str, Any] | None) -> str:
        """Mark the job succeeded when every stage did; returns the job's state afterwards."""
        with self.session() as s:
            job = s.get(Job, job_id, with_for_update=True)
            if job is None:
                raise NotFound(job_id)
            if job.round != round_ or job.state in TERMINAL:
                return job.state
            unfinished = [st.name for st in job.stages if st.state != StageState.succeeded.value]
            now = utcnow()
            if unfinished:
                job.state, job.finished_at = JobState.failed.value, now
                job.reason = f"pipeline ended with unfinished stages: {', '.join(unfinished)}"
            else:
                job.state, job.finished_at, job.results = JobState.succeeded.value, now, results
            return job.state

    def set_parent_run(self, job_id: str, run_id: str, experiment_id: str | None) -> str:
        """Record the job's MLflow parent run once; returns the one that won."""
        with self.session() as s:
            s.execute(
                update(Job)
                .where(Job.id == job_id, Job.mlflow_parent_run_id.is_(None))
                .values(mlflow_parent_run_id=run_id, mlflow_experiment_id=experiment_id)
            )
            return s.scalar(select(Job.mlflow_parent_run_id).where(Job.id == job_id)) or run_id

    def set_sweep_run(self, sweep_id: str, run_id: str) -> str:
        """Record the sweep's MLflow run once; returns the one that won."""
        with self.session() as s:
            s.execute(update(Sweep).where(Sweep.id == sweep_id, Sweep.mlflow_run_id.is_(None)).values(mlflow_run_id=run_id))
            return s.scalar(select(Sweep.mlflow_run_id).where(Sweep.id == sweep_id)) or run_id

    def sweep_run(self, sweep_id: str) -> tuple[str | None, list[str]]:
        """The sweep's MLflow run id and its jobs' states."""
        with self.reading() as s:
            run_id = s.scalar(select(Sweep.mlflow_run_id).where(Sweep.id == sweep_id))
            states = s.scalars(select(Job.state).where(Job.sweep_id == sweep_id)).all()
            return run_id, list(states)

    def touch(self, job_id: str) -> None:
        with self.session() as s:
            s.execute(update(Job).where(Job.id == job_id).values(heartbeat_at=utcnow()))

    def stages_done(self, job_id: str, names: Sequence[str]) -> bool:
        with self.reading() as s:
            states = s.scalars(select(Stage.state).where(Stage.job_id == job_id, Stage.name.in_(list(names)))).all()
            return len(states) == len(set(names)) and all(st == StageState.succeeded.value for st in states)

    def job_state(self, job_id: str) -> str | None:
        with self.reading() as s:
            return s.scalar(select(Job.state).where(Job.id == job_id))

    # --- cancellation ----------------------------------------------------------------------

    def cancel(self, job_id: str, owner_hash: str, reason: str) -> list[str]:
        """Cancel a queued or running job; returns the Celery task ids to revoke."""
        now = utcnow()
        with self.session() as s:
            job = s.scalars(
                select(Job).where(Job.id == job_id, Job.owner_hash == owner_hash).with_for_update()
            ).first()
            if job is None:
                raise NotFound(job_id)
            if job.state in TERMINAL:
                raise Conflict(f"job is already {job.state}")
            job.state, job.reason, job.finished_at = JobState.cancelled.value, reason, now
            task_ids = []
            for stage in job.stages:
                if stage.state in (StageState.pending.value, StageState.running.value):
                    stage.state, stage.finished_at = StageState.cancelled.value, now
                if stage.task_id:
                    task_ids.append(stage.task_id)
            return task_ids

    # --- stage locks -----------------------------------------------------------------------

    def acquire_lock(self, key: str, owner: str, ttl: float) -> bool:
        now = utcnow()
        expires = now + dt.timedelta(seconds=ttl)
        try:
            with self.session() as s:
                s.add(StageLock(key=key, owner=owner, expires_at=expires))
            return True
        except IntegrityError:
            pass
        with self.session() as s:
            result = s.execute(
                update(StageLock)
                .where(StageLock.key == key)
                .where((StageLock.expires_at < now) | (StageLock.owner == owner))
                .values(owner=owner, expires_at=expires)
            )
            return result.rowcount == 1

    def renew_lock(self, key: str, owner: str, ttl: float) -> bool:
        with self.session() as s:
            result = s.execute(
                update(StageLock)
                .where(StageLock.key == key, StageLock.owner == owner)
                .values(expires_at=utcnow() + dt.timedelta(seconds=ttl))
            )
            return result.rowcount == 1

    def release_lock(self, key: str, owner: str) -> None:
        with self.session() as s:
            s.execute(delete(StageLock).where(StageLock.key == key, StageLock.owner == owner))

    # --- logs ------------------------------------------------------------------------------

    def append_logs(self, job_id: str, stage: str | None, lines: Sequence[str]) -> None:
        if not lines:
            return
        with self.session() as s:
            now = utcnow()
            s.add_all(LogLine(job_id=job_id, stage=stage, created_at=now, line=line) for line in lines)

    def tail_logs(self, job_id: str, lines: int) -> list[LogLine]:
        with self.reading() as s:
            rows = s.scalars(
                select(LogLine).where(LogLine.job_id == job_id).order_by(LogLine.id.desc()).limit(lines)
            ).all()
            return list(reversed(rows))
