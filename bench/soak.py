"""Soak of the job service with real pipelines: concurrency, then kills mid-stage.

    python bench/soak.py --jobs 40 --at-once 8                    # embedded mode (uvicorn alone)
    python bench/soak.py --mode stack --jobs 40 --at-once 8        # Redis + PostgreSQL + Celery workers
    python bench/soak.py --jobs 4 --at-once 2 --kill-rounds 2      # a small run

Phases, each in a fresh state folder (so no phase reuses another's stage cache):

1. serial: ``--jobs`` distinct jobs (``seed=i``), one after another;
2. concurrent: the same jobs, at most ``--at-once`` in flight (a new one is submitted as one
   ends); prints both wall times and their ratio (the acceptance bound is 1.5);
3. kills: ``--kill-rounds`` rounds; each submits a job, waits until one of its training stages
   has written a checkpoint, then SIGKILLs (alternately) the process running that stage (the
   holder of its lease; in stack mode the Celery workers) or the API, restarts what the docs
   say to restart (the API; in stack mode a killed worker too), and waits for the job.  A stage process killed must resume from its checkpoint (attempt 2,
   start step > 0); after an API kill the stage goes on in its own process (attempt 1).

A watchdog bounds every wait (``--job-timeout``): a job that does not end in time, a stage
process left behind, or a failed job makes the soak exit 1.  Run it on an
otherwise idle machine; it prints what it measured and the exact counts that ran.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.testing import stage_holders  # noqa: E402 - after the path

TOKEN = "soak-token-0123456789abcdef"
KILL_OVERRIDES = ["train.pretrain.steps=300", "train.pretrain.checkpoint_every=20"]
H = {"Authorization": f"Bearer {TOKEN}"}


def stage_processes(marker: str, root: Path) -> dict[int, str]:
    """pid -> command line of live processes of this soak (state folder under ``root``) whose
    command line contains ``marker``."""
    out = {}
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            text = cmd.read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (cmd.parent / "stat").read_text().rsplit(")", 1)[1].split()[0]
            ours = f"MOENERF_STATE_DIR={root}".encode() in (cmd.parent / "environ").read_bytes()
        except OSError:
            continue
        if marker in text and state != "Z" and ours:
            out[int(cmd.parent.name)] = text
    return out


class Service:
    """The API (and, in stack mode, Celery workers) on one state folder."""

    def __init__(self, args, folder: Path, database_url: str | None = None):
        from service.testing import free_port, service_env

        self.args, self.folder = args, folder
        self.db_url = database_url or f"sqlite:///{folder / 'state' / 'jobs.sqlite'}"
        folder.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        env = {"MOENERF_STATE_DIR": str(folder / "state"), "MOENERF_API_TOKENS": f"soak:{TOKEN}",
               "MOENERF_WORKER_CONCURRENCY": str(args.concurrency), "MOENERF_TRACKING_ENABLED": str(args.tracking).lower(),
               "MOENERF_DISPATCH_POLL_SECONDS": "1", "OMP_NUM_THREADS": "1"}
        if args.mode == "stack":
            env.update({"MOENERF_BROKER_URL": f"{args.redis}/11", "MOENERF_RESULT_BACKEND": f"{args.redis}/12",
                        "MOENERF_DATABASE_URL": database_url, "MOENERF_WORKER_MAX_TASKS_PER_CHILD": "1",
                        "MOENERF_UNACKED_RESTORE_INTERVAL": "2",
                        # how soon Redis hands a killed worker's stage to another: short for the soak; a
                        # duplicate delivery of a longer stage meets its live lease and backs off
                        "MOENERF_VISIBILITY_TIMEOUT": str(args.visibility_timeout)})
        if args.fake:  # the script's own check: sleeping stages, no torch
            env.update({"MOENERF_STAGE_RUNNER": "service.testing:fake_run_stage", "MOENERF_TRACKING_ENABLED": "false"})
        self.env = service_env(env)
        self.api = None
        self.workers: list = []
        self._client = None

    def start(self) -> None:
        from service.testing import start_api, start_worker

        if self.api is None or not self.api.alive():
            self.api = start_api(self.env, self.port, self.folder, f"api-{time.monotonic_ns()}",
                                 factory="service.testing:fake_app" if self.args.fake else None)
        if self.args.mode == "stack":
            while len([w for w in self.workers if w.alive()]) < self.args.workers:
                self.workers.append(start_worker(self.env, f"w{len(self.workers)}", self.folder,
                                                 concurrency=self.args.concurrency))

    def stop(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        for proc in [self.api, *self.workers]:  # every worker ever started: killed ones are no-ops
            if proc is not None:
                proc.stop()

    def http(self):
        """One keep-alive client for every call: ``httpx.get`` builds a client (an SSL context,
        ~0.1 CPU s) per call, which polling 8 jobs a second turned into most of a core."""
        import httpx

        if self._client is None:
            self._client = httpx.Client(base_url=self.base, headers=H, timeout=60)
        return self._client

    def submit(self, seed: int, extra: list[str] = ()) -> str:
        preset = [] if self.args.fake else [f"experiment={self.args.preset}"]
        body = {"overrides": [*preset, f"seed={seed}", *self.args.overrides, *extra]}
        r = self.http().post("/jobs", json=body)
        r.raise_for_status()
        return r.json()["id"]

    def job(self, job_id: str) -> dict:
        return self.http().get(f"/jobs/{job_id}").json()


def wait_done(svc: Service, job_id: str, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        try:
            job = svc.job(job_id)
        except Exception:  # noqa: BLE001 - the API may be restarting
            job = {"state": "unknown"}
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        if time.monotonic() > deadline:
            raise SystemExit(f"WATCHDOG: job {job_id} still {job['state']} after {timeout:.0f} s: {job.get('progress')}")
        time.sleep(1.0)


def run_batch(svc: Service, seeds: list[int], at_once: int, timeout: float) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    pending, running, done = list(seeds), {}, []
    while pending or running:
        while pending and len(running) < at_once:
            seed = pending.pop(0)
            running[svc.submit(seed)] = time.monotonic()
        for job_id, started in list(running.items()):
            job = svc.job(job_id)
            if job["state"] in ("succeeded", "failed", "cancelled"):
                done.append(job)
                del running[job_id]
            elif time.monotonic() - started > timeout:
                raise SystemExit(f"WATCHDOG: job {job_id} still {job['state']} after {timeout:.0f} s")
        time.sleep(1.0)
    return time.perf_counter() - t0, done


def checkpointed_stage(svc: Service, job_id: str, timeout: float) -> str:
    """The name of a running training stage of ``job_id`` whose folder holds a checkpoint."""
    work = svc.folder / "state" / "work"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = svc.job(job_id)
        for stage in job["stages"]:
            if stage["state"] == "running" and stage["kind"] in ("pretrain", "finetune", "extended"):
                if any((work / "stages").glob(f"*/{stage['key'][:16]}*/checkpoint.pt")) or \
                        (work / "fake-stages" / stage["key"][:16] / "checkpoint.json").is_file():
                    return stage["name"]
        time.sleep(0.2)
    raise SystemExit(f"WATCHDOG: no checkpointed running stage in job {job_id} within {timeout:.0f} s")


def kill_rounds(svc: Service, rounds: int, timeout: float) -> list[str]:
    lines = []
    for i in range(rounds):
        job_id = svc.submit(10_000 + i, svc.args.kill_overrides)  # longer stages: a kill lands mid-stage
        name = checkpointed_stage(svc, job_id, timeout)
        target = "stage" if i % 2 == 0 else "api"
        if target == "stage":
            if svc.args.mode == "stack":  # the whole worker: its pool child dies with it
                for w in svc.workers:
                    w.kill()
            else:  # the stage process: the holder of the stage's lease (a fork of the stage server)
                os.kill(stage_holders(svc.db_url, job_id)[name], signal.SIGKILL)
        else:
            svc.api.kill()
        t_kill = time.monotonic()
        if target == "api" or svc.args.mode == "stack":
            svc.start()  # what the docs say: start what died again (the API; in stack mode the workers)
        job = wait_done(svc, job_id, timeout)
        stage = next(s for s in job["stages"] if s["name"] == name)
        training = stage.get("training") or {}
        resumed = stage["attempts"] >= 2 and (training.get("start_step") or 0) > 0
        ok = job["state"] == "succeeded" and (resumed if target == "stage" else True)
        lines.append(f"round {i + 1}: killed {target} during {name}: job {job['state']}, stage attempts "
                     f"{stage['attempts']}, start_step {training.get('start_step')}, "
                     f"{time.monotonic() - t_kill:.0f} s to the job's end -> {'ok' if ok else 'FAIL'}")
        print(lines[-1], flush=True)
        if not ok:
            raise SystemExit(f"FAIL: {lines[-1]}: {job.get('reason')}")
    return lines


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=["embedded", "stack"], default="embedded")
    p.add_argument("--jobs", type=int, default=40)
    p.add_argument("--at-once", type=int, default=8)
    p.add_argument("--concurrency", type=int, default=2, help="stage processes (embedded) / pool size (stack)")
    p.add_argument("--workers", type=int, default=2, help="Celery worker processes (stack mode)")
    p.add_argument("--kill-rounds", type=int, default=10)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--overrides", nargs="*", default=[])
    p.add_argument("--kill-overrides", nargs="*", default=KILL_OVERRIDES,
                   help="added to the kill rounds' jobs so that a kill lands mid-stage")
    p.add_argument("--fake", action="store_true", help="sleeping fake stages (checks this script, measures nothing)")
    p.add_argument("--tracking", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--skip-serial", action="store_true")
    p.add_argument("--job-timeout", type=float, default=900.0)
    p.add_argument("--visibility-timeout", type=int, default=60, help="stack mode: Redis redelivery delay (s)")
    p.add_argument("--redis", default=os.environ.get("MOENERF_TEST_REDIS", "redis://127.0.0.1:6379"))
    args = p.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit("terminated"))  # run the cleanups under `timeout`
    if args.fake and args.kill_overrides == KILL_OVERRIDES:
        args.kill_overrides = ["fake.steps=40", "fake.step_seconds=0.1"]
        args.overrides = args.overrides or ["fake.experts=2", "fake.steps=4", "fake.step_seconds=0.1"]

    import contextlib

    from service.testing import flush_redis_db, pg_database

    root = Path(tempfile.mkdtemp(prefix="moenerf-soak-"))
    seeds = list(range(args.jobs))
    print(f"soak: mode {args.mode}, {args.jobs} jobs of experiment={args.preset} {' '.join(args.overrides)}, "
          f"{args.at_once} at a time, {args.concurrency} stage(s) at once, {args.kill_rounds} kill rounds", flush=True)
    result = {}
    for phase, at_once in ([] if args.skip_serial else [("serial", 1)]) + [("concurrent", args.at_once)]:
        with (pg_database("moenerf_soak") if args.mode == "stack" else contextlib.nullcontext()) as db:
            if args.mode == "stack":
                for n in (11, 12):
                    flush_redis_db(f"{args.redis}/{n}")
            svc = Service(args, root / phase, db)
            svc.start()
            try:
                wall, done = run_batch(svc, seeds, at_once, args.job_timeout)
                states = [d["state"] for d in done]
                result[phase] = wall
                print(f"{phase}: {states.count('succeeded')}/{len(states)} succeeded in {wall:.1f} s", flush=True)
                failed = [d for d in done if d["state"] != "succeeded"]
                if failed:
                    print(f"FAIL: {failed[0]['id']}: {failed[0]['reason']}")
                    return 1
                if phase == "concurrent" and args.kill_rounds:
                    kill_rounds(svc, args.kill_rounds, args.job_timeout)
            finally:
                svc.stop()
            left = stage_processes("service.stage_process", root)
            if left and args.mode == "embedded":
                print(f"FAIL: stage processes left behind: {sorted(left)}")
                return 1
    if "serial" in result:
        print(f"concurrent / serial wall time: {result['concurrent'] / result['serial']:.2f} (bound 1.5)")
    print(f"state kept in {root}")
    print(json.dumps({k: round(v, 1) for k, v in result.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
