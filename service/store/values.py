"""Plain values crossing the store's boundary (no ORM session attached) and its errors."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

@dataclass
class NewStage:
    name: str
    kind: str
    key: str
    deps: list[str]
    # None when only ``spec_json`` came (a plan from the plan server): decoded where needed
    spec: dict[str, Any] | None
    # ``json.dumps(spec)`` when the planner has it already (its cache holds it): the store
    # writes it instead of serialising ``spec`` again; it must be exactly that text
    spec_json: str | None = field(default=None, repr=False, compare=False)

    def spec_value(self) -> dict[str, Any]:
        return self.spec if self.spec is not None else json.loads(self.spec_json)

@dataclass
class NewJob:
    request: dict[str, Any]
    overrides: list[str]
    config: dict[str, Any] | None  # None when only ``config_json`` came, as NewStage.spec
    stages: list[NewStage]
    name: str | None = None
    plan_meta: dict[str, Any] = field(default_factory=dict)
    config_json: str | None = field(default=None, repr=False, compare=False)  # json.dumps(config), as spec_json

    def config_value(self) -> dict[str, Any]:
        return self.config if self.config is not None else json.loads(self.config_json)

@dataclass
class NewSubmission:
    """What ``JobStore.submit_many`` stores: one job, or a sweep's jobs (``sweep_request`` set),
    and the Idempotency-Key it came with (``fingerprint``: of the request, ``planning.fingerprint``)."""

    owner_hash: str
    owner_name: str
    jobs: list[NewJob]
    idempotency_key: str | None = None
    fingerprint: str = ""
    sweep_request: dict[str, Any] | None = None

@dataclass
class Submission:
    created: bool
    job_ids: list[str]
    sweep_id: str | None = None
    jobs: list[Any] | None = None  # a created submission's job records (plain objects); None on a replay

@dataclass
class StartDecision:
    """What a stage task does next: run | done | wait | stale | skip | give_up."""

    action: str
    reason: str = ""
    outputs: dict[str, Any] | None = None
    attempt: int = 0
    inputs: dict[str, dict[str, Any]] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)

class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with a different request."""

class NotFound(Exception):
    pass

class Conflict(Exception):
    pass

