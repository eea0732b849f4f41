"""The outbox: jobs committed but not yet published to the Celery broker (stack mode).

A submission commits its job row first; the API's dispatch loop then claims it (a lease in
the row, so API replicas never publish a job twice) and marks it dispatched.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select, update

from service.store.base import StoreBase
from service.store.models import ACTIVE, Job, Stage, utcnow


class OutboxMixin(StoreBase):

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

