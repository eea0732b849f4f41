"""The plan server (service.plan_process): a plan from it is the plan made in the API process,
a refusal is the same refusal, and no submission fails because the server died or hung."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app, make_planner
from service.errors import RequestInvalid
from service.plan_process import RemotePlanner, from_wire, to_wire
from service.planning import Planner
from service.settings import Settings

TOKEN = "alice-token-0123456789"
BODIES = [
    {"overrides": ["experiment=tiny", "seed=3"]},
    {"overrides": ["experiment=tiny", "seed=4"], "name": "named"},
    {"overrides": ["experiment=tiny", "moe.lambda_aux=0.01"], "config": {"moe": {"top_k": [1]}}},
    {"overrides": ["scene=glossy", "expert=tensorf", "experiment=tiny"]},
]
REFUSED = [
    {"overrides": ["moe.num_experts=1000000"]},
    {"overrides": ["+expert.kwargs.bogus=1"]},
    {"overrides": ["moe.lambda_aux=nan"]},
    {"overrides": ["scene=nowhere"]},
]


def _settings(tmp_path, **kw) -> Settings:
    return Settings(state_dir=tmp_path / "state", data_root=tmp_path / "data", api_tokens=f"alice:{TOKEN}", **kw)


@pytest.fixture(scope="module")
def planners(tmp_path_factory):
    settings = _settings(tmp_path_factory.mktemp("plan"))
    remote = RemotePlanner(settings)
    yield remote, Planner(settings)
    remote.close()


def _stored(job) -> dict:
    """What the store writes of a NewJob: every field, the config and specs as their text."""
    return {"request": job.request, "overrides": list(job.overrides), "name": job.name, "meta": job.plan_meta,
            "config": job.config_value(), "config_text": job.config_json or json.dumps(job.config),
            "stages": [(st.name, st.kind, st.key, list(st.deps), st.spec_value(), st.spec_json) for st in job.stages]}


@pytest.mark.parametrize("body", BODIES)
def test_a_plan_from_the_server_is_the_plan_made_here(planners, body):
    remote, local = planners
    there, here = remote.plan_job(body), local.plan_job(body)
    assert remote.fallbacks == 0
    assert _stored(there) == _stored(here)
    assert there.config is None and there.config_json  # text only: the store writes it as it is


def test_a_sweep_from_the_server_is_the_sweep_made_here(planners):
    remote, local = planners
    body = {"overrides": ["experiment=tiny"], "grid": {"seed": [1, 2, 3]}}
    there, here = remote.plan_sweep(body), local.plan_sweep(body)
    assert [_stored(j) for j in there] == [_stored(j) for j in here] and len(there) == 3


@pytest.mark.parametrize("body", REFUSED)
def test_a_refusal_from_the_server_is_the_refusal_made_here(planners, body):
    remote, local = planners
    with pytest.raises(RequestInvalid) as there:
        remote.plan_job(body)
    with pytest.raises(RequestInvalid) as here:
        local.plan_job(body)
    assert (there.value.field, there.value.reason, there.value.loc) == (here.value.field, here.value.reason, here.value.loc)
    assert remote.fallbacks == 0


def test_the_wire_keeps_every_field_and_text():
    from service.store.values import NewJob, NewStage

    job = NewJob(request={"a": 1}, overrides=["seed=1"], config={"x": [1, 2]}, name="n", plan_meta={"m": 1},
                 stages=[NewStage(name="s", kind="k", key="0" * 64, deps=[], spec={"y": 1}, spec_json='{"y": 1}')])
    back = from_wire(to_wire([job]))[0]
    assert _stored(back) == _stored(job) and back.config is None


@pytest.mark.slow  # a plan server killed and its successor started: ~3-4 s
def test_prefetched_requests_survive_a_killed_server(tmp_path):
    """SIGKILL while plans are in flight: every one is still answered (by the server's successor
    or in the API process), the same plan as here, and the next request gets a new server."""
    settings = _settings(tmp_path)
    remote, local = RemotePlanner(settings), Planner(settings)
    try:
        assert remote.plan_job(BODIES[0]).name  # started and warm
        first = remote._server.proc.pid
        bodies = [{"overrides": ["experiment=tiny", f"seed={100 + i}"]} for i in range(20)]
        tickets = [remote.prefetch("plan_job", b) for b in bodies]
        os.kill(first, signal.SIGKILL)
        for body, ticket in zip(bodies, tickets):
            assert _stored(remote.resolve("plan_job", body, ticket)[0]) == _stored(local.plan_job(body))
        remote.plan_job(BODIES[1])
        assert remote._server.alive() and remote._server.proc.pid != first
    finally:
        remote.close()


@pytest.mark.slow  # waits out a hung plan server's deadline: ~4 s
def test_a_hung_server_is_replaced_and_the_request_planned_here(tmp_path):
    settings = _settings(tmp_path)
    remote = RemotePlanner(settings)
    try:
        assert remote.plan_job(BODIES[0]).name  # the server's start, at the default timeout
        remote.TIMEOUT = 1.0
        hung = remote._server.proc.pid
        os.kill(hung, signal.SIGSTOP)
        started = time.monotonic()
        job = remote.plan_job({"overrides": ["experiment=tiny", "seed=77"]})
        assert time.monotonic() - started < 30  # the timeout, then one plan here (a cold composition)
        assert job.name and remote.fallbacks == 1
        remote.plan_job(BODIES[1])
        assert remote._server.proc.pid != hung
    finally:
        with contextlib.suppress(ProcessLookupError):  # killed and reaped by then
            os.kill(hung, signal.SIGCONT)
        remote.close()


def test_the_setting_picks_the_planner(tmp_path, monkeypatch):
    import service.settings as settings_module

    assert type(make_planner(_settings(tmp_path, plan_process=False))) is Planner
    assert type(make_planner(_settings(tmp_path, plan_process=True))) is RemotePlanner
    monkeypatch.setattr(settings_module, "usable_cores", lambda: 1)
    assert not _settings(tmp_path).plans_in_own_process
    monkeypatch.setattr(settings_module, "usable_cores", lambda: 2)
    assert _settings(tmp_path).plans_in_own_process


@pytest.mark.parametrize("plan_process", [True, False])
def test_the_api_stores_the_same_job_either_way(tmp_path, plan_process):
    """Through the API: 202, the answer equals the job read back, and the stored config and stage
    specs are the in-process plan's; a refusal is the same 422."""
    settings = _settings(tmp_path, plan_process=plan_process)
    app = create_app(settings, embedded_worker=False)
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(app) as client:
        assert isinstance(app.state.planner, RemotePlanner) is plan_process
        created = client.post("/jobs", json=BODIES[1], headers={**headers, "Idempotency-Key": "k1"})
        assert created.status_code == 202, created.text
        assert created.json() == client.get(f"/jobs/{created.json()['id']}", headers=headers).json()
        stored = app.state.store.get_job(created.json()["id"])
        expected = Planner(settings).plan_job(BODIES[1])
        assert stored.config == expected.config_value()
        assert [(st.name, st.key, st.spec) for st in stored.stages] == [(st.name, st.key, st.spec_value()) for st in expected.stages]
        refused = client.post("/jobs", json=REFUSED[0], headers=headers)
        assert refused.status_code == 422 and refused.json()["detail"][0]["field"] == "moe.num_experts"
        swept = client.post("/sweeps", json={"overrides": ["experiment=tiny"], "grid": {"seed": [5, 6]}}, headers=headers)
        assert swept.status_code == 202 and len(swept.json()["jobs"]) == 2
    if plan_process:
        assert app.state.planner.fallbacks == 0
        assert not app.state.planner._server  # closed with the app


@pytest.mark.parametrize("takes_text", [True, False])
def test_a_text_only_plan_is_stored_and_answered_as_a_full_one(tmp_path, takes_text):
    """A NewJob with its config and specs as text only (from the plan server): the rows read back
    hold the decoded values, and the created records decode them on first read.  ``takes_text``
    False: a dialect with a JSON serialiser of its own gets the values, decoded here."""
    from service.store import JobStore
    from service.store.values import NewJob, NewStage

    store = JobStore(f"sqlite:///{tmp_path / 'jobs.sqlite'}")
    store.create_schema()
    inserts = store._inserts
    for insert in inserts.values():
        insert.takes_text = takes_text
    spec = {"config": {"x": 1.5, "y": [1, 2]}, "name": "s0"}
    job = NewJob(request={"overrides": []}, overrides=[], config=None, config_json=json.dumps({"seed": 3, "a": {"b": None}}),
                 name="t", plan_meta={"name": "t"},
                 stages=[NewStage(name="s0", kind="scene", key="0" * 64, deps=[], spec=None, spec_json=json.dumps(spec))])
    made = store.submit(owner_hash="o", owner_name="alice", jobs=[job])
    record = made.jobs[0]
    assert record.config == {"seed": 3, "a": {"b": None}} and record.stages[0].spec == spec
    with pytest.raises(AttributeError):
        record.no_such_column  # noqa: B018
    read = store.get_job(made.job_ids[0])
    assert read.config == {"seed": 3, "a": {"b": None}} and read.stages[0].spec == spec
    store.dispose()
