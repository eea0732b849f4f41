"""The renderer's transmittance: the per-ray (segmented) exclusive sum against the batch-wide
cumulative sum it replaced, in the same process, configurations interleaved step by step.

Two measurements, each the median of ``--steps`` runs after ``--warmup``:

* composite: ``moenerf.render.composite`` forward + backward on a packed batch of ``--rays``
  rays whose lengths are drawn uniformly from 0..``--max-len`` (what is left after skipping);
* train step: a dense expert holding a thick shell of matter (rays cross it twice, like an
  object's surface), one full trainer step: ``render_rays`` with jitter + MSE + backward +
  Adam (``moenerf.train.build_optimizer``).

"segmented + guards" adds the trainer's non-finite guards to the train step (the loss checked
before backward, every gradient after it: ``moenerf.guards``).  "batch-wide" swaps in the
previous implementation (one cumsum over the whole batch, each
ray's start subtracted) for ``transmittance_from_depth``; everything else is the same code.

    .venv/bin/python bench/bench_render_step.py                  # 4096 rays, 1 thread
    .venv/bin/python bench/bench_render_step.py --rays 1024 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

import moenerf.render as render  # noqa: E402
from moenerf.fields import build_field  # noqa: E402
from moenerf.guards import gradient_problem, step_problem  # noqa: E402
from moenerf.render import RenderSettings, Samples, composite, render_rays, step_from_voxels  # noqa: E402
from moenerf.train import build_optimizer  # noqa: E402

AABB = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
SEGMENTED = render.transmittance_from_depth


def batch_wide(tau: torch.Tensor, ray_ids: torch.Tensor, num_rays: int) -> torch.Tensor:
    """The previous transmittance: one cumsum over the batch minus each ray's start."""
    tau = tau.to(torch.float64)
    if tau.numel() == 0:
        return tau.to(torch.float32)
    inclusive = torch.cumsum(tau, 0)
    counts = torch.bincount(ray_ids, minlength=num_rays)
    starts = torch.cumsum(counts, 0) - counts
    before = torch.cat([inclusive.new_zeros(1), inclusive])[starts]
    return torch.exp(-(inclusive - tau - before[ray_ids]).clamp(min=0)).to(torch.float32)


IMPLS = {"segmented": SEGMENTED, "segmented + guards": SEGMENTED, "batch-wide": batch_wide}


def packed_batch(rays: int, max_len: int, gen: torch.Generator):
    counts = torch.randint(0, max_len + 1, (rays,), generator=gen)
    ray_ids = torch.repeat_interleave(torch.arange(rays), counts)
    n = int(counts.sum())
    sigma = (torch.rand(n, generator=gen) * 60.0).requires_grad_(True)
    rgb = torch.rand(n, 3, generator=gen).requires_grad_(True)
    deltas = torch.full((n,), 0.01)
    t = torch.rand(n, generator=gen)
    return rgb, sigma, Samples(torch.zeros(n, 3), torch.zeros(n, 3), ray_ids, t, deltas, rays)


def shell_field(voxels: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    field = build_field("dense", aabb=AABB, num_voxels=voxels**3, upsample_steps=[])
    with torch.no_grad():
        shape = field.density_grid.shape
        axes = [torch.linspace(-1, 1, s) for s in shape]
        r = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).norm(dim=-1)
        shell = (r < 0.6) & (r > 0.45)
        raw = torch.where(shell, torch.full_like(r, 4.0), torch.full_like(r, -30.0))
        field.density_grid.grid.copy_(raw[None, ..., None] + 0.3 * torch.randn(1, *shape, 1, generator=gen))  # [1, nx, ny, nz, 1]
        field.feature_grid.grid.normal_(0.0, 0.5, generator=gen)
    return field


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--max-len", type=int, default=96, help="longest ray of the composite batch")
    ap.add_argument("--voxels", type=int, default=96, help="voxels per axis of the dense expert")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)

    rgb, sigma, samples = packed_batch(args.rays, args.max_len, gen)
    field = shell_field(args.voxels, args.seed)
    optimizer = build_optimizer(field)
    step = step_from_voxels(torch.tensor(AABB), field.resolution()["voxel_grid"], 0.5)
    settings = RenderSettings(step, 0.1, 6.0, (1.0, 1.0, 1.0), 1e-4)

    timings: dict[tuple[str, str], list[float]] = {}
    points: dict[str, list[int]] = {}
    for i in range(args.warmup + args.steps):
        o = torch.nn.functional.normalize(torch.randn(args.rays, 3, generator=gen), dim=-1) * 3.0
        d = torch.nn.functional.normalize((torch.rand(args.rays, 3, generator=gen) - 0.5) * 1.2 - o, dim=-1)
        target = torch.rand(args.rays, 3, generator=gen)
        jitter = torch.rand(args.rays, generator=gen)
        for name, impl in IMPLS.items():
            render.transmittance_from_depth = impl
            try:
                t0 = time.perf_counter()
                out = composite(rgb, sigma, samples, (1.0, 1.0, 1.0))
                (out.rgb.sum() + out.depth.sum()).backward()
                t1 = time.perf_counter()
                out = render_rays(field, o, d, settings, None, jitter)
                loss = torch.mean((out.rgb - target) ** 2)
                optimizer.zero_grad(set_to_none=True)
                guarded = name.endswith("guards")
                if guarded:
                    assert step_problem(i, loss, {"mse": loss}, field, "bench") is None
                loss.backward()
                if guarded:
                    assert gradient_problem(i, loss, {"mse": loss}, field) is None
                optimizer.step()
                t2 = time.perf_counter()
            finally:
                render.transmittance_from_depth = SEGMENTED
            if i >= args.warmup:
                timings.setdefault((name, "composite"), []).append(t1 - t0)
                timings.setdefault((name, "train"), []).append(t2 - t1)
                points.setdefault(name, []).append(len(out.samples))

    rows = []
    for name in IMPLS:
        comp = statistics.median(timings[(name, "composite")])
        train = statistics.median(timings[(name, "train")])
        rows.append({
            "transmittance": name,
            "composite fwd+bwd ms": comp * 1e3,
            "train step ms": train * 1e3,
            "composite samples": len(samples),
            "train samples/step": statistics.median(points[name]),
        })
    base = rows[-1]
    for r in rows:
        r["composite / batch-wide"] = r["composite fwd+bwd ms"] / base["composite fwd+bwd ms"]
        r["train / batch-wide"] = r["train step ms"] / base["train step ms"]
    print(f"rays {args.rays}, composite lengths 0..{args.max_len}, dense {args.voxels}^3, "
          f"threads {args.threads}, median of {args.steps} after {args.warmup} warm-up")
    print_table(rows)


if __name__ == "__main__":
    main()
