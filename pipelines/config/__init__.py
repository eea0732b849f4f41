"""The pipeline's configuration, one module per job:

* :mod:`~pipelines.config.schema`      the typed Hydra schema, derived from ``moenerf.config``
* :mod:`~pipelines.config.compose`     overrides -> validated config dict, sweep expansion
* :mod:`~pipelines.config.validation`  ranges (the core's own checks), consistency, the disk
* :mod:`~pipelines.config.errors`      ``ConfigValidationError(field, reason)`` and translation
* :mod:`~pipelines.config.catalog`     what exists: config options, built-in scenes, families

Pure on purpose: this package imports Hydra and OmegaConf but never torch, mlflow or
``moenerf``'s model code (only the torch-free ``moenerf.config``), because the REST API
process uses :func:`compose_config` to validate a request before anything is queued.
"""

from pipelines.config.catalog import (
    CONF_DIR,
    DATASET_SCENE_OPTION,
    known_families,
    list_builtin_scenes,
    list_options,
)
from pipelines.config.compose import PRIMARY_CONFIG, compose_config, expand_sweep
from pipelines.config.errors import ConfigValidationError, translate_error
from pipelines.config.schema import (
    SCHEMA_NAME,
    DataConf,
    EvalConf,
    ExpertConf,
    MoEConf,
    PipelineConf,
    SceneConf,
    TrackingConf,
    TrainConf,
    TrainStageConf,
    derived_schema,
    flatten,
    moe_stage_options,
    register_configs,
)
from pipelines.config.validation import SCENE_KINDS, validate

__all__ = [
    "CONF_DIR", "DATASET_SCENE_OPTION", "PRIMARY_CONFIG", "SCHEMA_NAME", "SCENE_KINDS",
    "ConfigValidationError", "DataConf", "EvalConf", "ExpertConf", "MoEConf", "PipelineConf", "SceneConf",
    "TrackingConf", "TrainConf", "TrainStageConf", "compose_config", "derived_schema", "expand_sweep", "flatten",
    "known_families", "list_builtin_scenes", "list_options", "moe_stage_options", "register_configs",
    "translate_error", "validate",
]
