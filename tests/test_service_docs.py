"""``/docs`` works without internet: the page and every asset it names come from this server
(Swagger UI's files from an installed package); the OpenAPI document declares the bearer
scheme ("Authorize" then "Try it out" work) and per-route error bodies of the right shape."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.testing import FakePlanner


@pytest.fixture
def client(tmp_path):
    settings = Settings(state_dir=tmp_path / "state", api_tokens="me:docs-token-0123456789")
    with TestClient(create_app(settings, planner=FakePlanner(settings), embedded_worker=False)) as c:
        yield c


def test_docs_page_and_its_assets_load_from_this_server(client):
    page = client.get("/docs")
    assert page.status_code == 200 and "SwaggerUIBundle" in page.text
    assert not re.search(r"https?://", page.text), "the page names an external URL"
    assets = re.findall(r"""(?:src|href)=["']([^"']+)["']""", page.text)
    assert any(a.endswith("swagger-ui-bundle.js") for a in assets) and any(a.endswith(".css") for a in assets)
    for asset in assets:
        r = client.get(asset)
        assert r.status_code == 200 and len(r.content) > 1000, asset
    assert client.get("/openapi.json").status_code == 200


def test_openapi_declares_bearer_auth_and_per_route_errors(client):
    spec = client.get("/openapi.json").json()
    schemes = spec["components"]["securitySchemes"]
    assert any(s == {"type": "http", "scheme": "bearer", **({"description": s["description"]} if "description" in s
                                                             else {})} for s in schemes.values())
    submit = spec["paths"]["/jobs"]["post"]
    assert submit["security"] and {"401", "413", "422"} <= set(submit["responses"])
    assert "404" not in submit["responses"]  # a submission has no job to miss
    assert submit["responses"]["401"]["content"]["application/json"]["example"] == {"detail": "missing or invalid bearer token"}
    example = submit["responses"]["422"]["content"]["application/json"]["example"]
    assert example["detail"][0]["field"] == "moe.num_experts"
    assert {"404", "409"} <= set(spec["paths"]["/jobs/{job_id}/cancel"]["post"]["responses"])
    assert "/sweeps/{sweep_id}/cancel" in spec["paths"]
    # the examples have the shape the API really answers with
    assert client.get("/jobs").json() == {"detail": "missing or invalid bearer token"}
