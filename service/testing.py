"""Stand-ins for the pipelines, for tests and the load bench (never used by a deployment).

- :class:`FakePlanner`: the service's request checks (server-owned keys, dataset names) but
  a tiny stage graph instead of Hydra composition (which costs ~1 s per request).
- :func:`fake_run_stage`: a stage runner with the real one's contract -- idempotent through
  a cache entry, resumable from a step checkpoint -- that sleeps instead of training.  Workers
  in other processes use it through ``MOENERF_STAGE_RUNNER=service.testing:fake_run_stage``.

Knobs of a fake job are overrides: ``fake.experts=N`` (pretrain stages), ``fake.steps=S``,
``fake.step_seconds=T``, ``fake.fail=<stage name, "/" as "_">`` (that stage raises),
``fake.crash=<stage name>`` (that stage SIGKILLs the process running it).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from service.store import NewJob, NewStage
from service.planning import Planner, RequestInvalid

EXECUTIONS_LOG = "fake-executions.jsonl"


def _key(kind: str, config: dict[str, Any], deps: list[str]) -> str:
    return hashlib.sha256(json.dumps([kind, config, deps], sort_keys=True).encode()).hexdigest()


def fake_plan(options: dict[str, Any]) -> list[NewStage]:
    """scene -> pretrain/expert{i} (parallel) -> finetune/top1 (fan-in) -> evaluate/top1 -> report."""
    experts = int(options.get("experts", 2))
    steps = int(options.get("steps", 3))
    step_seconds = float(options.get("step_seconds", 0.0))
    fail = options.get("fail")
    crash = options.get("crash")
    seed = options.get("seed", 0)
    stages: list[NewStage] = []
    keys: dict[str, str] = {}

    def add(name: str, kind: str, deps: list[str], train: bool = False) -> None:
        config = {"seed": seed, "fail": fail == name.replace("/", "_"), "steps": steps if train else 1,
                  "step_seconds": step_seconds, "crash": crash == name.replace("/", "_")}
        key = _key(kind, config, [keys[d] for d in deps])
        keys[name] = key
        spec = {"name": name, "kind": kind, "config": config, "deps": deps, "key": key, "runtime": {}}
        stages.append(NewStage(name=name, kind=kind, key=key, deps=deps, spec=spec))

    add("scene", "scene", [])
    for i in range(experts):
        add(f"pretrain/expert{i}", "pretrain", ["scene"], train=True)
    add("finetune/top1", "finetune", ["scene", *[f"pretrain/expert{i}" for i in range(experts)]], train=True)
    add("evaluate/top1", "evaluate", ["scene", "finetune/top1"])
    add("report", "report", ["evaluate/top1", "finetune/top1"])
    return stages


class FakePlanner(Planner):
    """The real request checks, a fake plan (``fake.*`` overrides pick its shape)."""

    def _builtin_scenes(self) -> list[dict[str, Any]]:
        return [{"option": "diffuse", "name": "diffuse", "description": "fake"}]

    def prewarm(self) -> None:
        """Nothing to compose."""

    def plan(self, user_overrides: list[str], request: dict[str, Any], name: str | None,
             shown: list[str] | None = None) -> NewJob:
        options: dict[str, Any] = {}
        for text in user_overrides:
            key, _, value = text.partition("=")
            key = key.lstrip("+")
            if key.startswith("fake."):
                options[key[5:]] = value
            elif key == "seed":
                options["seed"] = value
            elif key == "scene" and value not in ("diffuse", "folder"):
                raise RequestInvalid("scene", f"unknown scene {value!r}; known: diffuse, folder")
        stages = fake_plan(options)
        meta = {"name": name or "fake", "scene": "diffuse", "family": "fake", "num_experts": int(options.get("experts", 2)),
                "lambda_aux": 0.0, "top_k": [1], "code_version": "fake"}
        return NewJob(request=request, overrides=list(shown or user_overrides), config={"fake": options, "name": name},
                      stages=stages, name=name, plan_meta=meta)


def _executions(workdir: Path) -> Path:
    return workdir / EXECUTIONS_LOG


def read_executions(workdir: str | Path) -> list[dict[str, Any]]:
    path = _executions(Path(workdir))
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def fake_run_stage(spec: dict[str, Any], inputs: dict[str, dict[str, Any]], workdir: str,
                   tracking: dict[str, Any] | None = None) -> dict[str, Any]:
    """Sleeps ``steps x step_seconds``, checkpointing the step after each one; a cached key
    returns at once; every real execution appends a line to ``fake-executions.jsonl``
    (start and end time, start step, pid) so tests can see overlaps and resumes."""
    root = Path(workdir)
    stage_dir = root / "fake-stages" / spec["key"][:16]
    stage_dir.mkdir(parents=True, exist_ok=True)
    done = stage_dir / "outputs.json"
    if done.is_file():
        return {**json.loads(done.read_text()), "cached": True}
    missing = [d for d in spec["deps"] if d not in inputs]
    if missing:
        raise ValueError(f"missing inputs {missing}")
    config = spec["config"]
    ckpt = stage_dir / "checkpoint.json"
    start_step = json.loads(ckpt.read_text())["step"] if ckpt.is_file() else 0
    started = time.time()
    record = {"stage": spec["name"], "key": spec["key"], "pid": os.getpid(), "start_step": start_step, "start": started}
    with open(_executions(root), "a") as fh:
        fh.write(json.dumps({**record, "event": "start"}) + "\n")
    if config.get("fail"):
        raise RuntimeError(f"fake failure in {spec['name']}")
    if config.get("crash"):  # a poison stage: kills the process running it, every time
        os.kill(os.getpid(), signal.SIGKILL)
    steps = int(config.get("steps", 1))
    for step in range(start_step, steps):
        time.sleep(float(config.get("step_seconds", 0.0)))
        tmp = ckpt.with_suffix(".tmp")
        tmp.write_text(json.dumps({"step": step + 1}))
        tmp.replace(ckpt)
    outputs = {"name": spec["name"], "kind": spec["kind"], "key": spec["key"], "run_id": None,
               "inputs": sorted(inputs), "training": {"start_step": start_step, "steps_run": steps - start_step,
                                                      "final_step": steps}}
    if spec["kind"] == "evaluate":
        outputs["model"] = spec["name"].split("/", 1)[-1]
        outputs["metrics"] = {"psnr": 30.0 + len(inputs)}
    done.write_text(json.dumps(outputs))
    with open(_executions(root), "a") as fh:
        fh.write(json.dumps({**record, "event": "end", "end": time.time()}) + "\n")
    return {**outputs, "cached": False}


# ---- real processes for the services tests (Redis, PostgreSQL, workers, the API) -----------------

PG_ADMIN_URL = os.environ.get("MOENERF_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("MOENERF_TEST_REDIS", "redis://127.0.0.1:6379")


def stage_holders(db_url: str, job_id: str) -> dict[str, int]:
    """Stage name -> pid of the process on this host that holds the stage's lease, for the
    running stages of ``job_id``.  A stage process is a fork of the stage server, so its
    command line does not name its stage; its lease does (``host:pid:nonce``)."""
    from service.execution import owner_pid
    from service.store import JobStore

    store = JobStore(db_url)
    try:
        holders = {}
        for stage in store.get_job(job_id).stages:
            held = store.lock_owner(stage.key) if stage.state == "running" else None
            pid = owner_pid(held[0]) if held is not None else None
            if pid is not None:
                holders[stage.name] = pid
        return holders
    finally:
        store.dispose()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def services_available() -> str | None:
    """None when PostgreSQL and Redis answer on 127.0.0.1, else what is missing."""
    try:
        import redis

        redis.Redis.from_url(REDIS_URL, socket_timeout=2).ping()
    except Exception as exc:  # noqa: BLE001
        return f"no Redis at {REDIS_URL}: {type(exc).__name__}"
    try:
        import sqlalchemy

        with sqlalchemy.create_engine(PG_ADMIN_URL).connect() as conn:
            conn.execute(sqlalchemy.text("select 1"))
    except Exception as exc:  # noqa: BLE001
        return f"no PostgreSQL at {PG_ADMIN_URL}: {type(exc).__name__}"
    return None


@contextlib.contextmanager
def pg_database(prefix: str = "moenerf_test"):
    """A throwaway PostgreSQL database; yields its SQLAlchemy URL and drops it afterwards."""
    import sqlalchemy

    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = sqlalchemy.create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sqlalchemy.text(f'CREATE DATABASE "{name}"'))
    try:
        yield PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name
    finally:
        with admin.connect() as conn:
            conn.execute(sqlalchemy.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def flush_redis_db(url: str) -> None:
    import redis

    redis.Redis.from_url(url).flushdb()


class Proc:
    """A child process in its own process group (so a kill reaches its pool children too)."""

    def __init__(self, cmd: list[str], env: dict[str, str], log_path: Path, cwd: Path | None = None):
        self.cmd, self.log_path = cmd, log_path
        self._log = open(log_path, "ab")
        self.popen = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=cwd,
                                      start_new_session=True)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.popen.pid, sig)
        if sig == signal.SIGKILL:
            self.popen.wait(30)

    def stop(self, grace: float = 15.0) -> None:
        if self.alive():
            self.kill(signal.SIGTERM)
            try:
                self.popen.wait(grace)
            except subprocess.TimeoutExpired:
                pass
        self.kill(signal.SIGKILL)  # whatever is left of the group
        self._log.close()

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.is_file() else ""


def service_env(settings_env: dict[str, str]) -> dict[str, str]:
    keep = {k: v for k, v in os.environ.items() if not k.startswith("MOENERF_") and k != "MLFLOW_TRACKING_URI"}
    return {**keep, "PYTHONUNBUFFERED": "1", **settings_env}


def start_worker(env: dict[str, str], name: str, log_dir: Path, concurrency: int = 1) -> Proc:
    from service.settings import CONTROL_QUEUE, STAGE_QUEUE

    cmd = [sys.executable, "-m", "celery", "-A", "service.worker", "worker", "--loglevel=INFO", "--pool=prefork",
           "--concurrency", str(concurrency), "-O", "fair", "-Q", f"{STAGE_QUEUE},{CONTROL_QUEUE}", "-n", f"{name}@%h",
           "--without-gossip", "--without-mingle"]
    return Proc(cmd, env, log_dir / f"{name}.log")


def start_api(env: dict[str, str], port: int, log_dir: Path, name: str = "api", timeout: float = 90.0,
              factory: str | None = None, uvicorn_args: list[str] = ()) -> Proc:
    import httpx

    target = ["--factory", factory] if factory else ["service.app:app"]
    cmd = [sys.executable, "-m", "uvicorn", *target, "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
           *uvicorn_args]
    proc = Proc(cmd, env, log_dir / f"{name}.log")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not proc.alive():
            raise RuntimeError(f"the API exited: {proc.log_text()[-2000:]}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200:
                return proc
        time.sleep(0.3)
    proc.stop()
    raise RuntimeError(f"the API did not answer within {timeout} s: {proc.log_text()[-2000:]}")


class RedisServer:
    """A private redis-server on a loopback port with an append-only file (survives restarts)."""

    def __init__(self, folder: Path, port: int | None = None):
        self.folder, self.port = folder, port or free_port()
        folder.mkdir(parents=True, exist_ok=True)
        self.proc: Proc | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}"

    def start(self, timeout: float = 20.0) -> None:
        import redis

        cmd = ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.folder),
               "--appendonly", "yes", "--appendfsync", "always", "--save", "", "--protected-mode", "yes"]
        self.proc = Proc(cmd, dict(os.environ), self.folder / "redis.log")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(Exception):
                if redis.Redis(host="127.0.0.1", port=self.port, socket_timeout=1).ping():
                    return
            time.sleep(0.1)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop(grace=10)
            self.proc = None


def fake_app():
    """``uvicorn --factory service.testing:fake_app``: the real app with the fake planner (tests, bench)."""
    from service.app import create_app
    from service.settings import load_settings

    settings = load_settings()
    return create_app(settings, planner=FakePlanner(settings))


def start_fake_api(env: dict[str, str], port: int, log_dir: Path, name: str = "api") -> Proc:
    return start_api(env, port, log_dir, name, factory="service.testing:fake_app")
