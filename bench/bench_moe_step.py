"""One finetune step of the mixture vs one step of its highest-resolution expert alone.

Builds M dense experts of increasing resolution (each ~2x the voxels of the previous)
holding a dense ball with random features, then times, on the same ray batches in the
same process (configurations interleaved step by step, so load from other processes hits
all alike), a full training step: render_rays (with jitter) + MSE + the reported losses +
backward + Adam (the trainer's optimizer).  Prints per-configuration medians, the ratios
to the single expert, the FLOPs and points per step, and the bytes autograd saved for
backward (the step's activation memory; the process peak RSS is printed too).

    .venv/bin/python bench/bench_moe_step.py                # defaults: M=3, 48^3 base, batch 4096
    .venv/bin/python bench/bench_moe_step.py --base 64 --gate-res 64 --filter highest --steps 20

Acceptance (issue 4): Top-2 step <= 1.3x the highest expert's step.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import peak_rss_mib, print_table  # noqa: E402

from moenerf import cost  # noqa: E402
from moenerf.fields import build_field  # noqa: E402
from moenerf.moe import MoEConfig, build_moe  # noqa: E402
from moenerf.render import RenderSettings, render_rays, step_from_voxels  # noqa: E402
from moenerf.train import build_optimizer  # noqa: E402

AABB = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def make_experts(base: int, m: int, hidden: int, seed: int) -> list:
    gen = torch.Generator().manual_seed(seed)
    experts = []
    for i in range(m):
        n = int(round(base**3 * 2**i))
        e = build_field("dense", aabb=AABB, num_voxels=n, mlp_hidden=hidden, mlp_layers=2, upsample_steps=[])
        with torch.no_grad():
            shape = e.density_grid.shape
            axes = [torch.linspace(-1, 1, s) for s in shape]
            r = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).norm(dim=-1)
            shell = (r < 0.6) & (r > 0.45)  # a thick shell: rays cross it twice, like an object's surface
            raw = torch.where(shell, torch.full_like(r, 4.0), torch.full_like(r, -30.0))
            e.density_grid.grid.copy_(raw[None, ..., None] + 0.3 * torch.randn(1, *shape, 1, generator=gen))  # [1, nx, ny, nz, 1]
            e.feature_grid.grid.normal_(0.0, 0.5, generator=gen)
        experts.append(e)
    return experts


def ray_batch(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1) * 3.0
    target = (torch.rand(n, 3, generator=gen) - 0.5) * 1.2
    d = torch.nn.functional.normalize(target - o, dim=-1)
    return o, d, torch.rand(n, 3, generator=gen)


class SavedBytes:
    """Bytes of tensors autograd saves for backward during a forward pass."""

    def __init__(self) -> None:
        self.bytes = 0

    def __enter__(self):
        def pack(t):
            self.bytes += t.numel() * t.element_size()
            return t

        self._ctx = torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t)
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)


def step(field, optimizer, batch, settings, jitter, timings: dict, measure: bool = False) -> dict:
    o, d, target = batch
    t0 = time.perf_counter()
    saved = SavedBytes()
    meter = cost.FlopMeter()
    with saved, meter:
        out = render_rays(field, o, d, settings, None, jitter)
        losses, _ = field.collect_reports()
        loss = torch.mean((out.rgb - target) ** 2) + sum(losses.values())
    t1 = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    t2 = time.perf_counter()
    optimizer.step()
    t3 = time.perf_counter()
    if measure:
        timings.setdefault("forward", []).append(t1 - t0)
        timings.setdefault("backward", []).append(t2 - t1)
        timings.setdefault("optimizer", []).append(t3 - t2)
        timings.setdefault("step", []).append(t3 - t0)
        timings.setdefault("saved", []).append(saved.bytes)
        timings.setdefault("flops", []).append(meter.total_flops)
        timings.setdefault("samples", []).append(len(out.samples))
    return timings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experts", type=int, default=3)
    ap.add_argument("--base", type=int, default=48, help="voxels per axis of the lowest expert")
    ap.add_argument("--hidden", type=int, default=128, help="experts' colour-MLP width (DVGO: 128)")
    ap.add_argument("--gate-res", type=int, default=0, help="voxels per axis of V_G (0: the mixture's default, 0.8 x the lowest expert)")
    ap.add_argument("--gate-layers", type=int, default=0, help="hidden layers of the gate MLP (0: the default, 1 as the authors'; the paper's 2)")
    ap.add_argument("--filter", default="lowest", choices=["lowest", "highest"], help="which expert V_D is baked from")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="comma-separated subset of configurations")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    experts = make_experts(args.base, args.experts, args.hidden, args.seed)
    single = copy.deepcopy(experts[-1])
    step_size = step_from_voxels(torch.tensor(AABB), single.resolution()["voxel_grid"], 0.5)
    settings = RenderSettings(step_size, 0.1, 6.0, (1.0, 1.0, 1.0), 1e-4)
    gate = {"resolution": args.gate_res or None, "layers": args.gate_layers or None}
    filt = {"init": args.filter}
    configs = {
        "single (highest)": single,
        "moe top-1": build_moe(copy.deepcopy(experts), MoEConfig(top_k=1, gate=gate, filter=filt), filter_step=step_size),
        "moe top-2": build_moe(copy.deepcopy(experts), MoEConfig(top_k=2, gate=gate, filter=filt), filter_step=step_size),
        "ensemble": build_moe(copy.deepcopy(experts), MoEConfig(ensemble=True, filter=filt), filter_step=step_size),
    }
    if args.only:
        keep = {s.strip() for s in args.only.split(",")}
        configs = {k: v for k, v in configs.items() if k in keep or k == "single (highest)"}
    optimizers = {k: build_optimizer(f) for k, f in configs.items()}
    for f in configs.values():
        f.train()

    gen = torch.Generator().manual_seed(args.seed + 1)
    timings: dict[str, dict] = {k: {} for k in configs}
    for it in range(args.warmup + args.steps):
        batch = ray_batch(args.batch, gen)
        jitter = torch.rand(args.batch, generator=gen)
        for name, f in configs.items():  # interleaved: each config sees the same batch and load
            step(f, optimizers[name], batch, settings, jitter, timings[name], measure=it >= args.warmup)

    base = statistics.median(timings["single (highest)"]["step"])
    rows = []
    for name, t in timings.items():
        med = {k: statistics.median(v) for k, v in t.items()}
        rows.append({
            "config": name,
            "step ms": 1e3 * med["step"],
            "fwd ms": 1e3 * med["forward"],
            "bwd ms": 1e3 * med["backward"],
            "adam ms": 1e3 * med["optimizer"],
            "x single": med["step"] / base,
            "MFLOP fwd": med["flops"] / 1e6,
            "samples": int(med["samples"]),
            "saved MiB": med["saved"] / 2**20,
            "params M": sum(p.numel() for p in configs[name].parameters() if p.requires_grad) / 1e6,
        })
    res = [e.resolution()["voxel_grid"][0] for e in experts]
    gate_res = configs["moe top-2"].config.gate["resolution"][0] if "moe top-2" in configs else args.gate_res
    print_table(rows, f"finetune step, M={args.experts} dense experts {res} per axis, gate {gate_res}^3, V_D from {args.filter}, "
                      f"batch {args.batch} rays, {args.threads} thread(s), median of {args.steps}")
    top2 = [r for r in rows if r["config"] == "moe top-2"]
    if top2:
        ratio = top2[0]["x single"]
        print(f"top-2 / single step time: {ratio:.2f}x (acceptance <= 1.3x: {'met' if ratio <= 1.3 else 'NOT met'})")
    print(f"peak RSS of the process: {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
