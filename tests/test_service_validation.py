"""Every request that cannot run is a 422 naming the field, before anything is queued.

With the real planner (Hydra composition, ~1 s per new config): the cases that were 500s or
were accepted and failed only at run time.
"""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

pytestmark = pytest.mark.slow  # a dozen Hydra compositions

TOKEN = "validation-token-0123456789"
H = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("validation")
    settings = Settings(state_dir=tmp / "state", api_tokens=f"me:{TOKEN}", tracking_enabled=False)
    with TestClient(create_app(settings, embedded_worker=False)) as c:
        yield c


def field_of(r) -> str:
    assert r.status_code == 422, r.text
    return r.json()["detail"][0]["field"]


def jobs_stored(client) -> int:
    return client.get("/jobs", headers=H).json()["total"]


NESTED = {"a": 1}
for _ in range(400):
    NESTED = {"a": [NESTED]}


@pytest.mark.parametrize("body, field", [
    ({"overrides": ["experiment=tiny", "moe.num_experts=1000000"]}, "moe.num_experts"),
    ({"overrides": ["experiment=tiny", "moe.num_experts=0"]}, "moe.num_experts"),
    ({"config": {"moe": {"num_experts": 1000000}}}, "moe.num_experts"),
    ({"overrides": ["experiment=tiny", "train.pretrain.steps=100000000000"]}, "train.pretrain.steps"),
    ({"overrides": ["experiment=tiny", "data.resolution=100000"]}, "data.resolution"),
    ({"overrides": ["experiment=tiny", "moe.lambda_aux=nan"]}, "moe.lambda_aux"),
    ({"overrides": ["experiment=tiny", "moe.lambda_aux=inf"]}, "moe.lambda_aux"),
    ({"overrides": ["experiment=tiny", "+expert.kwargs.bogus=1"]}, "expert.kwargs.bogus"),
    ({"overrides": ["experiment=tiny"], "name": "\ud800"}, "name"),
    ({"overrides": ["experiment=tiny", "name=a\ud800"]}, "overrides[1]"),
    ({"overrides": ["experiment=tiny"], "name": "a\x00b"}, "name"),
    ({"config": NESTED}, None),
    ({"overrides": ["experiment=tiny", "tracking.experiment=.."]}, "tracking.experiment"),
    ({"overrides": ["experiment=tiny", "tracking.experiment='a b'"]}, "tracking.experiment"),
])
def test_a_job_that_cannot_run_is_a_422_naming_the_field(client, body, field):
    before = jobs_stored(client)
    # raw JSON text: "\ud800" travels as the escape a client would send (httpx cannot encode it)
    got = field_of(client.post("/jobs", content=json.dumps(body), headers={**H, "Content-Type": "application/json"}))
    if field is not None:
        assert got == field
    else:
        assert got.startswith("config.a")
    assert jobs_stored(client) == before  # nothing stored, nothing queued


def test_sweep_sizes_are_checked_before_anything_is_expanded(client, monkeypatch):
    import pipelines.config

    def refuse(*_a, **_k):
        raise AssertionError("expanded before the size check")

    monkeypatch.setattr(pipelines.config, "expand_sweep", refuse)
    grid = {"seed": list(range(1000)), "moe.num_experts": list(range(1, 4))}
    big = {"overrides": ["experiment=tiny", "train.pretrain.steps=range(0,1000)", "moe.lambda_aux=range(0,1000)"],
           "grid": grid}
    r = client.post("/sweeps", json=big, headers=H)
    assert field_of(r) == "grid" and "at most 64" in r.json()["detail"][0]["msg"]
    assert field_of(client.post("/sweeps", json={"overrides": ["experiment=glob(*)"]}, headers=H)) == "experiment"
    assert field_of(client.post("/sweeps", json={"overrides": ["moe.lambda_aux=interval(0,1)"]}, headers=H)) == "moe.lambda_aux"


def test_a_valid_job_passes_the_checks_and_its_record_has_no_server_path(client):
    r = client.post("/jobs", json={"overrides": ["experiment=tiny", "tracking.experiment=my-lab.v2"]}, headers=H)
    assert r.status_code == 202, r.text
    state_dir = str(client.app.state.settings.state_dir)
    assert state_dir not in r.text and state_dir not in client.get(r.headers["location"], headers=H).text


def test_a_preset_sized_for_dense_experts_with_expert_hash_names_the_preset(client):
    # experiment=quick sets expert.kwargs.num_voxels/mlp_hidden, which a hash expert does not
    # take: the job could not run (the pretrain stage would refuse the argument), so a 422 that
    # says where the option came from, not one that blames the caller for a key it never sent
    r = client.post("/jobs", json={"overrides": ["experiment=quick", "expert=hash"]}, headers=H)
    assert field_of(r) == "expert.kwargs.mlp_hidden"
    assert "experiment=quick sets it" in r.json()["detail"][0]["msg"]
    r = client.post("/jobs", json={"overrides": ["experiment=tiny_hash", "+expert.kwargs.bogus=1"]}, headers=H)
    assert field_of(r) == "expert.kwargs.bogus" and "sets it" not in r.json()["detail"][0]["msg"]


def test_an_expert_option_the_constructor_takes_but_the_yaml_does_not_list_is_accepted(client):
    # conf/expert/hash.yaml lists no sampling_resolution or lr_table; HashGridField takes both
    body = {"overrides": ["experiment=tiny_hash", "+expert.kwargs.sampling_resolution=32", "+expert.kwargs.lr_table=0.02"]}
    r = client.post("/jobs", json=body, headers=H)
    assert r.status_code == 202, r.text
