"""Submissions (atomic, idempotent), reads, and cancellation of jobs and sweeps."""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import selectinload

from service.store.base import StoreBase
from service.store.models import TERMINAL, IdempotencyKey, Job, JobState, Stage, StageState, Sweep, utcnow
from service.store.values import Conflict, IdempotencyConflict, NewJob, NotFound, Submission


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
                        plan_meta=new.plan_meta,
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
