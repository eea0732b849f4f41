"""Load test of the submit path: concurrent clients POST /jobs on loopback.

Starts the API in its own process (uvicorn, SQLite job store in a temporary folder, embedded
mode without stage processes: jobs are stored, not run) unless ``--url`` points
at a running one, then runs ``--clients`` concurrent clients from this process until
``--requests`` submissions are done or ``--time-limit`` seconds have passed.  Each
submission carries its own Idempotency-Key; ``--retry-share`` of them are sent a second time
with the same key (a client retrying), which must return the same job.

The clients are asyncio tasks of this process, each a closed loop on its own HTTP/1.1
keep-alive connection (:class:`Connection`, written on asyncio streams: httpx's client cost
~3-5 ms of CPU per request, as much as the API's submit path, on a 2-core machine where
the API needs the other core).  A submission's latency runs from writing its request to
holding its whole answer, JSON-decoded; every answer's status must be 202 and its job id is
checked (a retry's must be the first's; all of them are listed back at the end).

Prints p50/p99 submit latency (first submissions and retries separately), throughput,
whether each submission created exactly one job, and the API's resident memory (VmRSS and
its peak VmHWM from /proc).

    python bench/load_test.py                       # 50 clients, 300 submissions, real Hydra planner
    python bench/load_test.py --planner fake        # the service alone, no Hydra composition
    python bench/load_test.py --distinct 300        # every submission a new config (cold composes)
    python bench/load_test.py --plan-process on off on off   # the plan server against none, alternated
    python bench/load_test.py --redis redis://127.0.0.1:6379/15 --database-url postgresql+psycopg://...

``--distinct`` configs are cycled through (``seed=i``; default: all distinct): the API memoises composed configs,
so a config it has seen costs a lookup, a new one a Hydra composition (~1 s on 2 busy cores).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import shutil
import statistics
import sys
import tempfile
import time
import urllib.parse
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOKEN = "bench-token-0123456789abcdef"


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    k = max(0, min(len(ordered) - 1, int(round(q / 100.0 * (len(ordered) - 1)))))
    return ordered[k]


def proc_memory(pid: int) -> dict[str, float]:
    """VmRSS / VmHWM of a process in MiB (Linux /proc)."""
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                key, value = line.split(":", 1)
                out[key] = int(value.split()[0]) / 1024.0
    except OSError:
        pass
    return out


def stat_fields(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state first); None when unreadable."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def proc_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used (Linux /proc; nan when unreadable)."""
    fields = stat_fields(pid)
    if fields is None:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine_cpu_seconds() -> tuple[float, float]:
    """(busy, stolen) CPU seconds of the whole machine so far (Linux /proc/stat; nan when
    unreadable): busy is user+nice+system+irq+softirq of every process, stolen what the
    hypervisor gave to other guests while this one wanted to run."""
    import os

    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return float("nan"), float("nan")
    tick = os.sysconf("SC_CLK_TCK")
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields[:8]
    return (user + nice + system + irq + softirq) / tick, steal / tick


def start_server(args, tmp: Path):
    from service.testing import Proc, free_port, service_env, start_api

    port = free_port()
    env = {
        "MOENERF_STATE_DIR": str(tmp / "state"),
        "MOENERF_API_TOKENS": f"bench:{TOKEN}",
        "MOENERF_EMBEDDED_WORKER": "false",
        "MOENERF_TRACKING_ENABLED": "false",
    }
    if args.plan_process_now != "auto":
        env["MOENERF_PLAN_PROCESS"] = "true" if args.plan_process_now == "on" else "false"
    if args.redis:
        env["MOENERF_BROKER_URL"] = args.redis
        env["MOENERF_RESULT_BACKEND"] = args.redis
    if args.database_url:
        env["MOENERF_DATABASE_URL"] = args.database_url
    factory = "service.testing:fake_app" if args.planner == "fake" else None
    proc: Proc = start_api(service_env(env), port, tmp, factory=factory, uvicorn_args=["--http", args.http, "--loop", args.loop])
    return proc, f"http://127.0.0.1:{port}"


class Connection:
    """One client's HTTP/1.1 keep-alive connection, on asyncio streams.

    The bench's clients share the machine with the API (2 cores here): httpx's client spent
    ~3-5 ms of CPU per request, as much as the API's submit path, so the clients write the
    request and parse the answer themselves (status line, headers, a ``Content-Length``
    body, which uvicorn always sends for these answers) at a fraction of that.  Each answer
    is still read in full and its JSON decoded and checked by the caller."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(Exception):
                await self.writer.wait_closed()
        self.reader = self.writer = None

    async def post(self, path: str, body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, str], bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        self.writer.write(f"POST {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n{head}"
                          f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n".encode("ascii") + body)
        await self.writer.drain()
        raw = await self.reader.readuntil(b"\r\n\r\n")
        lines = raw.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        fields = {}
        for line in lines[1:]:
            if line:
                name, _, value = line.partition(":")
                fields[name.strip().lower()] = value.strip()
        if "content-length" not in fields:
            raise ConnectionError(f"an answer without Content-Length: {lines[0]}")
        payload = await self.reader.readexactly(int(fields["content-length"]))
        if fields.get("connection", "").lower() == "close":
            await self.close()
        return status, fields, payload


async def run_clients(args, base: str, probe) -> dict:
    import httpx

    headers = {"Authorization": f"Bearer {args.token}"}
    first: list[float] = []
    retried: list[float] = []
    errors: dict[str, int] = {}
    by_key: dict[str, str] = {}
    mismatched = 0
    issued = 0
    transport_retries = 0
    deadline = time.monotonic() + args.time_limit
    rng = random.Random(0)
    url = urllib.parse.urlsplit(base)
    host, port = url.hostname, url.port or 80

    async def one(conn: Connection, key: str, body: bytes) -> tuple[float, str | None]:
        nonlocal transport_retries
        t0 = time.perf_counter()  # from sending the request to holding its whole answer, decoded
        for attempt in range(3):
            try:
                status, _fields, payload = await conn.post("/jobs", body, {**headers, "Idempotency-Key": key})
                break
            except (OSError, asyncio.IncompleteReadError, ConnectionError, ValueError) as exc:
                # a keep-alive connection the server closed as we sent: safe to resend on a new
                # one, the Idempotency-Key makes it the same submission
                await conn.close()
                if attempt == 2:
                    errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
                    return time.perf_counter() - t0, None
                transport_retries += 1
        answer = json.loads(payload)
        dt = time.perf_counter() - t0
        if status != 202:
            errors[str(status)] = errors.get(str(status), 0) + 1
            return dt, None
        return dt, answer["id"]

    async def client_loop() -> None:
        nonlocal issued, mismatched
        conn = Connection(host, port)
        try:
            while time.monotonic() < deadline:
                if issued >= args.requests:
                    return
                index = issued
                issued += 1
                key = f"bench-{uuid.uuid4().hex}"
                body = json.dumps({"overrides": list(args.overrides) + [f"seed={index % args.distinct}"],
                                   "name": f"bench-{index}"}).encode()
                dt, job_id = await one(conn, key, body)
                if job_id is None:
                    continue
                first.append(dt)
                by_key[key] = job_id
                if rng.random() < args.retry_share:
                    dt2, again = await one(conn, key, body)
                    if again is not None:
                        retried.append(dt2)
                        mismatched += again != job_id
        finally:
            await conn.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(client_loop() for _ in range(args.clients)))
    wall = time.perf_counter() - t0
    at_end = probe()  # the CPU counters before the listing below, which is no submission's cost
    # every accepted submission is one job: list them all back
    listed: list[str] = []
    offset = 0
    async with httpx.AsyncClient(timeout=60) as client:
        while True:
            r = await client.get(f"{base}/jobs", params={"limit": 200, "offset": offset}, headers=headers)
            page = r.json()
            listed += [j["id"] for j in page["items"]]
            offset += 200
            if offset >= page["total"]:
                break
    return {"first": first, "retried": retried, "errors": errors, "by_key": by_key, "mismatched": mismatched,
            "listed": listed, "wall": wall, "transport_retries": transport_retries, "at_end": at_end}


WARM_PRESETS = ([], ["experiment=tiny"], ["experiment=quick"], ["experiment=paper"])  # service.planning.Planner.PRESETS


def warm_up(args, base: str) -> tuple[float, list[str]]:
    """Submissions before the clock starts (not counted): the API composes the presets'
    config-group choices at startup, in a background thread; one submission of each preset
    (and of the measured overrides) waits for its composition, so none runs during the load."""
    import httpx

    t0 = time.perf_counter()
    ids = []
    presets = [list(args.overrides)] + ([list(p) for p in WARM_PRESETS] if args.planner == "real" else [])
    with httpx.Client(timeout=300, headers={"Authorization": f"Bearer {args.token}"}) as client:
        for index, overrides in enumerate(presets):
            # seeds none of the measured submissions uses (seeds must be >= 0)
            body = {"overrides": overrides + [f"seed={args.distinct + 10**6 + index}"], "name": "warm-up"}
            r = client.post(f"{base}/jobs", json=body)
            r.raise_for_status()
            ids.append(r.json()["id"])
    return time.perf_counter() - t0, ids


def sweep_refusal(args, base: str, pid: int | None, repeats: int = 5) -> dict:
    """A sweep of 10^9 points (three range(0,1000) axes): its latency and the API's RSS around it.

    Timed on an open keep-alive connection, from sending the request to reading the answer:
    ``httpx.post`` builds a client (and its SSL context, ~100-200 ms here) on every call,
    which once made this look slow."""
    import httpx

    body = {"overrides": ["train.pretrain.steps=range(0,1000)", "moe.lambda_aux=range(0,1000)", "seed=range(0,1000)"]}
    headers = {"Authorization": f"Bearer {args.token}"}
    before = proc_memory(pid) if pid else {}
    times, codes = [], set()
    with httpx.Client(timeout=60) as client:
        client.get(f"{base}/health").raise_for_status()  # the connection, opened before the clock
        for _ in range(repeats):
            t0 = time.perf_counter()
            r = client.post(f"{base}/sweeps", json=body, headers=headers)
            times.append(time.perf_counter() - t0)
            codes.add(r.status_code)
    after = proc_memory(pid) if pid else {}
    return {"times": times, "codes": codes, "before": before, "after": after}


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux /proc): the API's plan server."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = stat_fields(int(entry.name))
            if fields and int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def plan_server_of(pid: int | None, timeout: float = 30.0) -> int | None:
    """The pid of the API's plan server (service.plan_process), if it runs one."""
    if pid is None:
        return None
    deadline = time.monotonic() + timeout
    while True:
        for child in children_of(pid):
            with contextlib.suppress(OSError):
                if b"service.plan_process" in Path(f"/proc/{child}/cmdline").read_bytes():
                    return child
        if time.monotonic() > deadline:
            return None
        time.sleep(0.1)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--requests", type=int, default=300, help="first submissions in all (retries come on top)")
    p.add_argument("--time-limit", type=float, default=240.0, help="stop issuing new submissions after this (s)")
    p.add_argument("--distinct", type=int, default=None, help="distinct configs cycled through (seed=i; default: every "
                   "submission its own config)")
    p.add_argument("--retry-share", type=float, default=0.2, help="share of submissions retried with the same key")
    p.add_argument("--planner", choices=["real", "fake"], default="real")
    p.add_argument("--overrides", nargs="*", default=None, help="base overrides (default: experiment=tiny, or none for fake)")
    p.add_argument("--url", help="a running API instead of starting one (needs --token)")
    p.add_argument("--token", default=TOKEN)
    p.add_argument("--redis", help="broker+results URL for the started API (default: embedded SQLite broker)")
    p.add_argument("--database-url", help="job store of the started API (default: SQLite)")
    p.add_argument("--plan-process", nargs="+", choices=["auto", "on", "off"], default=["auto"],
                   help="MOENERF_PLAN_PROCESS of the started API (auto: unset, the API decides from its cores); "
                        "several values: one run each, in that order, in this invocation (e.g. on off on off)")
    # not dependencies: on the shared 2-core machine neither changed the API's CPU per request
    # beyond the run-to-run spread (8.3-11.2 ms, docs/service.md "Load"); pip install them to try
    p.add_argument("--http", choices=["auto", "h11", "httptools"], default="auto",
                   help="uvicorn's HTTP parser (auto: httptools when installed, else h11)")
    p.add_argument("--loop", choices=["auto", "asyncio", "uvloop"], default="auto",
                   help="uvicorn's event loop (auto: uvloop when installed, else asyncio)")
    args = p.parse_args()
    if args.distinct is None:
        args.distinct = args.requests
    if args.overrides is None:
        args.overrides = ["experiment=tiny"] if args.planner == "real" else []
    if args.url and len(args.plan_process) > 1:
        p.error("--plan-process takes one value with --url (the running API's setting is its own)")
    if args.database_url and len(args.plan_process) > 1:
        p.error("--plan-process takes one value with --database-url (each run lists its jobs back from an empty store)")
    status = 0
    for index, mode in enumerate(args.plan_process):
        if index:
            print()
        status |= run_once(args, mode)
    return status


def run_once(args, plan_process: str) -> int:
    """One API (unless ``--url``), its warm-up, the load and the report."""
    args.plan_process_now = plan_process
    tmp = Path(tempfile.mkdtemp(prefix="moenerf-load-"))
    proc = None
    try:
        if args.url:
            base, pid = args.url.rstrip("/"), None
        else:
            proc, base = start_server(args, tmp)
            pid = proc.pid
        warm, warm_ids = warm_up(args, base)
        planner_pid = plan_server_of(pid, timeout=0.0 if plan_process == "off" else 30.0)
        refusal = sweep_refusal(args, base, pid)
        before = proc_memory(pid) if pid else {}
        def probe() -> tuple:
            return ((proc_cpu_seconds(pid) if pid else float("nan")), time.process_time(),
                    (proc_cpu_seconds(planner_pid) if planner_pid else 0.0), machine_cpu_seconds(), time.perf_counter())

        cpu0, own0, plan0, machine0, span0 = probe()
        res = asyncio.run(run_clients(args, base, probe))
        cpu1, own1, plan1, machine1, span1 = res["at_end"]
        after = proc_memory(pid) if pid else {}
        planner_memory = proc_memory(planner_pid) if planner_pid else {}
    finally:
        if proc is not None:
            proc.stop()
        shutil.rmtree(tmp, ignore_errors=True)

    first, retried = res["first"], res["retried"]
    res["listed"] = [j for j in res["listed"] if j not in warm_ids]
    ids = list(res["by_key"].values())
    unique_ids = set(ids)
    exactly_one = (len(unique_ids) == len(ids) and res["mismatched"] == 0
                   and (args.url is not None or sorted(res["listed"]) == sorted(unique_ids)))
    shown_mode = "the running API's" if args.url else plan_process
    print(f"load test: {args.clients} concurrent clients, planner={args.planner}, {args.distinct} distinct configs, "
          f"broker={'redis' if args.redis else 'none (embedded mode)'}, store={'postgresql' if args.database_url else 'sqlite'}, "
          f"uvicorn --http {args.http} --loop {args.loop}, plan process {shown_mode} "
          f"({'running' if planner_pid else 'none'})")
    print(f"  submissions accepted : {len(first)} in {res['wall']:.1f} s ({len(first) / res['wall']:.1f}/s), "
          f"errors: {res['errors'] or 'none'}; resent after a dropped connection: {res['transport_retries']}")
    print(f"  submit latency       : p50 {percentile(first, 50) * 1000:.0f} ms, p99 {percentile(first, 99) * 1000:.0f} ms, "
          f"max {max(first, default=float('nan')) * 1000:.0f} ms, mean {statistics.fmean(first) * 1000 if first else float('nan'):.0f} ms")
    sent = len(first) + len(retried)
    if sent:
        planned = f" + its plan server {(plan1 - plan0) / sent * 1000:.1f} ms" if planner_pid else ""
        print(f"  CPU per request      : API {(cpu1 - cpu0) / sent * 1000:.1f} ms{planned}, these clients "
              f"{(own1 - own0) / sent * 1000:.1f} ms ({sent} requests, retries included)")
        others = (machine1[0] - machine0[0]) - (cpu1 - cpu0) - (plan1 - plan0) - (own1 - own0)
        planned = f", its plan server {plan1 - plan0:.2f} s" if planner_pid else ""
        print(f"  machine CPU          : API {cpu1 - cpu0:.2f} s{planned}, these clients {own1 - own0:.2f} s, every other "
              f"process {max(others, 0.0):.2f} s, stolen by the hypervisor {machine1[1] - machine0[1]:.2f} s, "
              f"in {span1 - span0:.1f} s (the load; listing the jobs back after it is not counted) on {os.cpu_count()} cores")
    if retried:
        print(f"  retry (same key)     : {len(retried)} retries, p50 {percentile(retried, 50) * 1000:.0f} ms, "
              f"p99 {percentile(retried, 99) * 1000:.0f} ms, returned a different job: {res['mismatched']}")
    listed = len(res["listed"])
    print(f"  jobs in the store    : {listed} for {len(ids)} idempotency keys; duplicates: {len(ids) - len(unique_ids)}"
          f" -> each submission created exactly one job: {'yes' if exactly_one else 'NO'}")
    print(f"  warm-up submissions  : {len(warm_ids)} in {warm:.2f} s (not counted; wait for the presets' composition at startup)")
    times = refusal["times"]
    print(f"  10^9-point sweep     : answered {sorted(refusal['codes'])} in {min(times) * 1000:.1f}-{max(times) * 1000:.1f} ms "
          f"({len(times)} tries); API RSS {refusal['before'].get('VmRSS', float('nan')):.1f} -> "
          f"{refusal['after'].get('VmRSS', float('nan')):.1f} MiB")
    if after:
        planned = (f"; its plan server {planner_memory.get('VmRSS', float('nan')):.0f} MiB "
                   f"(peak {planner_memory.get('VmHWM', float('nan')):.0f} MiB)") if planner_memory else ""
        print(f"  API resident memory  : {after.get('VmRSS', float('nan')):.0f} MiB after the load "
              f"(peak {after.get('VmHWM', float('nan')):.0f} MiB; {before.get('VmRSS', float('nan')):.0f} MiB before){planned}")
    return 0 if exactly_one and not res["errors"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
