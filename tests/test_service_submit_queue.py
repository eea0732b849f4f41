"""The submission queue's batches (service.api.submit_queue, ``JobStore.submit_many``): several
submissions stored in one transaction keep every per-submission rule.

- the store: one commit for the batch; each submission created, replayed (an earlier key, or
  one earlier in the same batch) or refused (a key used with another request, a row the
  database refuses) on its own, the refused one's rows rolled back; a transient lock failure
  retries the whole batch, which is stored once;
- the queue: first come first served, a batch is the head and the ready plans after it (never
  one still being made), an error of the whole batch reaches each of its requests;
- over HTTP: a batch with a bad request, a conflicting key, a retry and a sweep among good
  submissions gives each its own answer, and the jobs are stored in the order they came.
"""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from types import SimpleNamespace

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.exc import IntegrityError, OperationalError

from service.api.submit_queue import SubmitQueue
from service.app import create_app
from service.auth import token_hash
from service.settings import Settings
from service.store import IdempotencyConflict, JobStore, NewJob, NewStage, NewSubmission, Submission
from service.testing import FakePlanner

TOKEN = "alice-token-0123456789"
OWNER = "o" * 64


def _job(name: str, stage_names: tuple[str, ...] = ("scene", "train")) -> NewJob:
    return NewJob(request={"name": name}, overrides=[f"name={name}"], config={"name": name}, name=name,
                  stages=[NewStage(name=s, kind="scene", key=f"{name}-{s}", deps=[], spec={"name": s})
                          for s in stage_names])


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.services)])
def store(request, tmp_path):
    """A fresh store on SQLite, and on a throwaway PostgreSQL database (``services``: its
    savepoints after a failed statement are what the batch relies on)."""
    with contextlib.ExitStack() as stack:
        if request.param == "sqlite":
            url = f"sqlite:///{tmp_path / 'jobs.sqlite'}"
        else:
            from service.testing import pg_database, services_available

            missing = services_available()
            if missing:
                pytest.skip(missing)
            url = stack.enter_context(pg_database("moenerf_test"))
        store = JobStore(url)
        store.create_schema()
        yield store
        store.dispose()


def _in_order(store: JobStore, owner_hash: str = OWNER, attribute: str = "name") -> list[str]:
    rows, _ = store.list_jobs(owner_hash, limit=200)
    return [getattr(job, attribute) for job in sorted(rows, key=lambda job: (job.created_at, job.sweep_index or 0))]


def test_a_batch_is_one_commit_and_each_submission_gets_its_own_outcome(store):
    earlier = store.submit(owner_hash=OWNER, owner_name="alice", jobs=[_job("earlier")], idempotency_key="used",
                           fingerprint="f-used")
    commits = []
    event.listen(store.engine, "commit", lambda conn: commits.append(1))
    batch = [
        NewSubmission(OWNER, "alice", [_job("a")], "ka", "fa"),
        NewSubmission(OWNER, "alice", [_job("b")], "used", "another request"),  # the earlier key, another body
        NewSubmission(OWNER, "alice", [_job("bad", ("scene", "scene"))], "kbad", "fbad"),  # two stages, one name
        NewSubmission(OWNER, "alice", [_job("a, retried")], "ka", "fa"),  # the key of the first in this batch
        NewSubmission(OWNER, "alice", [_job("c")], "ka", "changed"),  # that key with another body
        NewSubmission(OWNER, "alice", [_job("d")]),  # no key
        NewSubmission(OWNER, "alice", [_job("earlier, retried")], "used", "f-used"),
    ]
    out = store.submit_many(batch)
    assert len(commits) == 1
    assert isinstance(out[0], Submission) and out[0].created and out[0].jobs[0].name == "a"
    assert isinstance(out[1], IdempotencyConflict)
    assert isinstance(out[2], IntegrityError)
    assert isinstance(out[3], Submission) and not out[3].created and out[3].job_ids == out[0].job_ids
    assert isinstance(out[4], IdempotencyConflict)
    assert isinstance(out[5], Submission) and out[5].created
    assert isinstance(out[6], Submission) and not out[6].created and out[6].job_ids == earlier.job_ids
    # stored in the batch's order; the refused one left nothing behind, not even its key
    assert _in_order(store) == ["earlier", "a", "d"]
    assert [st.name for st in store.get_job(out[0].job_ids[0]).stages] == ["scene", "train"]
    assert store.replay(OWNER, "kbad", "fbad") is None
    again = store.submit(owner_hash=OWNER, owner_name="alice", jobs=[_job("bad, fixed")], idempotency_key="kbad",
                         fingerprint="fbad")
    assert again.created


def test_a_transient_lock_failure_retries_the_whole_batch_once_stored(store):
    failures = []

    def locked_once(conn):
        if not failures:
            failures.append(1)
            raise OperationalError("COMMIT", {}, sqlite3.OperationalError("database is locked"))

    event.listen(store.engine, "commit", locked_once)
    out = store.submit_many([NewSubmission(OWNER, "alice", [_job(name)], f"k-{name}", "f") for name in "xyz"])
    assert failures == [1]
    assert all(isinstance(o, Submission) and o.created for o in out)
    assert _in_order(store) == ["x", "y", "z"]
    # the retry stored each once: their keys replay the stored jobs
    assert [store.replay(OWNER, f"k-{name}", "f").job_ids for name in "xyz"] == [o.job_ids for o in out]


def test_the_queue_batches_the_head_and_the_ready_plans_after_it_in_order():
    def ticket(done: bool) -> Future:
        fut: Future = Future()
        if done:
            fut.set_result(None)
        return fut

    items = [SimpleNamespace(n=n, ticket=ticket(n != 3)) for n in range(1, 6)]
    items[4].ticket = None  # planned in the queue's thread: ready
    batches: list[list[int]] = []

    def store_batch(batch):
        batches.append([item.n for item in batch])
        return [item.n * 10 for item in batch]

    async def main():
        queue = SubmitQueue(store_batch)
        asyncio.get_running_loop().call_later(0.2, items[2].ticket.set_result, None)
        return await asyncio.gather(*(queue.put(item) for item in items))

    assert asyncio.run(main()) == [10, 20, 30, 40, 50]
    assert batches == [[1, 2], [3, 4, 5]]  # 3's plan was still being made: 1 and 2 did not wait for it


def test_an_error_of_the_whole_batch_reaches_each_of_its_requests():
    def store_batch(batch):
        raise OperationalError("BEGIN", {}, sqlite3.OperationalError("disk I/O error"))

    async def main():
        queue = SubmitQueue(store_batch)
        return await asyncio.gather(*(queue.put(SimpleNamespace(ticket=None)) for _ in range(3)),
                                    return_exceptions=True)

    assert [type(r) for r in asyncio.run(main())] == [OperationalError] * 3


class HeldPlanner(FakePlanner):
    """The fake planner, except that a job named "hold" waits for ``release`` (holding the
    queue's writer, so the submissions behind it form one batch)."""

    release = threading.Event()

    def plan_job(self, body):
        if body.get("name") == "hold":
            assert self.release.wait(10)
        return super().plan_job(body)


def test_a_batch_over_http_gives_each_submission_its_own_answer_in_order(tmp_path):
    settings = Settings(state_dir=tmp_path / "state", data_root=tmp_path / "data", api_tokens=f"alice:{TOKEN}")
    planner = HeldPlanner(settings)
    planner.release.clear()
    app = create_app(settings, planner=planner, embedded_worker=False)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(app) as client:
        store = app.state.store
        batches, stored_at_once = [], []
        queue = app.state.submit_queue
        store_batch, submit_many = queue._store_batch, store.submit_many
        queue._store_batch = lambda batch: batches.append(len(batch)) or store_batch(batch)
        store.submit_many = lambda subs: stored_at_once.append(len(subs)) or submit_many(subs)
        earlier = client.post("/jobs", json={"name": "earlier"}, headers={**auth, "Idempotency-Key": "used"}).json()
        sends = [
            ("/jobs", {"name": "hold"}, None),
            ("/jobs", {"name": "a"}, "ka"),
            ("/jobs", {"overrides": ["scene=bogus"], "name": "refused"}, "kr"),
            ("/jobs", {"name": "another body"}, "used"),
            ("/jobs", {"name": "a"}, "ka"),  # a's retry, before a is stored
            ("/sweeps", {"grid": {"seed": [1, 2]}, "name": "sweep"}, None),
            ("/jobs", {"name": "earlier"}, "used"),  # the earlier job's retry
            ("/jobs", {"name": "b"}, None),
        ]

        def send(path, body, key):
            return client.post(path, json=body, headers={**auth, **({"Idempotency-Key": key} if key else {})})

        with ThreadPoolExecutor(len(sends)) as pool:
            futures = []
            for path, body, key in sends:  # one after another: each is queued before the next is sent
                futures.append(pool.submit(send, path, body, key))
                time.sleep(0.15)
            planner.release.set()
            answers = [f.result(timeout=30) for f in futures]

        hold, a, refused, conflict, a_again, sweep, earlier_again, b = answers
        assert batches == [1, 1, 7]  # "earlier", "hold" alone, then everything that queued behind it
        assert stored_at_once == [1, 1, 4]  # of the 7: a, its retry (a replay in the transaction), the sweep, b
        for created in (hold, a, b):
            assert created.status_code == 202 and "Idempotent-Replayed" not in created.headers
            assert created.headers["Location"] == f"/jobs/{created.json()['id']}"
        assert refused.status_code == 422 and refused.json()["detail"][0]["field"] == "scene"
        assert conflict.status_code == 422
        assert conflict.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]
        assert a_again.status_code == 202 and a_again.headers["Idempotent-Replayed"] == "true"
        assert a_again.json() == a.json() == client.get(f"/jobs/{a.json()['id']}", headers=auth).json()
        assert earlier_again.status_code == 202 and earlier_again.json()["id"] == earlier["id"]
        assert sweep.status_code == 202 and len(sweep.json()["jobs"]) == 2
        assert sweep.headers["Location"] == f"/sweeps/{sweep.json()['id']}"
        stored = [earlier["id"], hold.json()["id"], a.json()["id"], *[j["id"] for j in sweep.json()["jobs"]], b.json()["id"]]
        assert _in_order(store, token_hash(TOKEN), "id") == stored


# ---- POST /jobs's plain-request shortcut (service.api.routes._PlainSubmitRoute) ----------------------

BODIES = [  # (body, headers, plain?): plain requests (the endpoint answers, 202 or its own 422), and the rest
    (b'{"overrides": ["fake.experts=2", "seed=1"], "name": "plain"}', {}, True),
    (b'{"overrides": ["seed=2"]}', {"Idempotency-Key": "k-plain"}, True),
    (b'{"config": {"seed": 3}, "dataset": null}', {}, True),
    (b'{"overrides": ["scene=bogus"]}', {}, True),  # the planner's 422
    (b'{"overrides": ["seed=10"]}', {"Idempotency-Key": "has space"}, True),  # the endpoint's 422
    (b'{"overrides": ["seed=11"]}', {"Idempotency-Key": ""}, True),
    (b'{"overrides": ["seed=4"]}', {"Content-Type": "application/json; charset=utf-8"}, False),
    (b'{"overrides": ["seed=5"]}', {"Content-Type": "text/plain"}, False),
    (b'{"overrides": ["seed=6"]}', {"Content-Type": ""}, False),
    (b'', {}, False),
    (b'{"overrides": ["seed=7"', {}, False),
    (b'\xff\xfe{}', {}, False),
    (b'[1, 2]', {}, False),
    (b'{"overrides": "seed=8"}', {}, False),
    (b'{"overrides": ["' + b"x" * 600 + b'"]}', {}, True),  # the body check's 422
    (b'{"bogus": 1}', {}, False),
    (b'{"name": "\\ud800"}', {}, False),
    (b'{"overrides": ["seed=9"]}', {"Idempotency-Key": "x" * 256}, False),
    (b'{"overrides": ["seed=12"]}', {"Authorization": "Bearer wrong-token-0000000"}, False),
    (b'{"overrides": ["seed=13"]}', {"Authorization": f"Basic {TOKEN}"}, False),
    (b'{"overrides": ["seed=14"]}', {"Authorization": ""}, False),
]


def _answers(tmp_path, name, shortcut: bool, monkeypatch) -> list[tuple]:
    """Every body of BODIES sent to a fresh app: (status, headers that matter, JSON without ids
    and times), and whether the shortcut took it."""
    from service.api import routes

    taken = []
    plain = routes._plain_submission

    async def spy(request):
        args = await plain(request) if shortcut else None
        taken.append(args is not None)
        return args

    monkeypatch.setattr(routes, "_plain_submission", spy)
    settings = Settings(state_dir=tmp_path / name, data_root=tmp_path / "data", api_tokens=f"alice:{TOKEN}")
    app = create_app(settings, planner=FakePlanner(settings), embedded_worker=False)
    out = []
    with TestClient(app) as client:
        for body, headers, _ in BODIES:
            sent = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json", **headers}
            r = client.post("/jobs", content=body, headers={k: v for k, v in sent.items() if v != ""})
            answer = r.json()
            if r.status_code == 202:
                answer = {k: v for k, v in answer.items() if k not in ("id", "created_at", "links")}
            out.append((r.status_code, r.headers.get("www-authenticate"), r.headers.get("idempotent-replayed"),
                        r.headers.get("content-type"), answer))
    return out, taken


def test_the_shortcut_answers_what_fastapi_answers_and_takes_only_plain_requests(tmp_path, monkeypatch):
    fast, taken = _answers(tmp_path, "fast", True, monkeypatch)
    slow, never = _answers(tmp_path, "slow", False, monkeypatch)
    assert fast == slow
    assert not any(never)
    assert taken == [plain for *_, plain in BODIES]
    statuses = [status for status, *_ in fast]
    assert statuses[:3] == [202] * 3 and statuses.count(401) == 3 and statuses.count(422) >= 10
    assert fast[-1][1] == "Bearer"
