"""``torch.compile`` (inductor, CPU) against eager on each family's training step, side by side.

For each family, in a process of its own: the field of ``bench_families.py`` (default kwargs, or
``--source conf``), one batch of rays x samples, the trainer's optimizer; the training step
(forward, MSE + a density term, backward, optimizer step) timed eagerly and with the forward and
loss compiled, alternating ``--rounds`` times so both see the same machine load.  Printed: train
samples/s of each, their ratio (best median of each), the compile time, how far the compiled
outputs are from the eager ones on the same parameters, and peak RSS.

Inductor needs a C++ compiler (``g++``) at run time; without one the family's row says so.

    .venv/bin/python bench/bench_compile.py                     # every family, 1024 rays x 32 samples, 1 thread
    .venv/bin/python bench/bench_compile.py --families hash --rays 4096 --threads 2
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import peak_rss_mib, print_table  # noqa: E402
from bench_families import _median_seconds, build, field_kwargs, ray_samples  # noqa: E402


def measure(family: str, source: str, rays: int, samples: int, repeats: int, rounds: int, threads: int) -> dict:
    from moenerf.train import build_optimizer

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    field = build(family, field_kwargs(family, source))
    x, d = ray_samples(rays, samples)
    target = torch.rand(x.shape[0], 3, generator=torch.Generator().manual_seed(1))
    optimizer = build_optimizer(field)

    def loss_of(x, d):
        rgb, sigma = field(x, d)
        return torch.mean((rgb - target) ** 2) + 1e-4 * sigma.mean(), rgb

    compiled = torch.compile(loss_of)
    row = {"family": family, "params": field.num_parameters()}
    with torch.no_grad():
        eager_loss, eager_rgb = loss_of(x, d)
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            comp_loss, comp_rgb = compiled(x, d)
        compiled(x, d)[0].backward()  # the backward graph compiles on first use too
    except Exception as exc:  # noqa: BLE001 -- no compiler, an unsupported op: the row says which
        return {**row, "note": f"compile failed: {type(exc).__name__}: {str(exc).splitlines()[0][:120]}"}
    optimizer.zero_grad(set_to_none=True)
    row["compile s"] = time.perf_counter() - t0
    row["max |rgb diff|"] = float((comp_rgb - eager_rgb).abs().max())
    row["|loss diff|"] = float((comp_loss - eager_loss).abs())

    def step(fn):
        def run() -> None:
            loss, _ = fn(x, d)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return run

    eager_t, comp_t = [], []
    for _ in range(rounds):
        eager_t.append(_median_seconds(step(loss_of), repeats))
        comp_t.append(_median_seconds(step(compiled), repeats))
    n = x.shape[0]
    row.update({"eager samples/s": n / min(eager_t), "compiled samples/s": n / min(comp_t),
                "compiled / eager": min(eager_t) / min(comp_t), "peak RSS MiB": peak_rss_mib()})
    return row


def _child(queue, *args) -> None:
    try:
        queue.put(measure(*args))
    except Exception as exc:  # noqa: BLE001
        queue.put({"family": args[0], "note": f"{type(exc).__name__}: {exc}"})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default="dense,tensorf,hash")
    p.add_argument("--source", choices=["default", "conf"], default="conf")
    p.add_argument("--rays", type=int, default=1024)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.rays} rays x {args.samples} samples, "
          f"C++ compiler: {shutil.which('g++') or shutil.which('c++') or 'none'}", flush=True)
    ctx = mp.get_context("spawn")
    rows = []
    for family in args.families.split(","):
        queue = ctx.Queue()
        proc = ctx.Process(target=_child, args=(queue, family, args.source, args.rays, args.samples, args.repeats,
                                                args.rounds, args.threads))
        proc.start()
        rows.append(queue.get())
        proc.join()
    print_table(rows, "torch.compile against eager: one training step")


if __name__ == "__main__":
    main()
