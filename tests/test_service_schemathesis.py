"""Generated requests against the OpenAPI spec: no input makes the API answer 5xx.

schemathesis derives requests (valid and invalid) for every operation from /openapi.json and
sends them in-process; bounded to a few dozen examples per operation.  Once with the fake
planner (every route, fast), once with the real Hydra composition behind POST /jobs and
POST /sweeps (slower: each new config is a composition).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
# imported here, at a shallow stack: schemathesis imports it lazily from deep inside its case
# generators, where this CPython 3.11 can fail to parse a module ("SystemError: AST
# constructor recursion depth mismatch", a CPython bug, gh-106905) -- seen once in a full-suite collection
import schemathesis.specs.openapi.coverage._operation  # noqa: E402,F401

from service.app import create_app
from service.planning import Planner
from service.settings import Settings
from service.testing import FakePlanner

pytestmark = pytest.mark.slow  # ~20 s for the fake planner's operations, ~25 s for the real one's
TOKEN = "fuzz-token-0123456789abc"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
_TMP = Path(tempfile.mkdtemp(prefix="moenerf-fuzz-"))


class NullDispatcher:
    def dispatch(self, job_id, round_, stages):
        return {}

    def revoke(self, task_ids):
        pass


def _app(planner_cls, name):
    s = Settings(state_dir=_TMP / name, data_root=_TMP / name / "data", api_tokens=f"fuzz:{TOKEN}",
                 dispatch_poll_seconds=0.5)
    (_TMP / name / "data" / "lego").mkdir(parents=True)
    (_TMP / name / "data" / "lego" / "transforms_train.json").write_text("{}")
    return create_app(s, dispatcher=NullDispatcher(), planner=planner_cls(s), embedded_worker=False)


fake_app = _app(FakePlanner, "fake")
real_app = _app(Planner, "real")
fake_schema = schemathesis.openapi.from_asgi("/openapi.json", fake_app)
real_schema = schemathesis.openapi.from_asgi("/openapi.json", real_app).include(method="POST")


@pytest.fixture(scope="module", autouse=True)
def running_apps():
    with TestClient(fake_app), TestClient(real_app):  # runs the lifespans (stores, tokens, loops)
        yield
    shutil.rmtree(_TMP, ignore_errors=True)


@fake_schema.parametrize()
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_no_server_error_for_any_generated_request(case):
    case.call_and_validate(headers=AUTH, checks=[not_a_server_error])


@real_schema.parametrize()
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_no_server_error_with_the_real_composition(case):
    case.call_and_validate(headers=AUTH, checks=[not_a_server_error])
