"""The submit path's shortcuts give what the long way gives (issue 18: a submission costs a few
ms of CPU, every validation as strict as before).

- the override parse cache's direct construction of simple overrides = Hydra's parser;
- ``check_config``'s inlined walk = the generator walk it replaced (same refusals, same field);
- a job's answer built from the inserted rows = the job read back (``GET /jobs/{id}``);
- a planned job from the planner's cache (a JSON snapshot) = the one planned first, and both =
  ``build_plan`` of the full composition;
- a base composed once however many requests ask for it at once.

The plain composition path against Hydra's full composition is in test_service_composition.py
(slow: a Hydra composition per case).
"""

from __future__ import annotations

import copy
import json
import threading
import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.errors import RequestInvalid
from service.limits import MAX_DEPTH, _walk, check_config, check_number, check_string
from service.overrides import _simple_override, parse_overrides
from service.settings import Settings

TOKEN = "alice-token-0123456789"

OVERRIDES = [
    "seed=3", "seed=-3", "seed=+3", "seed=0", "seed=007", "a.b=1.5", "a=1.", "a=.5", "a=1e-3", "a=1E5", "a=-2.5e+3",
    "a=0.0", "a=1_000", "a=0e0", "a=-0", "a=+.5", "a=1.e5", "a=inf", "a=-inf", "a=nan", "a=NaN", "a=infinity", "a=nan1",
    "a=true", "a=True", "a=FALSE", "a=null", "a=NULL", "a=None", "a=tiny", "a=tiny-hash", "a=_x", "a=x1", "a=e5",
    "+a.b=1", "++a.b=x", "+a=true", "a=abc def", "a= 3", "a=3 ", "a.0=1", "a=[1,2]", "a=1,2", "~a", "~a=1", "a=",
    "x.y_z.w9=2.0", "a='q'", 'a="q"', "a=range(0,3)", "experiment=tiny", "moe.lambda_aux=1e-4", "a.b-c=1", "a@p=1",
]


@pytest.mark.parametrize("text", OVERRIDES)
def test_simple_overrides_are_what_hydras_parser_makes(text):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    direct = _simple_override(text)
    try:
        hydra = OverridesParser.create().parse_overrides([text])[0]
    except Exception:  # noqa: BLE001 - a string Hydra refuses must not be built directly either
        assert direct is None
        with pytest.raises(Exception):
            parse_overrides([text])
        return
    if direct is not None:  # every field: type, key, value type, value, package, input line (repr: nan != nan)
        assert repr(direct) == repr(hydra)
        assert type(direct.value()) is type(hydra.value())
    assert repr(parse_overrides([text])) == repr([hydra])  # through the cache, either way
    assert repr(parse_overrides([text])) == repr([hydra])


def test_the_simple_parser_takes_the_common_forms():
    for text in ("seed=3", "moe.lambda_aux=1e-4", "moe.ensemble=false", "name=lab_run", "+a.b=2", "++a.b=null"):
        assert _simple_override(text) is not None, text


# ---- check_config --------------------------------------------------------------------------------


def reference_check_config(cfg):
    """check_config's leaf checks as written before the inlined walk (the generator walk)."""
    for where, leaf in _walk(cfg, ""):
        if where.startswith(("hydra", "workdir", "scene.")):
            continue
        check_number(where, leaf)
        if isinstance(leaf, str):
            check_string(leaf, where)


@pytest.fixture(scope="module")
def composed():
    from pipelines.config import compose_config

    return compose_config(["experiment=tiny"])


def _nest(depth):
    value = 1
    for _ in range(depth):
        value = [value]
    return value


MUTATIONS = [
    ("moe.num_experts", 1000), ("moe.lambda_aux", float("nan")), ("train.pretrain.steps", 10**9),
    ("train.finetune.lr", float("inf")), ("name", "a\x00b"), ("name", "\ud800"), ("data.resolution", 5000),
    ("scene.simulator.extra", 10**9), ("scene.name", "x\x00"), ("workdir", "\x01"), ("expert.kwargs.x", _nest(MAX_DEPTH)),
    ("scene.simulator.deep", _nest(MAX_DEPTH)), ("seed", 2**60), ("eval.max_images", -1), ("tracking.experiment", "\x07"),
]


def _set(cfg, dotted, value):
    *parents, last = dotted.split(".")
    node = cfg
    for part in parents:
        node = node[part]
    node[last] = value


def _outcome(fn, cfg):
    try:
        fn(cfg)
    except RequestInvalid as exc:
        return exc.field, exc.reason
    return None


@pytest.mark.parametrize("mutations", [[m] for m in MUTATIONS] + [MUTATIONS[:3], MUTATIONS[3:8], MUTATIONS[::-1]])
def test_check_config_refuses_what_the_generator_walk_refused(composed, mutations):
    cfg = copy.deepcopy(composed)
    for dotted, value in mutations:
        _set(cfg, dotted, value)
    expected = _outcome(reference_check_config, cfg)
    got = _outcome(check_config, cfg)
    if expected is not None:  # the same field first, for the same reason
        assert got == expected
    else:  # the new walk's only other checks: the expert options and the experiment name
        assert got is None or got[0] in ("tracking.experiment",) or got[0].startswith("expert.kwargs.")


def test_check_config_passes_the_composed_presets(composed):
    reference_check_config(composed)
    check_config(composed)


# ---- the answer to a submission, from the inserted rows ------------------------------------------


def _settings(tmp_path):
    return Settings(state_dir=tmp_path / "state", data_root=tmp_path / "data", api_tokens=f"alice:{TOKEN}")


@pytest.fixture
def app(tmp_path):
    # the planner in this process, whose caches these tests read (the plan server gives the same
    # plans: test_service_plan_process.py)
    return create_app(_settings(tmp_path).model_copy(update={"plan_process": False}), embedded_worker=False)


def test_a_new_jobs_answer_is_the_job_as_read_back(tmp_path):
    from service.testing import FakePlanner

    settings = _settings(tmp_path)
    app = create_app(settings, planner=FakePlanner(settings), embedded_worker=False)
    with TestClient(app) as client:
        headers = {"Authorization": f"Bearer {TOKEN}"}
        for body in ({"overrides": ["fake.experts=3", "seed=11"], "name": "first"}, {"overrides": ["fake.experts=1"]}):
            created = client.post("/jobs", json=body, headers={**headers, "Idempotency-Key": f"k-{body.get('name')}"})
            assert created.status_code == 202, created.text
            read = client.get(f"/jobs/{created.json()['id']}", headers=headers)
            assert read.status_code == 200
            assert created.json() == read.json()
            replayed = client.post("/jobs", json=body, headers={**headers, "Idempotency-Key": f"k-{body.get('name')}"})
            assert replayed.headers.get("Idempotent-Replayed") == "true"
            assert replayed.json() == read.json()


def test_a_replayed_jobs_answer_is_the_job_as_read_back_in_every_state(tmp_path):
    """An idempotent retry answers from ``get_job_record`` (Core rows), GET from the ORM's
    ``get_job``: the same JSON while the job runs (a stage's progress, timings, MLflow links),
    fails and succeeds."""
    from service.testing import FakePlanner

    settings = Settings(state_dir=tmp_path / "state", data_root=tmp_path / "data", api_tokens=f"alice:{TOKEN}",
                        mlflow_ui_url="http://mlflow.example/")
    app = create_app(settings, planner=FakePlanner(settings), embedded_worker=False)
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(app) as client:
        store = app.state.store
        body = {"overrides": ["fake.experts=2", "seed=4"], "name": "states"}
        post = lambda: client.post("/jobs", json=body, headers={**headers, "Idempotency-Key": 'k-' + '-'.join(body['overrides'])})  # noqa: E731
        job_id = post().json()["id"]
        names = [st.name for st in store.get_job(job_id).stages]
        assert len(names) >= 3

        def same() -> None:
            replayed = post()
            assert replayed.status_code == 202 and replayed.headers.get("Idempotent-Replayed") == "true"
            assert replayed.json() == client.get(f"/jobs/{job_id}", headers=headers).json()

        same()
        store.set_parent_run(job_id, "parent-run", "7")
        assert store.start_stage(job_id, names[0], 0, 3).action == "run"
        store.record_progress(job_id, names[0], {"step": 5, "steps": 10, "eta_seconds": 1.5})
        same()
        store.finish_stage(job_id, names[0], {"cached": False, "training": {"seconds": 2.0}}, "run-0")
        assert store.start_stage(job_id, names[1], 0, 3).action == "run"
        same()
        store.fail_stage(job_id, names[1], "it broke")
        same()
        assert store.get_job(job_id).state == "failed"
        assert post().json()["state"] == "failed"
        body = {"overrides": ["fake.experts=1", "seed=5"]}  # no name; it succeeds with results
        job_id = post().json()["id"]
        for name in [st.name for st in store.get_job(job_id).stages]:
            assert store.start_stage(job_id, name, 0, 3).action == "run"
            store.finish_stage(job_id, name, {"cached": True}, None)
        assert store.finalize(job_id, 0, {"psnr": 31.5, "table": [{"m": 1}]}) == "succeeded"
        same()


# ---- the planner's caches ------------------------------------------------------------------------


@pytest.mark.slow  # Hydra compositions
def test_a_cached_plan_is_the_plan_first_made_and_both_are_the_full_compositions(app, tmp_path):
    from pipelines.config import compose_config
    from pipelines.graph import build_plan

    with TestClient(app):
        planner = app.state.planner
        body = {"overrides": ["experiment=tiny", "seed=5", "moe.lambda_aux=0.01"], "name": "n"}
        first = planner.plan_job(body)
        again = planner.plan_job(body)  # from the cache's JSON snapshot
        for job in (first, again):  # the texts the store writes are the specs' (the config's: a name changed it)
            assert job.config_json is None
            assert [s.spec_json for s in job.stages] == [json.dumps(s.spec) for s in job.stages]
        unnamed = planner.plan_job({"overrides": body["overrides"]})
        assert unnamed.config_json == json.dumps(unnamed.config)
        for job in (first, again):
            job.config.pop("name")
        assert again.config == first.config
        assert [s.spec for s in again.stages] == [s.spec for s in first.stages]
        assert again.plan_meta == first.plan_meta
        full = compose_config(body["overrides"] + planner.server_overrides())
        assert first.config == {k: v for k, v in full.items() if k != "name"}
        assert [s.spec for s in first.stages] == [s.to_dict() for s in build_plan(full).stages]
        assert planner.composer.plain >= 1  # it took the plain path


def test_a_base_is_composed_once_for_concurrent_requests(tmp_path):
    from pipelines.config import CONF_DIR
    from service.composition import Composer

    composer = Composer(CONF_DIR)
    calls = []

    def slow_compose(choice):
        calls.append(choice)
        time.sleep(0.3)
        return object()

    composer._compose_choices = slow_compose
    got = []
    threads = [threading.Thread(target=lambda: got.append(composer._base(("experiment=tiny",), ("sig",))))
               for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    assert len(calls) == 1 and len(got) == 8 and len({id(g) for g in got}) == 1


# ---- the job rows, inserted as driver SQL --------------------------------------------------------


def _stored_rows(store, job_id: str) -> dict[str, list[dict]]:
    """Every column of a job's rows as the driver returns them (SQLite: the stored text)."""
    out = {}
    for table, where in (("idempotency_keys", "job_id"), ("jobs", "id"), ("stages", "job_id")):
        with store.engine.connect() as conn:
            cur = conn.exec_driver_sql(f"SELECT * FROM {table} WHERE {where} = '{job_id}'")
            names = list(cur.keys())
            out[table] = [{n: v for n, v in zip(names, row) if n not in ("id", "job_id")} for row in cur.fetchall()]
    return out


def _compare_inserts(url: str) -> None:
    """``JobStore.submit``'s driver SQL stores exactly what SQLAlchemy's Core INSERTs stored
    (every column, JSON text and timestamps included), and reads back the same."""
    import datetime as dt

    from sqlalchemy import insert

    from service.store import JobStore, NewJob, NewStage
    from service.store.models import IdempotencyKey, Job, Stage

    store = JobStore(url)
    store.create_schema()
    try:
        spec = {"name": "pretrain/0", "config": {"lr": 1e-3, "sizes": [1, 2.5, None, True], "text": "é ü \u2603 \"q\""},
                "deps": [], "key": "k0", "runtime": {}}
        config = {"seed": 1, "nested": {"f": 0.1, "n": None, "l": [[1], {"a": "b"}]}}
        specs = [{**spec, "name": f"s{i}"} for i in range(3)]
        # the first two stages' specs and the config come with the planner's text, the last without
        new = NewJob(request={"overrides": ["seed=1"], "name": "x\u00e9"}, overrides=["seed=1", "a='b c'"],
                     config=config, config_json=json.dumps(config),
                     stages=[NewStage(name=f"s{i}", kind="pretrain", key=f"key{i}", deps=[f"s{i - 1}"] if i else [],
                                      spec=specs[i], spec_json=json.dumps(specs[i]) if i < 2 else None) for i in range(3)],
                     name=None, plan_meta={"name": "m", "experts": 3})
        made = store.submit(owner_hash="o" * 64, owner_name="alice", jobs=[new], idempotency_key="key-1", fingerprint="f")
        job_id = made.job_ids[0]
        fast = _stored_rows(store, job_id)
        # the same rows through SQLAlchemy's Core insert (what submit did before)
        with store.engine.connect() as conn:
            created = conn.exec_driver_sql(f"SELECT created_at FROM jobs WHERE id = '{job_id}'").scalar()
        with store.writing() as conn:
            now = store.get_job(job_id).created_at
            assert isinstance(now, dt.datetime)
            other = "00000000-0000-0000-0000-000000000000"
            conn.execute(insert(IdempotencyKey.__table__).values(owner_hash="o" * 64, key="key-2", fingerprint="f",
                                                                 job_id=other, sweep_id=None, created_at=now))
            conn.execute(insert(Job.__table__), [{
                "id": other, "owner_hash": "o" * 64, "owner_name": "alice", "name": None, "sweep_id": None,
                "sweep_index": None, "state": "queued", "request": new.request, "overrides": new.overrides,
                "config": new.config, "plan_meta": new.plan_meta, "round": 0, "created_at": now}])
            conn.execute(insert(Stage.__table__), [
                {"job_id": other, "position": i, "name": st.name, "kind": st.kind, "key": st.key, "deps": st.deps,
                 "spec": st.spec, "state": "pending", "attempts": 0} for i, st in enumerate(new.stages)])
        core = _stored_rows(store, other)
        assert created is not None
        for rows in (fast, core):
            for row in rows["idempotency_keys"]:
                row.pop("key")
        assert fast == core
        assert len(fast["stages"]) == 3
        read = store.get_job(job_id)
        assert [s.spec for s in read.stages] == [st.spec for st in new.stages]
        assert read.config == new.config and read.request == new.request and read.overrides == new.overrides
        # the retry's read-back (driver SQL, JSON decoded on first read) = the ORM's, every column
        store.finish_stage(job_id, "s0", {"cached": False, "training": {"steps": 3}}, "run-0")  # outputs, times
        read, record = store.get_job(job_id), store.get_job_record(job_id, "o" * 64)
        columns = lambda model: [attr.key for attr in model.__mapper__.column_attrs]  # noqa: E731
        assert {c: getattr(record, c) for c in columns(Job)} == {c: getattr(read, c) for c in columns(Job)}
        assert [{c: getattr(st, c) for c in columns(Stage)} for st in record.stages] == \
            [{c: getattr(st, c) for c in columns(Stage)} for st in read.stages]
        assert record.stages[0].finished_at.tzinfo is not None and record.stages[0].outputs["training"] == {"steps": 3}
        # a used key still replays through the driver SQL's IntegrityError
        again = store.submit(owner_hash="o" * 64, owner_name="alice", jobs=[new], idempotency_key="key-1", fingerprint="f")
        assert not again.created and again.job_ids == [job_id]
    finally:
        store.dispose()


def test_the_driver_sql_insert_stores_what_the_core_insert_stored(tmp_path):
    _compare_inserts(f"sqlite:///{tmp_path / 'jobs.sqlite'}")


@pytest.mark.services
def test_the_driver_sql_insert_stores_what_the_core_insert_stored_on_postgresql():
    from service.testing import pg_database, services_available

    missing = services_available()
    if missing:
        pytest.skip(missing)
    with pg_database("moenerf_test") as url:
        _compare_inserts(url)
