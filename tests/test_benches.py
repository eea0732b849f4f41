"""The speed benches run, and measure a git revision beside the working tree."""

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


@pytest.mark.slow  # a scene simulated, then three trainings of a few steps in subprocesses: ~40 s
def test_the_training_step_bench_prints_both_codes_and_their_ratio():
    out = subprocess.run(
        [sys.executable, "bench/bench_train_step.py", "--resolution", "16", "--factor", "0.05", "--steps", "3",
         "--rays", "64", "--baseline", "HEAD", "--rounds", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split() for line in out.stdout.splitlines() if line.startswith(("working tree", "HEAD "))]
    assert len(rows) == 2
    for row in rows:
        cpu_ms, psnr = float(row[-5]), float(row[-3])
        assert cpu_ms > 0 and 0 < psnr < 100
    ratio = float(out.stdout.split("ms: ")[-1].split("x less")[0])
    assert 0.05 < ratio < 20


@pytest.mark.slow  # inductor compiles the dense field's step in a subprocess: ~30 s
def test_the_compile_bench_prints_the_compiled_to_eager_ratio_or_why_not():
    import shutil

    out = subprocess.run(
        [sys.executable, "bench/bench_compile.py", "--families", "dense", "--rays", "16", "--samples", "4",
         "--repeats", "1", "--rounds", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    header = next(line for line in lines if line.startswith("family"))
    row = next(line for line in lines if line.startswith("dense"))
    if shutil.which("g++") or shutil.which("c++"):
        names = [c.strip() for c in header.split("  ") if c.strip()]
        cells = [c.strip() for c in row.split("  ") if c.strip()]
        assert 0.05 < float(cells[names.index("compiled / eager")]) < 20
        assert float(cells[names.index("max |rgb diff|")]) < 1e-4  # the same function, to float32 rounding
    else:
        assert "compile failed" in row


@pytest.mark.slow  # two APIs started, each planning its warm-up presets: ~20 s
def test_the_load_test_runs_with_and_without_the_plan_server():
    out = subprocess.run(
        [sys.executable, "bench/load_test.py", "--clients", "4", "--requests", "12", "--plan-process", "on", "off"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    runs = out.stdout.split("load test:")[1:]
    assert len(runs) == 2
    assert "plan process on (running)" in runs[0] and "+ its plan server" in runs[0]
    assert "plan process off (none)" in runs[1] and "plan server" not in runs[1].split("plan process off (none)")[1]
    for run in runs:
        assert "each submission created exactly one job: yes" in run
        assert "submissions accepted : 12 in" in run and "errors: none" in run
