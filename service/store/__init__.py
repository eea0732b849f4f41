"""Job records: what was asked, and where it is.  MLflow stays the record of what ran.

SQLite in the embedded mode, PostgreSQL in the stack.  Every state change is a conditional
``UPDATE ... WHERE state IN (...)`` so that concurrent writers (the API cancelling, two
workers racing on a redelivered task) cannot move a job backwards, and every store
operation retries a transient lock failure (:mod:`service.store.engine`).

- :mod:`~service.store.models`: the tables; :mod:`~service.store.values`: plain values, errors
- :mod:`~service.store.submissions`: submit (idempotent), read, cancel
- :mod:`~service.store.outbox`: publishing to a broker (stack mode)
- :mod:`~service.store.stages`: stage starts/ends and their leases
- :mod:`~service.store.logs`: job logs
"""

from __future__ import annotations

from service.store.engine import retry_when_locked
from service.store.logs import LogsMixin
from service.store.models import ACTIVE, TERMINAL, Job, JobState, LogLine, Stage, StageState, Sweep
from service.store.outbox import OutboxMixin
from service.store.stages import StagesMixin
from service.store.submissions import SubmissionsMixin
from service.store.values import (
    Conflict,
    IdempotencyConflict,
    NewJob,
    NewStage,
    NewSubmission,
    NotFound,
    StartDecision,
    Submission,
)


@retry_when_locked
class JobStore(SubmissionsMixin, OutboxMixin, StagesMixin, LogsMixin):
    """The one repository the API, the executor and the workers share."""


__all__ = ["ACTIVE", "TERMINAL", "Conflict", "IdempotencyConflict", "Job", "JobState", "JobStore", "LogLine",
           "NewJob", "NewStage", "NewSubmission", "NotFound", "Stage", "StageState", "StartDecision", "Submission", "Sweep"]
