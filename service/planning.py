"""From an HTTP request to job records: overrides -> composed config -> stage plan.

Validation is the Hydra composition the CLI does (``pipelines.config.compose_config``, made
fast by :mod:`service.composition`), plus what a shared server must refuse and a laptop
need not (:mod:`service.overrides`: what a request may set; :mod:`service.limits`: sizes,
numbers, strings).  Every refusal is a :class:`RequestInvalid` naming the field and the
reason (-> HTTP 422), raised before anything is stored.
"""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from typing import Any

from pipelines.config.validation import plain_copy
from service.composition import Composer
from service.errors import RequestInvalid
from service.limits import check_body, check_config, check_override_values, sweep_size
from service.overrides import (
    MAX_OVERRIDES,
    unquote,
    check_override,
    config_to_overrides,
    fingerprint,
    normalise,
    reject_sweep_syntax,
    render_value,
    resolve_dataset,
)
from service.settings import Settings
from service.store import NewJob, NewStage

__all__ = ["Planner", "RequestInvalid", "check_body", "fingerprint"]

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
        self._fingerprint: tuple[float, tuple] | None = None
        self._lpips: dict[Any, tuple[float, dict[str, Any]]] = {}
        self.composer = Composer(settings.conf_dir)

    FINGERPRINT_SECONDS = 1.0  # how stale the conf/ folder's fingerprint may be

    def _conf_fingerprint(self) -> tuple:
        """The conf/ folder's files, sizes and times: an edited file means new compositions.
        Walked at most once a second (twice a request, it was a tenth of a submission's time)."""
        now = time.monotonic()
        cached = self._fingerprint
        if cached is not None and now - cached[0] < self.FINGERPRINT_SECONDS:
            return cached[1]
        root = self.settings.conf_dir
        stamp = tuple(sorted((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*.yaml")))
        self._fingerprint = (now, stamp)
        return stamp

    def _lpips_key(self, cfg: dict[str, Any]) -> dict[str, Any]:
        """``lpips_weights_fingerprint`` of the config's weights (the evaluate stages' keys), looked
        up at most once a second like the conf/ folder (finding the files is ~20 stat calls):
        weights installed while the API runs count from the next second on."""
        from moenerf.metrics.lpips_weights import lpips_weights_fingerprint

        weights = (cfg.get("eval") or {}).get("lpips_weights")
        now = time.monotonic()
        cached = self._lpips.get(weights)
        if cached is None or now - cached[0] >= self.FINGERPRINT_SECONDS:
            cached = self._lpips[weights] = (now, lpips_weights_fingerprint(weights))
        return plain_copy(cached[1])

    def _compose(self, overrides: list[str]) -> dict[str, Any]:
        """``compose_config`` (pure, but ~1 s of Hydra work), memoised per override list and
        state of the conf/ folder: retries and sweeps over the same points compose once, and
        concurrent requests for one config wait for a single composition."""
        return self._compose_text(overrides)[0]

    def _compose_text(self, overrides: list[str]) -> tuple[dict[str, Any], str]:
        """``_compose``'s config and its ``json.dumps`` text (what the cache holds)."""
        from pipelines.config import ConfigValidationError

        overrides = normalise(overrides)
        stamp = self._conf_fingerprint()
        key = (tuple(overrides), stamp)
        with self._cache_lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return json.loads(hit), hit
            pending = self._inflight.get(key)
            owner = pending is None
            if owner:  # the first request for this key composes; concurrent ones wait for it
                pending = self._inflight[key] = Future()
        if not owner:
            result = pending.result()
            if isinstance(result, RequestInvalid):
                raise RequestInvalid(result.field, result.reason)
            return json.loads(result), result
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
        # kept as the JSON the job store will hold: each hit decodes its own copy (json.loads is
        # C, ~5x faster than copying the dict in Python); the caller keeps this one
        frozen = cfg if isinstance(cfg, RequestInvalid) else json.dumps(cfg)
        with self._cache_lock:
            del self._inflight[key]
            if not isinstance(cfg, RequestInvalid):
                self._cache[key] = frozen
                while len(self._cache) > self.CACHE_SIZE:
                    self._cache.popitem(last=False)
        pending.set_result(frozen)
        if isinstance(cfg, RequestInvalid):
            raise cfg
        return cfg, frozen

    def builtin_scenes(self) -> list[dict[str, Any]]:
        return plain_copy(self._builtin_scenes())

    def _builtin_scenes(self) -> list[dict[str, Any]]:
        """The built-in scenes, shared (read only): per state of the conf/ folder."""
        from pipelines.config import list_builtin_scenes

        stamp = self._conf_fingerprint()
        cached = self._scenes
        if cached is None or cached[0] != stamp:
            cached = self._scenes = (stamp, list_builtin_scenes(self.settings.conf_dir))
        return cached[1]

    def _scene_options(self) -> set[str]:
        """The built-in scenes' options and ``folder`` (what ``scene=`` may name besides a dataset)."""
        return {s["option"] for s in self._builtin_scenes()} | {"folder"}

    def datasets(self) -> list[dict[str, Any]]:
        root = self.settings.datasets_root.resolve()
        out = []
        if root.is_dir():
            # a marker file of each dataset format (moenerf.data.formats.MARKERS): Blender, NSVF, LLFF
            folders = {m.parent for name in ("transforms_train.json", "intrinsics.txt", "poses_bounds.npy") for m in root.glob(f"**/{name}")}
            for folder in sorted(folders):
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
        scene_names = self._scene_options()
        for text in raw:
            key, value = check_override(text)
            bare = unquote(value)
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

    def _planned(self, overrides: list[str]) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any], str, list[str]]:
        """(config, stage specs, plan meta, the config's and each spec's ``json.dumps`` text)
        of composed overrides, memoised alongside the composition; not for dataset scenes,
        whose stage keys hash the files on disk now.  The texts are what the cache holds and
        what the job store writes: each is serialised once."""
        from pipelines.graph import build_plan

        key = (tuple(normalise(overrides)), self._conf_fingerprint())
        with self._cache_lock:
            hit = self._plans.get(key)
        if hit is not None:
            cfg_text, spec_texts, meta_text = hit
            return json.loads(cfg_text), [json.loads(t) for t in spec_texts], json.loads(meta_text), cfg_text, list(spec_texts)
        cfg, cfg_text = self._compose_text(overrides)
        check_config(cfg, overrides)
        # _compose returns validate()'s result: no second pass. Stage keys and meta never depend on the job's name
        plan = build_plan(cfg, validated=True, lpips_key=self._lpips_key(cfg))
        # the specs as StageSpec.to_dict gives them, uncopied: the cache keeps their text, not them
        specs = [{"name": s.name, "kind": s.kind, "config": s.config, "deps": s.deps, "key": s.key, "runtime": s.runtime}
                 for s in plan.stages]
        spec_texts = [json.dumps(s) for s in specs]
        meta = dict(plan.meta)
        if (cfg.get("scene") or {}).get("kind") != "dataset":
            frozen = (cfg_text, tuple(spec_texts), json.dumps(meta))  # as in _compose: hits decode their own copy
            with self._cache_lock:
                self._plans[key] = frozen
                while len(self._plans) > self.CACHE_SIZE:
                    self._plans.popitem(last=False)
        return cfg, specs, meta, cfg_text, spec_texts

    def plan(self, user_overrides: list[str], request: dict[str, Any], name: str | None,
             shown: list[str] | None = None) -> NewJob:
        """``user_overrides`` composed with the server's; the job record keeps ``shown``."""
        check_override_values(user_overrides)
        cfg, specs, meta, cfg_text, spec_texts = self._planned(user_overrides + self.server_overrides())
        if name:
            cfg["name"] = meta["name"] = name
            cfg_text = None  # the config changed: the store serialises it
        stages = [NewStage(name=s["name"], kind=s["kind"], key=s["key"], deps=list(s["deps"]), spec=s, spec_json=text)
                  for s, text in zip(specs, spec_texts)]
        return NewJob(request=request, overrides=list(user_overrides if shown is None else shown), config=cfg,
                      stages=stages, name=name or meta.get("name"), plan_meta=meta, config_json=cfg_text)

    def plan_job(self, body: dict[str, Any]) -> NewJob:
        check_body(body)
        shown, overrides = self._overrides(body)
        reject_sweep_syntax(overrides)
        return self.plan(overrides, body, body.get("name"), shown)

    # what the API's routes call: ``prefetch`` as a request arrives, ``resolve`` in its turn
    # (service.plan_process.RemotePlanner plans in a process of its own between the two)
    def prefetch(self, method: str, body: dict[str, Any]) -> Any:
        """Nothing to send ahead: this planner plans in the caller's thread, in ``resolve``."""
        return None

    def resolve(self, method: str, body: dict[str, Any], ticket: Any) -> list[NewJob]:
        """The jobs of ``body``: ``plan_job`` (one) or ``plan_sweep`` (``method``)."""
        return self.plan_sweep(body) if method == "plan_sweep" else [self.plan_job(body)]

    def close(self) -> None:
        """Nothing to stop."""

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
