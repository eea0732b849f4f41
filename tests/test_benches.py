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


def _bench(script: str, *args: str):
    """A training bench at toy size (16 px, a 0.05x expert, 3 steps of 64 rays), which must succeed."""
    out = subprocess.run([sys.executable, f"bench/{script}", "--resolution", "16", "--factor", "0.05", "--steps", "3",
                          "--rays", "64", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out


def _assert_two_codes_and_a_ratio(out, other: str) -> None:
    """bench_train_step's table: a row for the working tree and one for ``other``, each with a
    positive CPU time and a PSNR, and the ratio line."""
    rows = [line.split() for line in out.stdout.splitlines() if line.startswith(("working tree", other))]
    assert len(rows) == 2
    for row in rows:
        cpu_ms, psnr = float(row[-5]), float(row[-3])
        assert cpu_ms > 0 and 0 < psnr < 100
    ratio = float(out.stdout.split("ms: ")[-1].split("x less")[0])
    assert 0.05 < ratio < 20


@pytest.mark.slow  # a scene simulated, then three trainings of a few steps in subprocesses: ~40 s
def test_the_training_step_bench_prints_both_codes_and_their_ratio():
    out = _bench("bench_train_step.py", "--baseline", "HEAD", "--rounds", "1")
    _assert_two_codes_and_a_ratio(out, "HEAD ")


@pytest.mark.slow  # a scene simulated, then two trainings of a few steps at once: ~30 s
def test_the_training_step_bench_compares_the_native_lookups_with_the_torch_path():
    out = _bench("bench_train_step.py", "--native", "--together", "--rounds", "1")
    _assert_two_codes_and_a_ratio(out, "native off")
    assert "run together" in out.stdout


def test_the_view_runs_bench_prints_both_ways_their_ratio_and_that_they_agree():
    # one process importing torch, a toy batch: ~3 s
    out = subprocess.run([sys.executable, "bench/bench_view_runs.py", "--rays", "16", "--samples", "12", "--repeats", "2"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = {line.split()[0] + " " + line.split()[1]: float(line.split()[-1]) for line in out.stdout.splitlines()
            if line.startswith(("per sample", "per ray ")) and len(line.split()) == 3}
    assert set(rows) == {"per sample", "per ray"} and all(v > 0 for v in rows.values())
    tail = out.stdout.split("per ray / per sample: ")[-1]
    assert 0.05 < float(tail.split("x the CPU")[0]) < 20
    assert float(tail.split("difference| ")[1].split(";")[0]) < 1e-4  # the same outputs to float32 rounding
    bad = subprocess.run([sys.executable, "bench/bench_view_runs.py", "--samples", "5"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode != 0 and "--samples must be" in bad.stderr and "Traceback" not in bad.stderr


def test_the_step_phases_bench_prints_each_phase_and_both_guards():
    # one process importing torch, a toy mixture: a few seconds
    out = subprocess.run([sys.executable, "bench/bench_step_phases.py", "--voxels", "4096", "--hidden", "8", "--experts", "2",
                          "--top-k", "1", "--rays", "32", "--steps", "3", "--warmup", "1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    phases = {line.split("  ")[0].strip(): line.split()[-2] for line in out.stdout.splitlines()[3:] if line.endswith("%")}
    assert set(phases) == {"rays", "sample", "skip", "field", "composite+loss", "backward", "guard",
                           "guard, every gradient", "adam"}, out.stdout
    assert all(float(v) >= 0 for v in phases.values())
    tail = out.stdout.split("with every gradient normed (")[1]
    assert float(tail.split("x)")[0]) > 0 and "mixture M=2 k=1" in out.stdout and "peak RSS" in tail


def test_the_training_step_bench_refuses_native_with_a_baseline():
    out = subprocess.run([sys.executable, "bench/bench_train_step.py", "--native", "--baseline", "HEAD"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "--native compares the working tree with itself" in out.stderr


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


def _probe():
    import importlib.util

    spec = importlib.util.spec_from_file_location("probe_masked_adam", ROOT / "bench" / "probe_masked_adam.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _adam_steps(opt, params, grads):
    for g in grads:
        opt.zero_grad(set_to_none=True)
        for p, gi in zip(params, g):
            p.grad = gi.clone()
        opt.step()


def test_masked_adam_is_adam_where_every_row_has_a_gradient_and_leaves_gradientless_rows_untouched():
    import torch

    probe = _probe()
    gen = torch.Generator().manual_seed(0)
    grid0, mlp0 = torch.randn(2, 3, 4, 5, generator=gen), torch.randn(6, 7, generator=gen)
    steps = [(torch.randn(2, 3, 4, 5, generator=gen), torch.randn(6, 7, generator=gen)) for _ in range(4)]
    # every row has a gradient at every step: the masked update is torch's Adam (float32, another
    # order of the same operations: a few ulps after four steps)
    a = [grid0.clone().requires_grad_(), mlp0.clone().requires_grad_()]
    b = [grid0.clone().requires_grad_(), mlp0.clone().requires_grad_()]
    masked = probe.MaskedAdam([{"name": "feature_grid", "params": [a[0]], "lr": 0.1},
                               {"name": "rgbnet", "params": [a[1]], "lr": 0.01}], ("feature_grid",), betas=(0.9, 0.99))
    plain = torch.optim.Adam([{"params": [b[0]], "lr": 0.1}, {"params": [b[1]], "lr": 0.01}], betas=(0.9, 0.99))
    _adam_steps(masked, a, steps)
    _adam_steps(plain, b, steps)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(masked.state[a[0]]["exp_avg_sq"], plain.state[b[0]]["exp_avg_sq"], rtol=1e-5, atol=1e-7)
    # rows (the last axis: one vertex's channels) without a gradient keep value and moments exactly
    before = [t.detach().clone() for t in (a[0], masked.state[a[0]]["exp_avg"], masked.state[a[0]]["exp_avg_sq"])]
    g = torch.randn(2, 3, 4, 5, generator=gen)
    g[0, 1] = 0.0  # four rows of five channels with no gradient
    _adam_steps(masked, a, [(g, torch.randn(6, 7, generator=gen))])
    after = (a[0].detach(), masked.state[a[0]]["exp_avg"], masked.state[a[0]]["exp_avg_sq"])
    for x, y in zip(before, after):
        assert torch.equal(x[0, 1], y[0, 1])  # not computed at all: exact
        assert not torch.equal(x[1], y[1])  # rows with a gradient moved


@pytest.mark.slow  # a scene simulated, then two trainings of a few steps: ~15 s
def test_the_masked_adam_probe_prints_each_variant_against_dense_adam():
    out = _bench("probe_masked_adam.py", "--eval-images", "2", "--variants", "dense,grids")
    rows = {line.split()[0]: line.split() for line in out.stdout.splitlines() if line.startswith(("dense ", "grids "))}
    assert set(rows) == {"dense", "grids"}
    assert 0 < float(rows["grids"][1]) < 100 and float(rows["grids"][2]) == pytest.approx(
        float(rows["grids"][1]) - float(rows["dense"][1]), abs=0.011)
    bad = subprocess.run([sys.executable, "bench/probe_masked_adam.py", "--variants", "sparse"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--variants: unknown sparse" in bad.stderr
