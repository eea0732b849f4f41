"""The pipeline's configuration: typed composition, validation with a field and a reason,
presets and launcher configs that compose, and a torch-free import for the API process."""

import json
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest

from pipelines.config import (
    CONF_DIR,
    ConfigValidationError,
    EvalConf,
    TrainStageConf,
    compose_config,
    expand_sweep,
    list_builtin_scenes,
    list_options,
    validate,
)

REPO = Path(__file__).resolve().parents[1]


_slow = pytest.mark.slow


def _error(overrides):
    with pytest.raises(ConfigValidationError) as info:
        compose_config(overrides)
    return info.value


def test_default_config_composes_to_a_plain_normalised_dict():
    cfg = compose_config([])
    json.dumps(cfg)  # plain, serialisable
    assert cfg["scene"]["kind"] == "simulated" and cfg["scene"]["simulator"]
    assert cfg["moe"]["top_k"] == [1, 2]
    assert cfg["expert"]["capacity_factors"] == [1.0, 2.0, 4.0]  # 2^i for M=3
    assert Path(cfg["workdir"]).is_absolute()


@pytest.mark.parametrize("preset", ["tiny", pytest.param("quick", marks=_slow), pytest.param("paper", marks=_slow)])
def test_presets_compose(preset):
    cfg = compose_config([f"experiment={preset}"])
    assert cfg["train"]["pretrain"]["steps"] >= 1
    if preset == "paper":
        assert cfg["moe"]["num_experts"] == 5 and cfg["train"]["finetune"]["steps"] == 20000
        assert cfg["moe"]["lambda_aux"] == pytest.approx(1e-3)
    if preset == "quick":
        assert cfg["moe"]["num_experts"] == 3 and cfg["moe"]["top_k"] == [1, 2] and cfg["moe"]["ensemble"] and cfg["baseline"]


def test_the_issue_example_overrides_compose():
    cfg = compose_config(["scene=glossy", "moe.num_experts=4", "moe.top_k=2", "moe.lambda_aux=1e-3"])
    assert cfg["scene"]["name"] == "glossy" and cfg["moe"]["top_k"] == [2] and len(cfg["expert"]["capacity_factors"]) == 4


# Hydra composes a config with three scene specs in about 0.3-1 s: the common cases run
# always, the rest with the slow tests.

@pytest.mark.parametrize("overrides, field, words", [
    (["moe.lambda_auxx=1"], "moe.lambda_auxx", "not in"),
    pytest.param(["+moe.extra=1"], "moe.extra", "not in", marks=_slow),
    (["moe.num_experts=abc"], "moe.num_experts", "Integer"),
    pytest.param(["train.pretrain.steps=1.5"], "train.pretrain.steps", "Integer", marks=_slow),
    pytest.param(["tracking.enabled=maybe"], "tracking.enabled", "bool", marks=_slow),
    (["scene=nowhere"], "scene", "unknown scene 'nowhere'"),
    pytest.param(["expert=nowhere"], "expert", "unknown", marks=_slow),
    pytest.param(["experiment=nowhere"], "experiment", "unknown", marks=_slow),
    (["moe.top_k=[1,4]"], "moe.top_k", "outside 1..M"),
    pytest.param(["moe.top_k=[1.5]"], "moe.top_k", "ints", marks=_slow),
    pytest.param(["moe.num_experts=4", "expert.capacity_factors=[1,2]"], "expert.capacity_factors", "2 factors", marks=_slow),
    pytest.param(["expert.capacity_factors=[2,1,4]"], "expert.capacity_factors", "increasing", marks=_slow),
    pytest.param(["expert.family=nosuch"], "expert.family", "unknown expert family", marks=_slow),
    pytest.param(["moe.lambda_aux=-1"], "moe.lambda_aux", ">= 0", marks=_slow),
    pytest.param(["scene=folder"], "scene.path", "needs scene.path", marks=_slow),
    (["scene=folder", "scene.path=does/not/exist"], "scene.path", "does not exist"),
    (["moe.lambda_aux=1e-3,1e-2"], "moe.lambda_aux", "sweep"),
    (["moe.top_k=[1,"], "overrides", ""),
    # ranges are the core config dataclasses' own (moenerf.config), checked at composition
    (["train.pretrain.steps=0"], "train.pretrain.steps", "integer >= 1"),
    (["train.finetune.batch_rays=0"], "train.finetune.batch_rays", "integer >= 1"),
    (["train.pretrain.carve_threshold=2"], "train.pretrain.carve_threshold", "[0, 1]"),
    pytest.param(["eval.split=nope"], "eval.split", "train, val, test", marks=_slow),
    pytest.param(["moe.weights=geometric"], "moe.weights", "paper, authors, uniform", marks=_slow),
    pytest.param(["eval.chunk=0"], "eval.chunk", "integer >= 1", marks=_slow),
])
def test_bad_overrides_name_the_field_and_the_reason(overrides, field, words):
    err = _error(overrides)
    assert err.field == field
    assert words in err.reason
    assert "\n" not in err.reason


def test_a_dataset_folder_is_a_scene(tmp_path):
    (tmp_path / "lego").mkdir()
    assert "not a dataset folder of a known format" in _error(["scene=folder", f"scene.path={tmp_path}"]).reason
    (tmp_path / "lego" / "transforms_train.json").write_text("{}")
    for overrides in (["scene=folder", f"scene.path={tmp_path / 'lego'}"], [f"scene.path={tmp_path / 'lego'}"]):
        cfg = compose_config(overrides)
        assert cfg["scene"]["kind"] == "dataset"
        assert cfg["scene"]["name"] == "lego" and cfg["scene"]["path"] == str((tmp_path / "lego").resolve())
        assert cfg["scene"]["simulator"] is None


def test_validate_checks_plain_dicts_too():
    cfg = compose_config([])
    cfg["moe"]["gate_size"] = 3  # e.g. a JSON request with a typo
    with pytest.raises(ConfigValidationError) as info:
        validate(cfg)
    assert info.value.field == "moe.gate_size"
    assert validate(compose_config([])) == compose_config([])  # idempotent


def test_expand_sweep_is_the_cartesian_product():
    points = expand_sweep(["experiment=tiny", "moe.lambda_aux=1e-4,1e-3,1e-2", "moe.num_experts=3,4"])
    assert len(points) == 6
    assert points[0] == ["experiment=tiny", "moe.lambda_aux=0.0001", "moe.num_experts=3"]
    assert points[-1] == ["experiment=tiny", "moe.lambda_aux=0.01", "moe.num_experts=4"]
    assert compose_config(points[-1])["moe"]["num_experts"] == 4


def test_builtin_scenes_and_options_are_listed():
    names = {s["name"] for s in list_builtin_scenes()}
    assert {"diffuse", "glossy", "translucent"} <= names
    assert "folder" in list_options("scene") and {"tiny", "quick", "paper"} <= set(list_options("experiment"))


def test_schema_mirrors_the_core_configs():
    from moenerf.evaluate import EvalConfig
    from moenerf.train import TrainConfig

    from moenerf.moe import MoEConfig
    from pipelines.config import MoEConf

    # derived, not copied: every core field is a schema key (runtime ones are top-level settings)
    train = {f.name for f in fields(TrainConfig) if not f.metadata.get("runtime")}
    assert {f.name for f in fields(TrainStageConf)} == train and {"carve", "carve_threshold", "opacity_entropy_weight"} <= train
    assert {f.name for f in fields(EvalConf)} - {"experts"} == {f.name for f in fields(EvalConfig)}
    assert {f.name for f in fields(MoEConf)} - {"num_experts"} == {f.name for f in fields(MoEConfig)}


def _compose_with_hydra(overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose("config", overrides=overrides, return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()


@pytest.mark.parametrize("launcher, target", [
    ("joblib", "JoblibLauncher"),
    pytest.param("local_parallel", "JoblibLauncher", marks=_slow),
    pytest.param("submitit_slurm", "SlurmLauncher", marks=_slow),
    ("slurm", "SlurmLauncher"),
])
def test_launcher_configs_compose(launcher, target):
    cfg = _compose_with_hydra([f"hydra/launcher={launcher}", "hydra.job.num=0"])
    assert cfg.hydra.launcher._target_.endswith(target)
    if launcher == "slurm":
        assert cfg.hydra.launcher.timeout_min == 720 and cfg.hydra.launcher.max_num_timeout == 3


def test_config_and_graph_import_without_torch_or_mlflow():
    code = ("import sys; import pipelines.config, pipelines.graph; "
            "from pipelines.config import compose_config; from pipelines.graph import build_plan; "
            "build_plan(compose_config(['experiment=tiny'])); "
            "bad = [m for m in ('torch', 'mlflow', 'matplotlib') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_free_form_mappings_take_new_keys_without_plus():
    cfg = compose_config(["experiment=tiny", "moe.gate.kind=linear", "expert.kwargs.tv_weight=0.1", "moe.filter={threshold:0.001}"])
    assert cfg["moe"]["gate"]["kind"] == "linear" and cfg["moe"]["gate"]["resolution"] == 8  # merged into the preset's
    assert cfg["expert"]["kwargs"]["tv_weight"] == 0.1 and cfg["moe"]["filter"] == {"threshold": 0.001}


def test_the_config_package_has_no_import_circle_with_the_stages():
    # results.py holds the readers both the report and the stages use: neither imports the other
    code = ("import sys; import pipelines.report; bad = 'pipelines.stages' in sys.modules; "
            "import pipelines.results; sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
