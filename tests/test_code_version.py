"""Stage keys follow the source of the modules the stage runner imports, found by reading it."""

from __future__ import annotations

import pytest

import pipelines.code_version as cv
from pipelines.config import compose_config
from pipelines.graph import build_plan


@pytest.fixture
def fresh(monkeypatch):
    """No memoised hash, and no pinned version, before and after the test."""
    monkeypatch.delenv("MOENERF_CODE_VERSION", raising=False)
    cv._cached_stage_code_hash.cache_clear()
    cv.report_code_version.cache_clear()
    yield
    cv._cached_stage_code_hash.cache_clear()
    cv.report_code_version.cache_clear()


def _edit(monkeypatch, module: str, extra: bytes = b"\n# edited\n") -> None:
    """Stand in for an edit of ``module``'s file (what read_source returns for it)."""
    target = cv.module_file(module)
    real = cv.read_source
    monkeypatch.setattr(cv, "read_source", lambda path: real(path) + (extra if path == target else b""))


def _keys(cfg) -> dict[str, str]:
    return {s.name: s.key for s in build_plan(cfg).stages}


def test_the_closure_holds_what_stages_compute_with_and_not_what_only_reports():
    mods = set(cv.module_closure(cv.STAGE_ENTRY))
    # imported lazily inside stage functions, and through those modules' own imports
    assert {"pipelines.stages", "moenerf.train", "moenerf.evaluate", "moenerf.render", "moenerf.moe.mixture",
            "moenerf.data.simulate.spec", "moenerf.metrics.lpips"} <= mods
    # named by string in moenerf.registry (the families are imported by name)
    assert {"moenerf.fields.dense_grid", "moenerf.fields.tensorf", "moenerf.fields.hash_grid"} <= mods
    assert "moenerf" in mods and "moenerf.data" in mods  # the packages whose __init__ runs
    assert not mods & {"pipelines.report", "pipelines.tracking", "pipelines.cache", "pipelines.graph", "moenerf.cli"}
    # the stage functions live in their own modules (imported by the runner to register them); what only
    # reports or plots stays out
    assert {"pipelines.train_stages", "pipelines.eval_stages"} <= mods
    assert not mods & {"pipelines.compare", "pipelines.plots", "pipelines.sweep_report", "pipelines.executor"}


def test_editing_an_imported_module_changes_every_key_and_an_unrelated_one_does_not(monkeypatch, fresh):
    tiny = compose_config(["experiment=tiny", "moe.num_experts=3"])
    before = _keys(tiny)
    with monkeypatch.context() as m:
        _edit(m, "moenerf.cli")  # the command line: no stage imports it
        cv._cached_stage_code_hash.cache_clear()
        assert _keys(tiny) == before
    with monkeypatch.context() as m:
        _edit(m, "pipelines.tracking")  # imported by the runner, key-neutral
        cv._cached_stage_code_hash.cache_clear()
        assert _keys(tiny) == before
    with monkeypatch.context() as m:
        _edit(m, "moenerf.occupancy")  # imported by train and evaluate, not named by any list
        cv._cached_stage_code_hash.cache_clear()
        after = _keys(tiny)
        assert all(after[n] != before[n] for n in before)


def test_a_module_a_stage_starts_importing_joins_the_key(monkeypatch, fresh):
    before = cv.stage_code_hash()
    assert "moenerf.cli" not in cv.module_closure(cv.STAGE_ENTRY)
    _edit(monkeypatch, "moenerf.train", b"\ndef _later():\n    from moenerf import cli  # noqa\n")
    assert "moenerf.cli" in cv.module_closure(cv.STAGE_ENTRY)
    assert cv.stage_code_hash() != before


def test_the_report_hash_follows_the_report_module_only(monkeypatch, fresh):
    stage, report = cv.stage_code_hash(), cv.report_code_hash()
    with monkeypatch.context() as m:
        _edit(m, "pipelines.report")
        assert cv.report_code_hash() != report and cv.stage_code_hash() == stage
    assert cv.report_code_hash() == report
    with monkeypatch.context() as m:  # what the report's numbers come from is part of it
        _edit(m, "pipelines.compare")
        assert cv.report_code_hash() != report and cv.stage_code_hash() == stage


def test_what_counts_as_an_import():
    source = '''
import moenerf.render as r, os
from moenerf.fields import build_field, tensorf
from . import cost
from .data import (
    scene,
    blender as b,
)
FAMILY = "moenerf.fields.hash_grid:HashGridField"
import numpy
'''
    found = cv.imports_of("moenerf.train", source)
    assert {"moenerf", "moenerf.render", "moenerf.fields", "moenerf.fields.tensorf", "moenerf.cost",
            "moenerf.data", "moenerf.data.scene", "moenerf.data.blender", "moenerf.fields.hash_grid"} == found


def test_the_version_is_the_package_version_plus_the_hash(monkeypatch, fresh):
    import moenerf

    assert cv.code_version() == f"{moenerf.__version__}+{cv.stage_code_hash()}"
    monkeypatch.setenv("MOENERF_CODE_VERSION", "pinned")
    assert cv.code_version() == "pinned"


def test_an_edit_changes_the_keys_but_not_the_seeds(fresh, monkeypatch):
    """Seeds come from a stage's name and config, not its key: a source edit re-runs every stage
    (new keys) but starts each from the same initialisation, so a before/after comparison of the
    edit is not seed noise; the pipeline's ``seed`` still changes them."""
    from pipelines.stages import stage_seed

    cfg = compose_config(["experiment=tiny"])
    before = build_plan(cfg).stages
    cv._cached_stage_code_hash.cache_clear()
    _edit(monkeypatch, "moenerf.train")
    after = build_plan(cfg).stages
    assert [s.key for s in before] != [s.key for s in after]
    assert [stage_seed(s) for s in before] == [stage_seed(s) for s in after]
    other = build_plan(compose_config(["experiment=tiny", "seed=1"])).stages
    trained = [i for i, s in enumerate(before) if s.kind == "pretrain"]
    assert trained and all(stage_seed(before[i]) != stage_seed(other[i]) for i in trained)
    assert len({stage_seed(before[i]) for i in trained}) == len(trained)  # experts start apart
