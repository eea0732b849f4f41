"""Where a trainer step's time goes: its phases timed one by one, for a dense expert and for a
mixture of dense experts, and the gradient guard with and without the native backward's
finiteness certificates, side by side in one run.

The field holds a ball of matter with random features in the built-in scenes' box; each step
draws ``--rays`` random rays through the box and runs what ``moenerf.train.train_field`` runs,
timed phase by phase (single-threaded by default, as a pipeline stage runs):

* sample: the renderer's samples along the rays (``render.sample_occupied``) through an occupancy
  grid refreshed from the field once before timing, as the trainer's;
* skip: the two-stage empty-space skip (``render.skip_empty``);
* field: the field's forward on the kept samples;
* composite+loss: compositing and the MSE, the field's reported losses;
* backward, adam (``moenerf.train.build_optimizer``);
* guard: ``moenerf.guards.gradient_problem`` as the trainer calls it (certified grid gradients
  skipped), and "guard, every gradient": one fused norm over every gradient, what the guard did
  before the certificates -- on the same gradients, each of the two first in every other step.

Per phase the median over ``--steps`` steps after ``--warmup``; the peak RSS at the end.

    .venv/bin/python bench/bench_step_phases.py                          # 441k voxels, 1024 rays
    .venv/bin/python bench/bench_step_phases.py --voxels 110592 --experts 3 --top-k 2 --steps 40
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import peak_rss_mib, print_table  # noqa: E402

from moenerf.allocator import keep_heap  # noqa: E402
from moenerf.fields import build_field  # noqa: E402
from moenerf.guards import gradient_problem  # noqa: E402
from moenerf.losses import photometric_loss  # noqa: E402
from moenerf.moe import MoEConfig, build_moe  # noqa: E402
from moenerf.render import RenderSettings, composite, sample_occupied, skip_empty, step_from_voxels  # noqa: E402
from moenerf.occupancy import OccupancyGrid  # noqa: E402
from moenerf.train import TrainConfig, build_optimizer  # noqa: E402

# The built-in diffuse scene's box (a non-cubic one, like most scenes).
AABB = [[-1.05, -1.05, -0.65], [1.05, 1.05, 0.49]]


def ball_expert(num_voxels: int, hidden: int, seed: int):
    torch.manual_seed(seed)
    field = build_field("dense", aabb=AABB, num_voxels=num_voxels, mlp_hidden=hidden, upsample_steps=[])
    with torch.no_grad():
        grid = field.density_grid.grid
        axes = [torch.linspace(-1, 1, n) for n in grid.shape[1:4]]
        x, y, z = torch.meshgrid(*axes, indexing="ij")
        inside = (x**2 + y**2 + z**2) < 0.6**2
        grid.copy_(torch.where(inside, 5.0, -5.0)[None, ..., None])
        field.feature_grid.grid.normal_(0.0, 0.3)
    return field


def build(args):
    experts = [ball_expert(int(args.voxels / 2 ** (args.experts - 1 - i)), args.hidden, i) for i in range(args.experts)]
    if args.experts == 1:
        return experts[0]
    return build_moe(experts, MoEConfig.from_any({"top_k": args.top_k, "ensemble": args.top_k == args.experts,
                                                  "lambda_aux": 1e-3}))


def norm_every_gradient(field) -> bool:
    """The guard before the certificates: one fused norm over every gradient."""
    grads = [p.grad for p in field.parameters() if p.grad is not None]
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--voxels", type=int, default=441_000, help="the finest expert's voxels (the quick job's: 441k)")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--experts", type=int, default=1, help="1: a single expert; M > 1: a mixture of M")
    p.add_argument("--top-k", type=int, default=1, help="with --experts M: k (k = M is the ensemble)")
    p.add_argument("--rays", type=int, default=1024)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    allocator = keep_heap()  # as a pipeline stage runs
    field = build(args)
    field.train()
    finest = field.experts[-1] if args.experts > 1 else field
    step = step_from_voxels(torch.tensor(AABB), finest.resolution()["voxel_grid"], 0.5)
    settings = field.adopt_render_settings(RenderSettings(step, 0.0, 10.0, (1.0, 1.0, 1.0), 1e-4))
    optimizer = build_optimizer(field)
    occupancy = OccupancyGrid(field.aabb, TrainConfig.occupancy_resolution)
    field.eval()
    occupancy.update(field.skip_density, settings.step_size, settings.skip_threshold)
    field.train()
    gen = torch.Generator().manual_seed(0)
    times: dict[str, list[float]] = defaultdict(list)
    samples = []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        origins = (torch.rand(args.rays, 3, generator=gen) * 2 - 1) * 3.0
        target = torch.rand(args.rays, 3, generator=gen) * 1.6 - 0.8
        dirs = torch.nn.functional.normalize(target - origins, dim=-1)
        colours = torch.rand(args.rays, 3, generator=gen)
        t1 = time.perf_counter()
        smp = sample_occupied(origins, dirs, field.aabb, settings.near, settings.far, settings.step_size,
                              settings.max_samples, torch.rand(args.rays, generator=gen), occupancy)
        t2 = time.perf_counter()
        smp = skip_empty(field, smp, settings.skip_threshold)
        t3 = time.perf_counter()
        rgb, sigma = field(smp.positions, smp.directions)
        t4 = time.perf_counter()
        out = composite(rgb, sigma, smp, settings.background)
        mse = photometric_loss(out.rgb, colours)
        losses, _ = field.collect_reports()
        loss = mse + sum(losses.values()) if losses else mse
        t5 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t6 = time.perf_counter()
        guards = {}
        for name in (("guard", "guard, every gradient") if i % 2 == 0 else ("guard, every gradient", "guard")):
            start = time.perf_counter()  # the two guards in turn first, so neither always reads a warmer cache
            assert (gradient_problem(i, loss, {"mse": mse}, field) is None if name == "guard" else norm_every_gradient(field))
            guards[name] = time.perf_counter() - start
        t8 = time.perf_counter()
        optimizer.step()
        t9 = time.perf_counter()
        t = {"rays": t1 - t0, "sample": t2 - t1, "skip": t3 - t2, "field": t4 - t3, "composite+loss": t5 - t4,
             "backward": t6 - t5, "guard": guards["guard"], "guard, every gradient": guards["guard, every gradient"],
             "adam": t9 - t8}
        if i >= args.warmup:
            for k, v in t.items():
                times[k].append(v)
            samples.append(len(smp))
    step_ms = statistics.median([sum(v for k, v in zip(times, col) if k != "guard, every gradient")
                                 for col in zip(*times.values())]) * 1000
    rows = [{"phase": k, "median ms": round(statistics.median(v) * 1000, 3),
             "of the step": f"{statistics.median(v) * 1000 / step_ms:.1%}"} for k, v in times.items()]
    kind = "dense expert" if args.experts == 1 else f"mixture M={args.experts} k={args.top_k}"
    params = sum(q.numel() for q in field.parameters())
    print(f"{kind}: {params / 1e6:.2f}M parameters, {statistics.median(samples):.0f} samples a step after skipping, "
          f"{args.threads} thread(s), allocator {allocator}")
    print_table(rows)
    guard, every = statistics.median(times["guard"]), statistics.median(times["guard, every gradient"])
    print(f"step (without the second guard) {step_ms:.1f} ms; guard {guard * 1000:.2f} ms against {every * 1000:.2f} ms "
          f"with every gradient normed ({guard / every:.2f}x); peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
