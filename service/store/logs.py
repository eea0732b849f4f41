"""A job's log lines (stage logs, secrets already redacted by the writer)."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select

from service.store.base import StoreBase
from service.store.models import LogLine, utcnow


class LogsMixin(StoreBase):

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
