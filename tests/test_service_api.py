"""The HTTP API in-process: auth, submission, idempotency, ownership, cancel, logs, limits.

Fast: SQLite in tmp_path, the fake planner (the service's own checks, no Hydra) and a
recording dispatcher instead of Celery.
"""

from __future__ import annotations

import os
import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import parse_tokens, token_hash
from service.orchestrate import DispatchLoop
from service.settings import Settings
from service.testing import FakePlanner

ALICE = "alice-token-0123456789"
BOB = "bob-token-9876543210xx"


class RecordingDispatcher:
    def __init__(self) -> None:
        self.dispatched: list[tuple[str, int, list]] = []
        self.revoked: list[str] = []
        self.closed: list[str] = []
        self.attempts = 0
        self.fail = False

    def dispatch(self, job_id, round_, stages):
        self.attempts += 1
        if self.fail:
            raise ConnectionError("broker down")
        self.dispatched.append((job_id, round_, stages))
        return {name: f"task-{job_id}-{name}" for name, _ in stages}

    def revoke(self, task_ids):
        self.revoked.extend(task_ids)

    def close(self, job_id):
        self.closed.append(job_id)


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def settings(tmp_path) -> Settings:
    return Settings(state_dir=tmp_path / "state", data_root=tmp_path / "data",
                    api_tokens=f"alice:{ALICE},bob:{BOB}", dispatch_poll_seconds=0.2, max_body_bytes=4096)


@pytest.fixture
def dispatcher() -> RecordingDispatcher:
    return RecordingDispatcher()


@pytest.fixture
def client(settings, dispatcher):
    app = create_app(settings, dispatcher=dispatcher, planner=FakePlanner(settings), embedded_worker=False)
    with TestClient(app) as c:
        yield c


def submit(client, token=ALICE, body=None, key=None):
    headers = auth(token)
    if key:
        headers["Idempotency-Key"] = key
    return client.post("/jobs", json=body if body is not None else {"overrides": ["fake.experts=2"]}, headers=headers)


def wait_for(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# ---- auth --------------------------------------------------------------------------------------


def test_every_job_route_needs_a_valid_token(client):
    for method, path in [("post", "/jobs"), ("get", "/jobs"), ("get", "/jobs/x"), ("post", "/jobs/x/cancel"),
                         ("get", "/jobs/x/log"), ("post", "/sweeps"), ("get", "/sweeps/x"), ("get", "/scenes")]:
        for headers in ({}, auth("wrong-token-000000000"), {"Authorization": f"Basic {ALICE}"}):
            r = getattr(client, method)(path, headers=headers)
            assert r.status_code == 401, (method, path, headers)
            assert r.headers["www-authenticate"] == "Bearer"
    assert client.get("/health").status_code == 200
    assert client.get("/openapi.json").status_code == 200


def test_token_list_is_validated_without_echoing_tokens():
    assert parse_tokens(" a:0123456789abcdef , b:fedcba9876543210 ") == [("a", "0123456789abcdef"), ("b", "fedcba9876543210")]
    with pytest.raises(ValueError, match="entry 0 is not 'name:token'") as info:
        parse_tokens("justatokenwithoutname")
    assert "justatoken" not in str(info.value)
    with pytest.raises(ValueError, match=">= 16") as info:
        parse_tokens("a:short")
    assert "short" not in str(info.value)
    with pytest.raises(ValueError, match="duplicate"):
        parse_tokens("a:0123456789abcdef,a:0123456789abcdeg")


def test_without_configured_tokens_a_local_token_file_is_used(tmp_path, dispatcher, caplog):
    settings = Settings(state_dir=tmp_path / "s", dispatch_poll_seconds=0.2)
    app = create_app(settings, dispatcher=dispatcher, planner=FakePlanner(settings), embedded_worker=False)
    with TestClient(app) as c:
        token_file = tmp_path / "s" / "api-token"
        token = token_file.read_text().strip()
        assert oct(token_file.stat().st_mode & 0o777) == "0o600"
        assert c.get("/jobs", headers=auth(token)).status_code == 200
        assert c.get("/jobs").status_code == 401
    assert token not in caplog.text


# ---- submission ----------------------------------------------------------------------------------


def test_submit_returns_202_with_location_and_is_dispatched_once(client, dispatcher):
    r = submit(client)
    assert r.status_code == 202
    job = r.json()
    assert r.headers["location"] == f"/jobs/{job['id']}"
    assert job["state"] == "queued" and job["owner"] == "alice"
    assert [s["name"] for s in job["stages"]] == ["scene", "pretrain/expert0", "pretrain/expert1", "finetune/top1",
                                                  "evaluate/top1", "report"]
    assert job["progress"] == {"total": 6, "pending": 6}
    assert wait_for(lambda: len(dispatcher.dispatched) == 1)
    job_id, round_, stages = dispatcher.dispatched[0]
    assert (job_id, round_) == (job["id"], 0)
    assert ("finetune/top1", ["scene", "pretrain/expert0", "pretrain/expert1"]) in [(n, list(d)) for n, d in stages]
    got = client.get(job["links"]["self"], headers=auth(ALICE)).json()
    assert got["id"] == job["id"]
    loop = client.app.state.dispatch_loop
    passes = loop.passes
    assert wait_for(lambda: loop.passes >= passes + 2)  # two more sweeps of the outbox ran...
    assert len(dispatcher.dispatched) == 1  # ...and did not publish the job a second time


def test_idempotency_key_returns_the_same_job(client, dispatcher):
    first = submit(client, key="retry-1")
    again = submit(client, key="retry-1")
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    assert client.get("/jobs", headers=auth(ALICE)).json()["total"] == 1
    # the key is per owner: bob's identical key makes bob's own job
    assert submit(client, token=BOB, key="retry-1").json()["id"] != first.json()["id"]
    # a used key with another body is refused
    other = submit(client, key="retry-1", body={"overrides": ["fake.experts=3"]})
    assert other.status_code == 422
    assert other.json()["detail"][0]["field"] == "Idempotency-Key"
    bad = submit(client, key="has space")
    assert bad.status_code == 422


def test_concurrent_retries_with_one_key_create_one_job(client):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(8) as pool:
        ids = set(pool.map(lambda _: submit(client, key="same").json()["id"], range(16)))
    assert len(ids) == 1
    assert client.get("/jobs", headers=auth(ALICE)).json()["total"] == 1


def test_jobs_are_visible_and_cancellable_by_their_owner_only(client):
    job = submit(client).json()
    assert client.get(f"/jobs/{job['id']}", headers=auth(BOB)).status_code == 404
    assert client.post(f"/jobs/{job['id']}/cancel", headers=auth(BOB)).status_code == 404
    assert client.get(f"/jobs/{job['id']}/log", headers=auth(BOB)).status_code == 404
    assert client.get("/jobs", headers=auth(BOB)).json()["total"] == 0
    assert client.get(f"/jobs/{job['id']}", headers=auth(ALICE)).status_code == 200


def test_list_filters_by_state_and_paginates(client):
    ids = [submit(client, body={"overrides": [f"seed={i}"]}).json()["id"] for i in range(5)]
    client.post(f"/jobs/{ids[0]}/cancel", headers=auth(ALICE))
    page = client.get("/jobs?limit=2&offset=0", headers=auth(ALICE)).json()
    assert page["total"] == 5 and len(page["items"]) == 2
    rest = client.get("/jobs?limit=10&offset=2", headers=auth(ALICE)).json()
    assert len(rest["items"]) == 3
    assert {j["id"] for j in page["items"] + rest["items"]} == set(ids)
    cancelled = client.get("/jobs?state=cancelled", headers=auth(ALICE)).json()
    assert [j["id"] for j in cancelled["items"]] == [ids[0]]
    assert client.get("/jobs?state=bogus", headers=auth(ALICE)).status_code == 422
    assert client.get("/jobs?limit=0", headers=auth(ALICE)).status_code == 422


def test_cancel_moves_a_queued_job_to_cancelled_and_revokes_its_tasks(client, dispatcher):
    job = submit(client).json()
    assert wait_for(lambda: len(dispatcher.dispatched) == 1)
    assert wait_for(lambda: client.get(f"/jobs/{job['id']}", headers=auth(ALICE)).json()["stages"][0]["name"])
    r = client.post(f"/jobs/{job['id']}/cancel", headers=auth(ALICE))
    assert r.status_code == 200
    body = r.json()
    assert body["state"] == "cancelled" and body["reason"] == "cancelled by alice"
    assert {s["state"] for s in body["stages"]} == {"cancelled"}
    assert len(dispatcher.revoked) == 6
    assert client.post(f"/jobs/{job['id']}/cancel", headers=auth(ALICE)).status_code == 409


def test_log_tail_returns_the_last_lines(client):
    job = submit(client).json()
    client.app.state.store.append_logs(job["id"], "scene", [f"line {i}" for i in range(30)])
    r = client.get(f"/jobs/{job['id']}/log?lines=5", headers=auth(ALICE))
    assert r.json()["lines"] == [f"[scene] line {i}" for i in range(25, 30)]
    assert client.get(f"/jobs/{job['id']}/log?lines=0", headers=auth(ALICE)).status_code == 422


def test_request_body_size_is_limited(client):
    big = {"overrides": ["seed=1"], "name": "x" * 150, "config": {"fake": {"pad": "y" * 5000}}}
    r = client.post("/jobs", json=big, headers=auth(ALICE))
    assert r.status_code == 413
    # a body streamed without Content-Length is counted too
    def chunks():
        yield b'{"overrides": ["' + b"a" * 3000
        yield b"b" * 3000 + b'"]}'

    r = client.post("/jobs", content=chunks(), headers={**auth(ALICE), "Content-Type": "application/json"})
    assert r.status_code == 413


def test_sweep_creates_one_job_per_grid_point(client, dispatcher):
    r = client.post("/sweeps", json={"overrides": ["fake.experts=2"], "grid": {"seed": [1, 2], "fake.steps": [1, 2, 3]}},
                    headers={**auth(ALICE), "Idempotency-Key": "sweep-1"})
    assert r.status_code == 202
    sweep = r.json()
    assert r.headers["location"] == f"/sweeps/{sweep['id']}"
    assert len(sweep["jobs"]) == 6 and sweep["state"] == "queued"
    assert sweep["jobs"][0]["overrides"] == ["fake.experts=2", "seed=1", "fake.steps=1"]
    again = client.post("/sweeps", json={"overrides": ["fake.experts=2"], "grid": {"seed": [1, 2], "fake.steps": [1, 2, 3]}},
                        headers={**auth(ALICE), "Idempotency-Key": "sweep-1"})
    assert again.json()["id"] == sweep["id"]
    assert client.get("/jobs", headers=auth(ALICE)).json()["total"] == 6
    assert client.get(f"/sweeps/{sweep['id']}", headers=auth(BOB)).status_code == 404
    assert wait_for(lambda: len(dispatcher.dispatched) == 6)
    # Hydra sweep syntax in the overrides expands too
    r = client.post("/sweeps", json={"overrides": ["seed=1,2,3"]}, headers=auth(ALICE))
    assert [j["overrides"] for j in r.json()["jobs"]] == [["seed=1"], ["seed=2"], ["seed=3"]]
    too_big = client.post("/sweeps", json={"grid": {"seed": list(range(65))}}, headers=auth(ALICE))
    assert too_big.status_code == 422 and too_big.json()["detail"][0]["field"] == "grid"


# ---- what a request may not set --------------------------------------------------------------------


@pytest.mark.parametrize("override, field", [
    ("workdir=elsewhere", "workdir"),
    ("cache=false", "cache"),
    ("tracking.uri=http://evil:5000", "tracking.uri"),
    ("tracking=server", "tracking"),
    ("hydra.run.dir=x", "hydra.run.dir"),
    ("scene.path=etc", "scene.path"),
    ("+scene.path=etc", "scene.path"),
    ("eval.lpips_weights=w.pth", "eval.lpips_weights"),
    ("name=${oc.env:MOENERF_API_TOKENS}", "name"),
    ("scene=../../etc", "scene"),
    ("scene=/etc", "scene"),
    ("name=~root", "name"),
    ("hydra/launcher=joblib", "hydra/launcher"),
    ("~moe", "moe"),
    ("no_equals_sign", "overrides"),
])
def test_server_owned_keys_and_paths_are_refused_with_the_field(client, override, field):
    r = submit(client, body={"overrides": [override]})
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert item["field"] == field and item["msg"]


def make_dataset(root, name):
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "transforms_train.json").write_text("{}")
    return folder


def test_datasets_are_names_under_the_data_root(client, settings, tmp_path):
    make_dataset(settings.datasets_root, "lego")
    outside = make_dataset(tmp_path / "outside", "secret")
    os.symlink(outside, settings.datasets_root / "escape")
    (settings.datasets_root / "empty").mkdir()
    for name, reason in [("../outside/secret", "'..'"), (str(outside), "absolute"), ("escape", "outside the data root"),
                         ("nosuch", "unknown dataset"), ("empty", "not a dataset folder"), ("a b", "letters")]:
        r = submit(client, body={"dataset": name})
        assert r.status_code == 422, name
        assert r.json()["detail"][0]["field"] == "dataset" and reason in r.json()["detail"][0]["msg"], name
    ok = submit(client, body={"dataset": "lego"})
    assert ok.status_code == 202
    # the record names the dataset, never the server's path (the stage plan has the folder)
    assert ok.json()["overrides"][-1:] == ["dataset=lego"] and str(settings.datasets_root) not in ok.text
    # scene=NAME works for a dataset too; an escaping symlink is refused the same way
    assert submit(client, body={"overrides": ["scene=lego"]}).status_code == 202
    assert submit(client, body={"overrides": ["scene=escape"]}).json()["detail"][0]["field"] == "scene"
    names = [s["name"] for s in client.get("/scenes", headers=auth(ALICE)).json()["items"]]
    assert "lego" in names and "escape" not in names and "diffuse" in names


def test_structured_config_becomes_overrides(client):
    r = submit(client, body={"config": {"fake": {"experts": 3}, "seed": 4, "name": "it's"}})
    assert r.status_code == 202, r.text
    assert r.json()["overrides"] == ["fake.experts=3", "seed=4", "name='it\\'s'"]
    assert len(r.json()["stages"]) == 7
    bad = submit(client, body={"config": {"moe": {"bad key": 1}}})
    assert bad.status_code == 422


# ---- records, secrets, outbox ----------------------------------------------------------------------


def test_no_token_in_the_database_or_job_records(client, settings):
    job = submit(client, key="k1").json()
    client.app.state.store.append_logs(job["id"], None, ["something"])
    raw = b"".join(p.read_bytes() for p in settings.state_dir.glob("jobs.sqlite*"))
    assert ALICE.encode() not in raw and BOB.encode() not in raw
    row = client.app.state.store.get_job(job["id"])
    assert row.owner_hash == token_hash(ALICE) and row.owner_name == "alice"


def test_a_job_survives_a_broker_outage_at_submit_time(client, dispatcher):
    dispatcher.fail = True
    job = submit(client).json()
    assert wait_for(lambda: dispatcher.attempts >= 2)  # the loop tried, failed, and tried again
    assert dispatcher.dispatched == []
    assert client.get(f"/jobs/{job['id']}", headers=auth(ALICE)).json()["state"] == "queued"
    dispatcher.fail = False
    assert wait_for(lambda: len(dispatcher.dispatched) == 1)
    assert dispatcher.dispatched[0][0] == job["id"]


def test_a_job_committed_by_a_crashed_api_is_published_by_the_next(settings, dispatcher):
    from service.store import JobStore

    settings.prepare_dirs()
    store = JobStore(settings.db_url)
    store.create_schema()
    new = FakePlanner(settings).plan_job({"overrides": []})
    sub = store.submit(owner_hash=token_hash(ALICE), owner_name="alice", jobs=[new])
    # nothing published it (the API died between commit and publish); a fresh loop does
    loop = DispatchLoop(store, dispatcher)
    assert loop.run_once() == 1
    assert dispatcher.dispatched[0][0] == sub.job_ids[0]
    assert loop.run_once() == 0


def test_cancelling_a_sweep_cancels_its_active_jobs_and_ends_their_runs(client, dispatcher):
    sweep = client.post("/sweeps", json={"grid": {"seed": [1, 2, 3]}}, headers=auth(ALICE)).json()
    first = sweep["jobs"][0]["id"]
    assert client.post(f"/jobs/{first}/cancel", headers=auth(ALICE)).status_code == 200  # one ended already
    assert client.post(f"/sweeps/{sweep['id']}/cancel", headers=auth(BOB)).status_code == 404
    r = client.post(f"/sweeps/{sweep['id']}/cancel", headers=auth(ALICE))
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    jobs = [client.get(f"/jobs/{j['id']}", headers=auth(ALICE)).json() for j in sweep["jobs"]]
    assert [j["state"] for j in jobs] == ["cancelled"] * 3
    assert jobs[1]["reason"] == "sweep cancelled by alice" and jobs[0]["reason"] == "cancelled by alice"
    assert sorted(dispatcher.closed) == sorted(j["id"] for j in jobs)  # each job's MLflow runs get ended
    again = client.post(f"/sweeps/{sweep['id']}/cancel", headers=auth(ALICE))
    assert again.status_code == 409 and again.json() == {"detail": "every job of the sweep has already ended"}
