"""pipelines: the moenerf core as tracked, cached, resumable stages.

* ``config``   typed Hydra configs, ``compose_config`` (validation, torch-free)
* ``graph``    the stage graph: ``build_plan(cfg) -> Plan`` of ``StageSpec`` with keys
* ``stages``   ``run_stage(spec, inputs, workdir, tracking)``: one stage, cached and idempotent
* ``cache``    the stage cache index and per-stage locks
* ``tracking`` MLflow runs through ``MlflowClient`` (no global active run)
* ``report``   the Table-1-shaped comparison, Pareto plots, the cost of each dB
* ``run``      the Hydra app (``python -m pipelines.run``) and ``run_pipeline(cfg, workdir)``

Importing this package imports nothing heavy; ``pipelines.config`` and ``pipelines.graph``
never import torch or mlflow (the REST API uses them to validate and plan).
"""
