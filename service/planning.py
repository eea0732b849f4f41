"""From an HTTP request to job records: overrides -> composed config -> stage plan.

Validation is the Hydra composition the CLI does (``pipelines.config.compose_config``), plus
what a shared server must refuse and a laptop need not:

- keys the server owns: ``workdir``, ``cache`` (a redelivered stage relies on it), the
  tracking store, ``hydra.*``, and every path-valued key (``scene.path``,
  ``eval.lpips_weights``) -- datasets are chosen by name, under the data root;
- values that reach outside the request: ``${...}`` interpolations (``${oc.env:...}``
  would copy the server's environment into the job record) and anything path-like;
- a dataset name that is absolute, has ``..``, or resolves (symlinks included) outside
  the data root.

Every refusal is a :class:`RequestInvalid` naming the field and the reason (-> HTTP 422).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
import threading
from collections import OrderedDict
from concurrent.futures import Future
from pathlib import Path, PurePosixPath
from typing import Any

from service.store import NewJob, NewStage
from service.composition import Composer
from service.errors import RequestInvalid
from service.limits import check_body, check_config, check_override_values, sweep_size
from service.settings import Settings

__all__ = ["Planner", "RequestInvalid", "check_body", "fingerprint"]

SERVER_KEYS = ("workdir", "cache", "hydra", "tracking.uri", "tracking.artifact_location", "tracking.enabled",
               "scene.path", "eval.lpips_weights")
SERVER_GROUPS = ("tracking", "hydra")  # config groups a request may not select
_KEY = re.compile(r"^(\+\+|\+)?[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*$")
_BARE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
_DATASET_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
MAX_OVERRIDES = 200
MAX_OVERRIDE_LEN = 500


# ---- structured JSON -> overrides ---------------------------------------------------------------


def render_value(value: Any, field: str) -> str:
    """A JSON value in Hydra's override grammar (strings quoted unless plainly bare)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise RequestInvalid(field, "must be a finite number")
        return repr(value)
    if isinstance(value, str):
        if _BARE.match(value) and value.lower() not in ("null", "true", "false", "nan", "inf"):
            return value
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(value, list):
        return "[" + ",".join(render_value(v, field) for v in value) + "]"
    if isinstance(value, dict):
        items = []
        for k, v in value.items():
            if not isinstance(k, str) or not _BARE.match(k):
                raise RequestInvalid(field, f"key {k!r} is not a plain name")
            items.append(f"{k}:{render_value(v, f'{field}.{k}')}")
        return "{" + ",".join(items) + "}"
    raise RequestInvalid(field, f"unsupported value type {type(value).__name__}")


def config_to_overrides(config: dict[str, Any], prefix: str = "") -> list[str]:
    """``{"moe": {"num_experts": 4}, "scene": "glossy"}`` -> ``["moe.num_experts=4", "scene=glossy"]``."""
    out: list[str] = []
    for key, value in config.items():
        if not isinstance(key, str) or not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", key):
            raise RequestInvalid(f"config.{prefix}{key}", "is not a plain config key")
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.extend(config_to_overrides(value, dotted + "."))
        else:
            out.append(f"{dotted}={render_value(value, dotted)}")
    return out


# ---- checks ---------------------------------------------------------------------------------------


def split_override(text: str, field: str = "overrides") -> tuple[str, str]:
    if not isinstance(text, str):
        raise RequestInvalid(field, "overrides are strings")
    if len(text) > MAX_OVERRIDE_LEN:
        raise RequestInvalid(field, f"override longer than {MAX_OVERRIDE_LEN} characters")
    if text.strip().startswith("~"):
        raise RequestInvalid(text.strip().lstrip("~").partition("=")[0], "deleting config keys is not allowed")
    if "=" not in text:
        raise RequestInvalid(field, f"{text[:80]!r} is not key=value")
    key, _, value = text.partition("=")
    key = key.strip()
    if "/" in key:
        raise RequestInvalid(key, "config group paths are not allowed")
    if not _KEY.match(key):
        raise RequestInvalid(key or field, "is not a valid config key")
    return key.lstrip("+"), value


def check_override(text: str) -> tuple[str, str]:
    key, value = split_override(text)
    for owned in SERVER_KEYS:
        if key == owned or key.startswith(owned + "."):
            hint = "; choose a dataset by name with scene=NAME or the dataset field" if owned == "scene.path" else ""
            raise RequestInvalid(key, f"is set by the server, not by a request{hint}")
    if key in SERVER_GROUPS:
        raise RequestInvalid(key, "is set by the server, not by a request")
    if "${" in value:
        raise RequestInvalid(key, "interpolations (${...}) are not allowed in a request")
    stripped = _unquote(value)
    if "/" in stripped or "\\" in stripped or stripped.startswith("~"):
        raise RequestInvalid(key, "path-like values are not allowed; datasets are referenced by name")
    return key, value


def _unquote(value: str) -> str:
    """The string a (possibly quoted) override value stands for."""
    v = value.strip()
    if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"":
        return re.sub(r"\\(.)", r"\1", v[1:-1])
    return v


def resolve_dataset(data_root: Path, name: str, field: str = "dataset") -> Path:
    """``name`` -> the dataset folder under ``data_root``; 422 for anything escaping it."""
    if not isinstance(name, str) or not name:
        raise RequestInvalid(field, "must be a non-empty dataset name")
    if name.startswith(("/", "\\", "~")) or re.match(r"^[A-Za-z]:", name):
        raise RequestInvalid(field, "must be a name under the data root, not an absolute path")
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if any(part == ".." for part in parts):
        raise RequestInvalid(field, "must not contain '..'")
    if not parts or not all(_DATASET_PART.match(part) for part in parts):
        raise RequestInvalid(field, "dataset names are letters, digits, '.', '_', '-' (and '/' between folders)")
    root = data_root.resolve()
    target = (root / Path(*parts)).resolve()  # follows symlinks
    if not target.is_relative_to(root) or target == root:
        raise RequestInvalid(field, f"dataset {name!r} resolves outside the data root")
    if not target.is_dir():
        raise RequestInvalid(field, f"unknown dataset {name!r} (no such folder under the data root)")
    if not (target / "transforms_train.json").is_file():
        raise RequestInvalid(field, f"dataset {name!r} is not a Blender-format folder (no transforms_train.json)")
    return target


def reject_sweep_syntax(overrides: list[str]) -> None:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:  # noqa: BLE001 - the parser names the bad token
        raise RequestInvalid("overrides", str(exc).strip().splitlines()[0]) from None
    for item in parsed:
        if item.is_sweep_override():
            raise RequestInvalid(item.get_key_element(), "is a sweep (several values); submit it to /sweeps")


def normalise(overrides: list[str]) -> list[str]:
    """One spelling per config: the last override of each key wins (as in Hydra), and keys are
    sorted (Hydra applies config-group choices before values, whatever their order)."""
    last: dict[str, str] = {}
    for text in overrides:
        key = text.partition("=")[0].strip()
        last.pop(key, None)
        last[key] = text.strip()
    return [last[key] for key in sorted(last)]


def fingerprint(kind: str, body: dict[str, Any]) -> str:
    blob = json.dumps({"kind": kind, "body": body}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


# ---- the planner ----------------------------------------------------------------------------------


class Planner:
    """Turns request bodies into ``NewJob`` records (one per job of a sweep)."""

    CACHE_SIZE = 256

    def __init__(self, settings: Settings):
        self.settings = settings
        self._cache: OrderedDict[tuple, dict[str, Any]] = OrderedDict()
        self._plans: OrderedDict[tuple, tuple] = OrderedDict()
        self._inflight: dict[tuple, Future] = {}
        self._cache_lock = threading.Lock()
        self._scenes: tuple[tuple, list[dict[str, Any]]] | None = None
        self.composer = Composer(settings.conf_dir)

    def _conf_fingerprint(self) -> tuple:
        root = self.settings.conf_dir
        return tuple(sorted((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*.yaml")))

    def _compose(self, overrides: list[str]) -> dict[str, Any]:
        """``compose_config`` (pure, but ~1 s of Hydra work), memoised per override list and
        state of the conf/ folder: retries and sweeps over the same points compose once, and
        concurrent requests for one config wait for a single composition."""
        from pipelines.config import ConfigValidationError

        overrides = normalise(overrides)
        stamp = self._conf_fingerprint()
        key = (tuple(overrides), stamp)
        with self._cache_lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return copy.deepcopy(hit)
            pending = self._inflight.get(key)
            owner = pending is None
            if owner:  # the first request for this key composes; concurrent ones wait for it
                pending = self._inflight[key] = Future()
        if not owner:
            result = pending.result()
            if isinstance(result, RequestInvalid):
                raise RequestInvalid(result.field, result.reason)
            return copy.deepcopy(result)
        try:
            cfg: dict[str, Any] | RequestInvalid = self.composer.compose(overrides, stamp)
        except ConfigValidationError as exc:
            cfg = RequestInvalid(exc.field, exc.reason)
        except (ArithmeticError, RecursionError, MemoryError, ValueError, TypeError) as exc:
            # composition or validation choked on a value no check above anticipated: the
            # request cannot run, which is the caller's 422, not the server's 500
            cfg = RequestInvalid("overrides", f"cannot be composed: {type(exc).__name__}: {str(exc)[:200]}")
        except BaseException as exc:
            with self._cache_lock:
                del self._inflight[key]
            pending.set_exception(exc)
            raise
        with self._cache_lock:
            del self._inflight[key]
            if not isinstance(cfg, RequestInvalid):
                self._cache[key] = copy.deepcopy(cfg)
                while len(self._cache) > self.CACHE_SIZE:
                    self._cache.popitem(last=False)
        pending.set_result(cfg)
        if isinstance(cfg, RequestInvalid):
            raise cfg
        return cfg

    def builtin_scenes(self) -> list[dict[str, Any]]:
        from pipelines.config import list_builtin_scenes

        stamp = self._conf_fingerprint()
        cached = self._scenes
        if cached is None or cached[0] != stamp:
            cached = self._scenes = (stamp, list_builtin_scenes(self.settings.conf_dir))
        return copy.deepcopy(cached[1])

    def datasets(self) -> list[dict[str, Any]]:
        root = self.settings.datasets_root.resolve()
        out = []
        if root.is_dir():
            for marker in sorted(root.glob("**/transforms_train.json")):
                folder = marker.parent
                if not folder.resolve().is_relative_to(root) or folder == root:
                    continue  # a symlink pointing outside the data root is not offered
                out.append({"name": folder.relative_to(root).as_posix()})
                if len(out) >= 1000:
                    break
        return out

    def request_overrides(self, body: dict[str, Any]) -> list[str]:
        """The user's overrides (list + structured config + dataset), checked, in order; a
        dataset becomes ``scene=folder scene.path=<its folder>``."""
        return self._overrides(body)[1]

    def display_overrides(self, body: dict[str, Any]) -> list[str]:
        """The same, with datasets by name (what job records show: no server path)."""
        return self._overrides(body)[0]

    def _overrides(self, body: dict[str, Any]) -> tuple[list[str], list[str]]:
        raw = list(body.get("overrides") or [])
        if len(raw) > MAX_OVERRIDES:
            raise RequestInvalid("overrides", f"more than {MAX_OVERRIDES} overrides")
        config = body.get("config")
        if config:
            raw += config_to_overrides(config)
        out: list[str] = []
        shown: list[str] = []
        scene_names = {s["option"] for s in self.builtin_scenes()} | {"folder"}
        for text in raw:
            key, value = check_override(text)
            bare = _unquote(value)
            if key == "scene" and bare not in scene_names:
                # not a built-in scene: a dataset under the data root, or an unknown scene
                if self._is_dataset_name(bare):
                    path = resolve_dataset(self.settings.datasets_root, bare, "scene")
                    out += ["scene=folder", f"scene.path={render_value(str(path), 'scene')}"]
                    shown.append(f"scene={bare}")
                    continue
            out.append(text.strip())
            shown.append(text.strip())
        if body.get("dataset"):
            path = resolve_dataset(self.settings.datasets_root, body["dataset"])
            out += ["scene=folder", f"scene.path={render_value(str(path), 'dataset')}"]
            shown.append(f"dataset={body['dataset']}")
        return shown, out

    def _is_dataset_name(self, name: str) -> bool:
        try:
            resolve_dataset(self.settings.datasets_root, name, "scene")
        except RequestInvalid as exc:
            if "unknown dataset" in exc.reason:
                return False  # let composition report the unknown scene with the known ones
            raise
        return True

    def server_overrides(self) -> list[str]:
        return [f"workdir={render_value(str(self.settings.work_root), 'workdir')}", "cache=true"]

    PRESETS = ([], ["experiment=tiny"], ["experiment=quick"], ["experiment=paper"])

    def prewarm(self) -> None:
        """Compose the presets' config-group choices once (a background thread at startup):
        the first request of each then costs a value update, not a full Hydra composition."""
        for overrides in self.PRESETS:
            try:
                self._planned(list(overrides) + self.server_overrides())
            except Exception:  # noqa: BLE001 - a broken preset is reported to the request that uses it
                pass

    def _planned(self, overrides: list[str]) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
        """(config, stage specs, plan meta) of composed overrides, memoised alongside the
        composition; not for dataset scenes, whose stage keys hash the files on disk now."""
        from pipelines.graph import build_plan

        key = (tuple(normalise(overrides)), self._conf_fingerprint())
        with self._cache_lock:
            hit = self._plans.get(key)
        if hit is not None:
            return copy.deepcopy(hit)
        cfg = self._compose(overrides)
        check_config(cfg, self.settings.conf_dir)
        plan = build_plan(cfg)  # stage keys and meta never depend on the job's name
        result = (cfg, [s.to_dict() for s in plan.stages], dict(plan.meta))
        if (cfg.get("scene") or {}).get("kind") != "dataset":
            with self._cache_lock:
                self._plans[key] = copy.deepcopy(result)
                while len(self._plans) > self.CACHE_SIZE:
                    self._plans.popitem(last=False)
        return result

    def plan(self, user_overrides: list[str], request: dict[str, Any], name: str | None,
             shown: list[str] | None = None) -> NewJob:
        """``user_overrides`` composed with the server's; the job record keeps ``shown``."""
        check_override_values(user_overrides)
        cfg, specs, meta = self._planned(user_overrides + self.server_overrides())
        if name:
            cfg["name"] = meta["name"] = name
        stages = [NewStage(name=s["name"], kind=s["kind"], key=s["key"], deps=list(s["deps"]), spec=s) for s in specs]
        return NewJob(request=request, overrides=list(user_overrides if shown is None else shown), config=cfg,
                      stages=stages, name=name or meta.get("name"), plan_meta=meta)

    def plan_job(self, body: dict[str, Any]) -> NewJob:
        check_body(body)
        shown, overrides = self._overrides(body)
        reject_sweep_syntax(overrides)
        return self.plan(overrides, body, body.get("name"), shown)

    def plan_sweep(self, body: dict[str, Any]) -> list[NewJob]:
        """One job per point of the grid (and of any Hydra sweep syntax in ``overrides``)."""
        from pipelines.config import ConfigValidationError, expand_sweep

        check_body(body)
        grid = body.get("grid") or {}
        # the size first, from the axes' lengths: nothing is expanded before it is known to fit
        sweep_size(list(body.get("overrides") or []), grid, self.settings.max_sweep_jobs)
        axes: list[list[str]] = []
        for key, values in grid.items():
            check_override(f"{key}=0")  # the key must be one a request may set
            if not isinstance(values, list) or not values:
                raise RequestInvalid(f"grid.{key}", "must be a non-empty list of values")
            axes.append([f"{key}={render_value(v, f'grid.{key}')}" for v in values])
        base = dict(body)
        base_overrides = list(body.get("overrides") or [])
        try:
            points = expand_sweep(base_overrides) if base_overrides else [[]]
        except ConfigValidationError as exc:
            raise RequestInvalid(exc.field, exc.reason) from None
        total = len(points) * math.prod(len(a) for a in axes)
        if total > self.settings.max_sweep_jobs:
            raise RequestInvalid("grid", f"{total} jobs; at most {self.settings.max_sweep_jobs} per sweep")
        jobs = []
        for point in points:
            for combo in itertools.product(*axes) if axes else [()]:
                job_body = {**base, "overrides": [*point, *combo]}
                job_body.pop("grid", None)
                label = ",".join(o for o in combo) or None
                name = f"{body['name']}[{label}]" if body.get("name") and label else body.get("name")
                shown, overrides = self._overrides(job_body)
                jobs.append(self.plan(overrides, job_body, name, shown))
        return jobs
