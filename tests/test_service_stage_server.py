"""The embedded mode's stage server (``python -m service.stage_process serve``): it forks each
stage process from one interpreter that imported torch and MLflow once, reports each one's
exit status, holds no database file itself, and exits when its pipe closes.

The stage processes here run ``close`` (tracking off: one UPDATE on the job database) and a
malformed request (the usage text, status 64), which is enough to see what crosses the fork;
``tests/test_service_embedded.py`` runs whole jobs, kills and resumes through it.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from service.executor import Child, ServerGone, StageServer
from service.store import JobStore
from service.testing import service_env

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]  # the server imports torch and MLflow: ~8 s


def wait_status(child: Child, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while child.poll() is None:
        assert time.monotonic() < deadline, f"no exit status for pid {child.pid}"
        time.sleep(0.05)
    return child.returncode


def open_files(pid: int) -> list[str]:
    out = []
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            out.append(os.readlink(fd))
        except OSError:
            continue
    return out


@pytest.fixture
def server(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    store = JobStore(f"sqlite:///{state / 'jobs.sqlite'}")
    store.create_schema()  # as the API does at start-up
    store.dispose()
    env = service_env({"MOENERF_STATE_DIR": str(state), "MOENERF_TRACKING_ENABLED": "false"})
    exits = threading.Event()
    srv = StageServer(env, tmp_path / "worker.log", exits.set)
    yield srv, tmp_path
    srv.close()


def test_each_request_is_a_forked_process_whose_status_comes_back(server):
    srv, tmp_path = server
    first = Child(srv.fork(["close", "no-such-job"]), "no-such-job", "close", None, srv)
    srv.adopt(first)
    bad = Child(srv.fork(["frobnicate"]), "j", "frobnicate", None, srv)
    srv.adopt(bad)
    assert wait_status(first) == 0
    assert wait_status(bad) == 64  # the usage text, as the command line answers it
    assert first.pid != bad.pid and srv.proc.pid not in (first.pid, bad.pid)
    log = (tmp_path / "worker.log").read_text()
    assert "stage server ready" in log and "python -m service.stage_process serve" in log  # the usage


def test_the_server_holds_no_database_file_and_exits_when_its_pipe_closes(server):
    srv, tmp_path = server
    child = Child(srv.fork(["close", "no-such-job"]), "no-such-job", "close", None, srv)
    srv.adopt(child)
    assert wait_status(child) == 0  # the stage process opened jobs.sqlite and wrote to it
    assert not [f for f in open_files(srv.proc.pid) if "sqlite" in f], open_files(srv.proc.pid)
    srv.close()
    assert srv.proc.returncode == 0
    with pytest.raises(ServerGone):
        srv.fork(["close", "no-such-job"])


def test_a_killed_server_loses_no_child_silently(server):
    srv, _ = server
    child = Child(srv.fork(["close", "no-such-job"]), "no-such-job", "close", None, srv)
    srv.adopt(child)
    srv.proc.kill()
    srv.proc.wait(10)
    # its status either came back before the server died, or is reported as a kill once the
    # process is gone: never None forever
    assert wait_status(child) in (0, -9)
