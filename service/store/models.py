"""The job database's tables: sweeps, jobs, their stages, idempotency keys, stage leases, logs.

Job state machine::

    queued -> running -> succeeded | failed | cancelled      (queued -> failed|cancelled too)

Terminal states are final.  A stage row goes pending -> running -> succeeded | failed and
counts its ``attempts``: every start after taking the stage lock is one attempt, so a stage
that kills its process again and again is stopped at ``stage_max_attempts``.
"""

from __future__ import annotations

import datetime as dt
from enum import Enum
from typing import Any

from sqlalchemy import JSON, DateTime, ForeignKey, Integer, String, Text, TypeDecorator, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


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
    plan_meta: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # pipelines.graph.Plan.meta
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
    # set once the job's MLflow runs were ended after it reached a terminal state
    mlflow_closed_at: Mapped[dt.datetime | None]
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


