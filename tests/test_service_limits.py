"""The request limits that need no Hydra composition: fast.

- the expert options the API allows are exactly the family constructor's arguments (read
  without torch in the API, compared here with the live signature);
- a sweep of 10^9 points is refused in < 50 ms and without memory growth (its size is
  computed from the axes' lengths, nothing is expanded).
"""

from __future__ import annotations

import time
import tracemalloc

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.limits import family_kwargs
from service.settings import Settings
from service.testing import FakePlanner

TOKEN = "limits-token-0123456789"
H = {"Authorization": f"Bearer {TOKEN}"}
BILLION = {"overrides": ["train.pretrain.steps=range(0,1000)", "moe.lambda_aux=range(0,1000)", "seed=range(0,1000)"]}


@pytest.mark.parametrize("family", ["dense", "hash", "tensorf"])
def test_allowed_expert_options_are_the_constructor_arguments(family):
    from moenerf.fields import expert_options

    assert family_kwargs(family) == set(expert_options(family)) - {"aabb"}


def test_an_unknown_family_has_no_option_list():
    assert family_kwargs("no-such-family") is None


@pytest.fixture()
def client(tmp_path):
    settings = Settings(state_dir=tmp_path / "state", api_tokens=f"me:{TOKEN}", tracking_enabled=False)
    with TestClient(create_app(settings, planner=FakePlanner(settings), embedded_worker=False)) as c:
        yield c


def test_a_billion_point_sweep_is_refused_at_once_without_memory_growth(client):
    client.post("/sweeps", json=BILLION, headers=H)  # imports (the Hydra override parser) off the clock
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        r = client.post("/sweeps", json=BILLION, headers=H)
        times.append(time.perf_counter() - t0)
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["field"] == "grid"
    # the best of five: one request's own cost, not a neighbour's burst on the shared machine
    assert min(times) < 0.050, times
    tracemalloc.start()
    try:
        client.post("/sweeps", json=BILLION, headers=H)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # expanding even 10^6 of the points would take hundreds of MB; one request's parsing and
    # response take well under 2 MiB
    assert peak < 2 * 1024 * 1024, peak
    assert client.get("/jobs", headers=H).json()["total"] == 0


# the strings PostgreSQL (NUL) or any UTF-8 store (a lone surrogate) cannot hold, wherever
# they are in a body: each a 422 naming where, before anything is stored
BAD_STRINGS = [
    ({"overrides": ["seed=1"], "name": "a\x00b"}, "name"),
    ({"overrides": ["seed=1"], "name": "\ud800"}, "name"),
    ({"overrides": ["seed=1"], "config": {"tracking": {"experiment": "x\ud800"}}}, "config.tracking.experiment"),
    ({"overrides": ["seed=1"], "config": {"x\ud800": 1}}, "config.x\\ud800"),  # echoed as its escape
    ({"overrides": ["seed=1", "name=a\x00"]}, "overrides[1]"),
    ({"overrides": ["seed=1"], "dataset": "d\x00"}, "dataset"),
]


def _post_raw(client, path, body, headers=H):
    import json

    # raw JSON text: "\ud800" travels as the escape a client would send (httpx cannot encode it)
    return client.post(path, content=json.dumps(body), headers={**headers, "Content-Type": "application/json"})


@pytest.mark.parametrize("body, field", BAD_STRINGS)
def test_an_unstorable_string_anywhere_is_a_422_naming_it(client, body, field):
    for path in ("/jobs", "/sweeps"):
        r = _post_raw(client, path, body)
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["field"] == field
    assert client.get("/jobs", headers=H).json()["total"] == 0


@pytest.mark.services
def test_a_nul_in_a_name_is_a_422_on_postgresql(tmp_path):
    from service.testing import pg_database, services_available

    missing = services_available()
    if missing:
        pytest.skip(missing)
    with pg_database("moenerf_test") as url:
        settings = Settings(state_dir=tmp_path / "state", api_tokens=f"me:{TOKEN}", tracking_enabled=False,
                            database_url=url)
        with TestClient(create_app(settings, planner=FakePlanner(settings), embedded_worker=False)) as c:
            for body, field in BAD_STRINGS:
                r = _post_raw(c, "/jobs", body)
                assert r.status_code == 422, r.text
            assert _post_raw(c, "/jobs", {"overrides": ["seed=1"], "name": "fine"}).status_code == 202
            assert c.get("/jobs", headers=H).json()["total"] == 1
