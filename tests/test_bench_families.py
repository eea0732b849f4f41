"""bench/bench_families.py runs, and measures a git revision beside the working tree."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # four spawned processes importing torch: ~20 s
def test_the_bench_measures_a_revision_beside_the_working_tree():
    out = subprocess.run(
        [sys.executable, "bench/bench_families.py", "--families", "dense", "--rays", "32", "--samples", "8",
         "--repeats", "1", "--threads", "1", "--baseline", "HEAD", "--rounds", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    header = next(line for line in lines if line.startswith("family"))
    assert "train x baseline" in header and "peak RSS MiB" in header
    row = next(line for line in lines if line.startswith("dense"))
    assert "the same at HEAD" in out.stdout
    # the ratio of the working tree to HEAD: a positive finite number (the same code, to noise, when the tree is clean)
    cells = [c for c in row.split("  ") if c.strip()]
    names = [c for c in header.split("  ") if c.strip()]
    value = float(cells[[n.strip() for n in names].index("train x baseline")].strip())
    assert 0.05 < value < 20


@pytest.mark.slow  # imports torch in a subprocess: ~5 s
def test_an_unknown_revision_is_one_clear_line():
    out = subprocess.run(
        [sys.executable, "bench/bench_families.py", "--families", "dense", "--baseline", "no-such-rev", "--rays", "8",
         "--samples", "2", "--repeats", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode != 0 and "--baseline no-such-rev: git archive failed" in out.stderr
