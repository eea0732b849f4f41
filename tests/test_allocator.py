"""moenerf.allocator: the setting is process-wide, so each case runs in a fresh interpreter."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Allocate, fill and free a 64 MiB tensor five times after a warm-up; count the minor page
# faults of those five.  With glibc's default each allocation is a fresh mmap faulted in page
# by page (16384 faults of 4 KiB, or 32 of 2 MiB under transparent huge pages); on the kept
# heap the pages are mapped already.  The warm-up is long because torch asks for 64-byte
# aligned blocks (posix_memalign): a freed block is a little too small for the next aligned
# request of the same size until several have coalesced (seen: 8 rounds, then no faults).
PROBE = r"""
import json, os, resource, sys
import moenerf.allocator as a
state = a.keep_heap()
import torch
def churn():
    x = torch.empty(16 << 20)
    x.fill_(1.0)
    del x
for _ in range(16):
    churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    churn()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"state": state, "current": a.current(), "faults": faults}))
"""


def probe(malloc: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "MOENERF_MALLOC"}
    if malloc is not None:
        env["MOENERF_MALLOC"] = malloc
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # two subprocesses that import torch and fault in large tensors: ~7 s
@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_kept_heap_stops_refaulting_large_tensors():
    heap, system = probe(None), probe("system")
    assert heap["state"] == heap["current"] == "heap"
    assert system["state"] == system["current"] == "system"
    # glibc's default maps every 64 MiB block anew; the kept heap reuses its pages
    assert system["faults"] >= 5 * 32
    assert heap["faults"] * 4 < system["faults"], (heap, system)


def test_bad_setting_is_named(monkeypatch):
    import moenerf.allocator as a

    monkeypatch.setenv("MOENERF_MALLOC", "jemalloc")
    with pytest.raises(ValueError, match="MOENERF_MALLOC must be 'heap' or 'system'"):
        a.keep_heap()


def test_cli_names_a_bad_setting():
    env = {**os.environ, "MOENERF_MALLOC": "bogus"}
    out = subprocess.run([sys.executable, "-m", "moenerf", "evaluate", "no-such-run"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == ["moenerf: error: MOENERF_MALLOC must be 'heap' or 'system', got 'bogus'"]
