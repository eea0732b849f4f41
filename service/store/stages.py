"""Stage execution bookkeeping: starting, finishing and failing stages under leases.

A stage runs under a lease on its key (``stage_locks``): never two copies of one stage at
once, across jobs, processes and hosts.  The holder renews it from a heartbeat; a lease of
a dead holder expires (or, on the same host, is taken over at once when its process is
gone: :meth:`StagesMixin.lock_holder`).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Any

from sqlalchemy import delete, select, update
from sqlalchemy.exc import IntegrityError

from service.store.base import StoreBase
from service.store.models import ACTIVE, TERMINAL, Job, JobState, Stage, StageLock, StageState, Sweep, utcnow
from service.store.values import NotFound, StartDecision


class StagesMixin(StoreBase):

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

    def record_progress(self, job_id: str, name: str, figures: dict[str, Any]) -> None:
        """A running stage's latest step/ETA (its outputs until it finishes, which replace them)."""
        with self.session() as s:
            s.execute(update(Stage).where(Stage.job_id == job_id, Stage.name == name, Stage.state == StageState.running.value)
                      .values(outputs={"progress": figures}))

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


    def lock_owner(self, key: str) -> tuple[str, dt.datetime] | None:
        """Who holds the lease on ``key`` and until when (None: nobody)."""
        with self.reading() as s:
            row = s.get(StageLock, key)
            return None if row is None else (row.owner, row.expires_at)

    def break_lock(self, key: str, owner: str) -> bool:
        """Drop a lease whose holder is known to be dead (its process is gone)."""
        with self.session() as s:
            return s.execute(delete(StageLock).where(StageLock.key == key, StageLock.owner == owner)).rowcount == 1

    # --- the embedded executor's view ------------------------------------------------------

    def ready_stages(self, limit: int = 200) -> list[tuple[str, str, str, str, int]]:
        """Stages of active jobs whose inputs all succeeded and that have not (``pending``) or
        not yet successfully (``running``: its process may have died) finished, oldest job
        first: ``(job_id, stage, key, state, round)``."""
        with self.reading() as s:
            jobs = s.scalars(select(Job).where(Job.state.in_(ACTIVE)).order_by(Job.created_at, Job.id).limit(limit)).all()
            out = []
            for job in jobs:
                done = {st.name for st in job.stages if st.state == StageState.succeeded.value}
                for st in job.stages:
                    if st.state in (StageState.pending.value, StageState.running.value) and set(st.deps) <= done:
                        out.append((job.id, st.name, st.key, st.state, job.round))
            return out

    def finished_unfinalized(self) -> list[tuple[str, int]]:
        """Active jobs whose every stage succeeded: what is left is finalizing them."""
        with self.reading() as s:
            jobs = s.scalars(select(Job).where(Job.state.in_(ACTIVE))).all()
            return [(j.id, j.round) for j in jobs
                    if j.stages and all(st.state == StageState.succeeded.value for st in j.stages)]

    def unclosed_runs(self) -> list[str]:
        """Ended jobs whose MLflow parent run was not yet ended (cancelled, failed elsewhere)."""
        with self.reading() as s:
            return list(s.scalars(select(Job.id).where(Job.state.in_(TERMINAL), Job.mlflow_parent_run_id.is_not(None),
                                                      Job.mlflow_closed_at.is_(None))).all())

    def mark_closed(self, job_id: str) -> None:
        with self.session() as s:
            s.execute(update(Job).where(Job.id == job_id).values(mlflow_closed_at=utcnow()))

    def stage_outputs(self, job_id: str) -> dict[str, dict[str, Any]]:
        with self.reading() as s:
            rows = s.execute(select(Stage.name, Stage.outputs).where(Stage.job_id == job_id)).all()
            return {name: dict(outputs or {}) for name, outputs in rows}
