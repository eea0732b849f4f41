"""Self-describing checkpoints: class, constructor arguments and state, so a
field loads without the config that made it (TensoRF's habit)."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import torch

from moenerf.fields.base import Field

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read back (empty, truncated, not a checkpoint); the
    message is one line naming the file."""


def read_payload(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """``torch.load`` a checkpoint, turning every way a torn or foreign file fails (EOFError,
    an unpickling or zip error, a missing key) into one :class:`CheckpointError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty checkpoint file (0 bytes)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 -- torch.load fails in many ways on a torn file
        reason = " ".join(str(e).split())[:160] or type(e).__name__
        raise CheckpointError(f"{path}: unreadable checkpoint (truncated or not a checkpoint: {reason})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: not a moenerf checkpoint (holds a {type(payload).__name__})")
    missing = [k for k in required if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: not a moenerf checkpoint of this kind (missing {', '.join(missing)})")
    return payload


def field_record(field: Field, with_state: bool = True) -> dict[str, Any]:
    """Class, family, constructor arguments and (``with_state``) the state dict.  Without the
    state it is the record a composite field (a mixture) keeps of a part whose state its own
    state dict already holds."""
    cls = type(field)
    record: dict[str, Any] = {
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "family": field.family,
        "kwargs": field.init_kwargs(),
    }
    if with_state:
        record["state_dict"] = {k: v.detach().cpu().clone() for k, v in field.state_dict().items()}
    return record


def field_from_record(record: dict[str, Any], map_location: str | torch.device = "cpu") -> Field:
    """The field a record describes; a record without ``state_dict`` gives a freshly built one."""
    module_name, _, cls_name = record["class"].rpartition(".")
    cls = getattr(importlib.import_module(module_name), cls_name)
    field = cls(**record["kwargs"])
    if "state_dict" in record:
        field.load_state_dict(record["state_dict"])
    return field.to(map_location)


def field_from_payload_record(record: Any, map_location: str | torch.device, path: Path) -> Field:
    """:func:`field_from_record` with a record that does not fit its class reported as one line."""
    try:
        return field_from_record(record, map_location)
    except (KeyError, TypeError, AttributeError, ImportError, RuntimeError) as e:
        reason = " ".join(str(e).split())[:160] or type(e).__name__
        raise CheckpointError(f"{path}: the field in this checkpoint cannot be rebuilt ({reason})") from None


def save_checkpoint(path: str | Path, field: Field, **extra: Any) -> None:
    """Write atomically (temp file + rename) so a kill mid-write never leaves a torn checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format_version": FORMAT_VERSION, "field": field_record(field), **extra}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[Field, dict[str, Any]]:
    path = Path(path)
    payload = read_payload(path, ("field",))
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {payload.get('format_version')!r}, expected {FORMAT_VERSION}")
    field = field_from_payload_record(payload["field"], map_location, path)
    extra = {k: v for k, v in payload.items() if k not in ("field", "format_version")}
    return field, extra
