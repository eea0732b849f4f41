"""The REST service (see docs/service.md).

- ``service.app``: the FastAPI app; ``service.api``: routes, views, schemas, /docs
- ``service.planning`` (+ ``composition``, ``limits``): request -> checked config -> stage plan
- ``service.store``: the job database (records, outbox, stage leases, logs)
- ``service.executor`` + ``service.stage_process``: the embedded mode's runner (a stage server
  that imports torch once and forks a process per stage)
- ``service.orchestrate`` + ``service.worker``: the stack mode's Celery graph and worker
- ``service.execution``: one stage under its lease (shared by both); ``service.mlflow_runs``: a
  job's MLflow record through pipelines' own run start/finish
"""
