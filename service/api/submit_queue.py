"""The submission queue: first come, first served, stored in batches (a group commit).

Each submission (``POST /jobs``, ``POST /sweeps``) joins the queue on the event loop, its
plan already asked for (``ticket``: the plan server's future, or None when it is planned
in the queue's thread), and waits for its outcome.  A writer waits (on the loop) for the
first waiting submission's plan, then takes it and every submission after it whose plan
is ready too (up to ``MAX_BATCH``), and hands that batch to one call of ``store_batch`` in a
worker thread, which stores them in order in one transaction and returns one outcome per
submission (its answer, or the exception its request raises).  Submissions that arrive
meanwhile form the next batch, while the plan server goes on planning them: a batch never
waits for a plan that is still being made behind it.  So under load the store's
transaction and commit, the thread hand-off and the key lookups' read are paid once a
batch instead of once a submission; alone, a submission is a batch of one, as before.

On SQLite there is one writer (one write lock anyway); on a server database a few, whose
round trips overlap.  The per-submission rules are ``store_batch``'s: a refusal of one
submission (a bad request, a conflicting Idempotency-Key) is that submission's answer and
never changes another's.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import anyio


class SubmitQueue:
    MAX_BATCH = 64  # submissions in one transaction at most: the write lock is held for one batch
    # seconds a writer waits on the loop for the first submission's plan; past it the batch
    # goes on to the thread, where the planner's own timeout and fallback apply
    PLAN_WAIT = 1.0

    def __init__(self, store_batch: Callable[[list[Any]], list[Any]], writers: int = 1):
        self._store_batch = store_batch
        self._writers = writers
        self._limiter = anyio.CapacityLimiter(writers)  # its own threads: never waiting behind the read routes'
        self._waiting: deque[tuple[Any, asyncio.Future]] = deque()
        self._active = 0  # writers running
        self._tasks: set[asyncio.Task] = set()  # (the loop keeps only weak references to its tasks)

    async def put(self, item: Any) -> Any:
        """Queue ``item`` and wait for its outcome (raised when it is an exception)."""
        loop = asyncio.get_running_loop()
        outcome = loop.create_future()
        self._waiting.append((item, outcome))
        if self._active < self._writers:
            self._active += 1
            task = loop.create_task(self._write())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        result = await outcome
        if isinstance(result, BaseException):
            raise result
        return result

    async def _write(self) -> None:
        """Store batches while submissions wait; the writer ends when none is left (its count
        goes down in the same step as that check, so a submission queued after it starts another)."""
        try:
            while self._waiting:
                await self._planned(self._waiting[0][0].ticket)
                batch = self._take()
                if not batch:  # another writer took them meanwhile
                    continue
                try:
                    results = await anyio.to_thread.run_sync(self._store_batch, [item for item, _ in batch],
                                                             limiter=self._limiter)
                except Exception as exc:  # noqa: BLE001 - the whole batch failed: each request raises it
                    results = [exc] * len(batch)
                except BaseException:  # the loop is stopping: so do the batch's requests
                    for _, outcome in batch:
                        outcome.cancel()
                    raise
                for (_, outcome), result in zip(batch, results):
                    if not outcome.done():  # its request may have been cancelled
                        outcome.set_result(result)
        finally:
            self._active -= 1

    def _take(self) -> list[tuple[Any, asyncio.Future]]:
        """The first waiting submission and every one after it whose plan is ready."""
        batch = []
        while self._waiting and len(batch) < self.MAX_BATCH and (not batch or _ready(self._waiting[0][0].ticket)):
            batch.append(self._waiting.popleft())
        return batch

    async def _planned(self, ticket: Future | None) -> None:
        """Until ``ticket`` is done (at most ``PLAN_WAIT`` seconds), whatever its outcome: that
        is the planner's to read."""
        if _ready(ticket):
            return
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        ticket.add_done_callback(lambda _: loop.call_soon_threadsafe(done.set))
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(done.wait(), self.PLAN_WAIT)


def _ready(ticket: Future | None) -> bool:
    """Whether a submission's plan can be taken without waiting (None: it is made in the
    queue's thread)."""
    return ticket is None or ticket.done()
