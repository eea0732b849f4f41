"""A run folder belongs to the command that made it: resuming with another configuration would
mix two runs (a dense checkpoint resumed under ``--expert tensorf``, results labelled with one
and computed by the other), so a differing configuration is refused, naming the keys."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# settings that change how a run reports or when it stops, not what a step computes: a run
# resumed with another value is the same run
NEUTRAL_KEYS = frozenset({
    "train.progress", "train.log_every", "train.checkpoint_every", "train.checkpoint_seconds",
    "train.checkpoint_fraction", "train.max_seconds", "train.nonfinite",
})
NEUTRAL_PREFIXES = ("eval.",)  # evaluation settings: the trained field is the same


class RunFolderMismatch(ValueError):
    """A run folder holds a run made with another configuration."""


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: value}


def _normal(key: str, value: Any) -> Any:
    if key == "data" and isinstance(value, str):
        return str(Path(value).resolve())  # the same folder spelled two ways is the same data
    if isinstance(value, tuple):
        return list(value)
    return value


def config_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Dotted keys whose values differ or that only the old config has, neutral keys left out.
    A key only the new config has is a setting an older version did not record: not a
    difference (another command still differs elsewhere: ``expert`` against ``experts``...)."""
    a, b = _flatten(json.loads(json.dumps(old))), _flatten(json.loads(json.dumps(new)))
    keys = sorted(a)
    return [k for k in keys
            if k not in NEUTRAL_KEYS and not k.startswith(NEUTRAL_PREFIXES)
            and _normal(k, a.get(k, "<absent>")) != _normal(k, b.get(k, "<absent>"))]


def check_same_run(run_json: Path, new: dict[str, Any]) -> None:
    """Raise :class:`RunFolderMismatch` if ``run_json`` exists and records another configuration."""
    if not run_json.is_file():
        return
    try:
        old = json.loads(run_json.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RunFolderMismatch(f"{run_json}: unreadable ({e}); use --force-new to start the run over") from None
    diff = config_differences(old, new)
    if diff:
        shown = ", ".join(f"{k} ({_show(old, k)} -> {_show(new, k)})" for k in diff[:4])
        more = f" and {len(diff) - 4} more" if len(diff) > 4 else ""
        raise RunFolderMismatch(
            f"{run_json.parent}: this run folder was made by another command, differing in {shown}{more}; "
            "use another --out, or --force-new to discard its checkpoint and results and start over"
        )


def _show(config: dict[str, Any], key: str) -> str:
    value = _flatten(json.loads(json.dumps(config))).get(key, "<absent>")
    text = json.dumps(value) if not isinstance(value, str) else value
    return text if len(text) <= 40 else text[:37] + "..."
