"""The results table of a finished job, read from its stage rows (no MLflow, no torch)."""

from __future__ import annotations

from typing import Any

from service.store import Job


def collect_results(job: Job) -> dict[str, Any]:
    """The report's rows (scalar columns), else each evaluation's metrics; the report's files."""
    by_kind: dict[str, list] = {}
    for stage in job.stages:
        by_kind.setdefault(stage.kind, []).append(stage)
    report = next((st.outputs for st in by_kind.get("report", []) if st.outputs), None)
    rows: list[dict[str, Any]] = []
    if report and isinstance(report.get("models"), list):
        for model in report["models"]:
            if isinstance(model, dict):
                rows.append({k: v for k, v in model.items() if isinstance(v, (str, int, float, bool, type(None)))})
    else:
        for stage in by_kind.get("evaluate", []):
            out = stage.outputs or {}
            rows.append({"model": out.get("model", stage.name), **(out.get("metrics") or {})})
    files = {}
    if report:
        files = {k: v for k, v in (report.get("files") or {}).items() if isinstance(v, str)}
    return {"table": rows, "report_files": files}
