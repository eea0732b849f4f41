"""Request and response bodies of the HTTP API (they make the OpenAPI spec at /docs)."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

JobStateName = Literal["queued", "running", "succeeded", "failed", "cancelled"]
StageStateName = Literal["pending", "running", "succeeded", "failed", "cancelled"]

Override = Field(max_length=500)


class JobRequest(BaseModel):
    """A pipeline job: the options the Hydra CLI takes, as overrides and/or structured JSON."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"overrides": ["scene=glossy", "moe.num_experts=4", "moe.top_k=[1,2]", "moe.lambda_aux=1e-3"]},
                {"config": {"scene": "diffuse", "moe": {"num_experts": 3, "lambda_aux": 0.001}}},
                {"dataset": "lego", "overrides": ["experiment=quick"]},
            ]
        },
    )

    overrides: list[str] = Field(default_factory=list, max_length=200,
                                 description="Hydra overrides, e.g. 'moe.num_experts=4' (no sweep syntax here)")
    config: dict[str, Any] | None = Field(None, description="structured config, merged after `overrides`")
    dataset: str | None = Field(None, max_length=255, description="a dataset folder name under the server's data root")
    name: str | None = Field(None, max_length=200, description="a label for the job (and its MLflow run)")


class SweepRequest(JobRequest):
    """A sweep: one job per point of ``grid`` (cartesian product), on top of the shared options.
    ``overrides`` may also use Hydra sweep syntax (``moe.lambda_aux=1e-4,1e-3``)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"overrides": ["scene=diffuse"],
                                         "grid": {"moe.lambda_aux": [1e-4, 1e-3], "moe.num_experts": [3, 4]}}]},
    )
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="config key -> values")


class StageProgress(BaseModel):
    """Where a running stage's training is (updated every few seconds by its worker)."""

    index: int = Field(description="the stage's position in the plan, from 1")
    count: int = Field(description="stages in the plan")
    step: int = Field(description="the last training step reported")
    total: int | None = Field(None, description="the step the stage ends at")
    eta_seconds: float | None = Field(None, description="time left at the rate measured since the stage started")
    loss: float | None = None
    psnr: float | None = Field(None, description="training PSNR (dB) at that step")


class StageOut(BaseModel):
    name: str
    kind: str
    key: str
    state: StageStateName
    attempts: int
    deps: list[str]
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None
    seconds: float | None = Field(None, description="wall time of the stage's last attempt")
    mlflow_run_id: str | None = None
    mlflow_url: str | None = None
    cached: bool | None = Field(None, description="outputs came from the stage cache")
    training: dict[str, Any] | None = Field(None, description="start_step, steps_run, ... of a training stage")
    progress: StageProgress | None = Field(None, description="step, total, ETA, loss, PSNR while the stage trains")
    error: str | None = None


class MlflowOut(BaseModel):
    tracking_uri: str | None = None
    experiment_id: str | None = None
    parent_run_id: str | None = None
    parent_url: str | None = None
    ui_hint: str | None = Field(None, description="how to open a local store when there is no UI server")


class JobOut(BaseModel):
    id: str
    name: str | None = None
    owner: str
    state: JobStateName
    reason: str | None = None
    sweep_id: str | None = None
    overrides: list[str]
    created_at: dt.datetime
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None
    seconds: float | None = None
    progress: dict[str, int] = Field(description="stage counts by state")
    stages: list[StageOut]
    mlflow: MlflowOut
    results: dict[str, Any] | None = Field(None, description="the results table, once the job succeeded")
    links: dict[str, str]


class JobSummary(BaseModel):
    id: str
    name: str | None = None
    state: JobStateName
    reason: str | None = None
    created_at: dt.datetime
    progress: dict[str, int]
    overrides: list[str]
    links: dict[str, str]


class JobList(BaseModel):
    items: list[JobSummary]
    total: int
    limit: int
    offset: int


class SweepOut(BaseModel):
    id: str
    created_at: dt.datetime
    state: JobStateName = Field(description="queued/running while any job is; then failed if any failed, ...")
    jobs: list[JobSummary]
    links: dict[str, str]


class LogOut(BaseModel):
    job_id: str
    lines: list[str]


class SceneOut(BaseModel):
    name: str
    kind: Literal["simulated", "dataset"]
    description: str | None = None
    use: str = Field(description="how to select it in a job request")


class SceneList(BaseModel):
    items: list[SceneOut]
    data_root_configured: bool


class HealthOut(BaseModel):
    status: Literal["ok", "degraded"]
    database: str
    embedded_worker: str | None = None


class ErrorItem(BaseModel):
    model_config = ConfigDict(extra="allow")  # FastAPI's own body errors add "input", "ctx"

    loc: list[str | int]
    msg: str
    type: str
    field: str | None = Field(None, description="the config key (or request field) at fault")


class ErrorOut(BaseModel):
    """401, 404, 409, 413: one message."""

    detail: str


class ValidationErrorOut(BaseModel):
    """422: what is wrong, field by field."""

    detail: list[ErrorItem]
