"""What the mixture costs against its highest expert alone, for M=3 and M=5, in one run.

For each M: dense experts of increasing resolution (each ~2x the voxels of the previous)
holding the same thick shell (a surface that rays cross twice) with random features, and
four configurations built from them -- the highest expert alone, Top-1, Top-2 and the
ensemble.  Every configuration is rendered through ``render_settings_for`` (so the mixture
adopts its render settings as in the pipeline: its sampling step, its filter as the
renderer's skip) and measured on the same rays:

* points per ray: samples the field evaluated (after the empty-space skip / V_D) per ray;
* GFLOPs per image (``--image`` x ``--image`` rays), split into filter (V_D), gate and experts
  (all ``expert*`` components; the single expert's own density skip counts as "filter");
* the share of expert evaluations per expert (an untrained gate routes about evenly: a
  trained one with L_rw-aux sends most points to the cheap experts, see docs/moe.md);
* a full training step (render with jitter + MSE + reported losses + backward + Adam),
  median of ``--steps``, configurations interleaved step by step on the same ray batches so
  that load from other processes hits all alike; the bytes autograd saved for backward (the
  step's activation memory) and, at the end, the process's peak RSS.

    .venv/bin/python bench/bench_moe_cost.py                      # M=3 and M=5, equal decoders
    .venv/bin/python bench/bench_moe_cost.py --decoder scaled     # decoder width ~ voxels per axis
    .venv/bin/python bench/bench_moe_cost.py --step lowest --filter highest

The GFLOPs use the project's convention (moenerf/cost.py); on a trained mixture the pipeline's
results.json has the same split (``cost.flops_share_by_part``).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import peak_rss_mib, print_table  # noqa: E402
from bench_moe_step import make_experts, ray_batch, step  # noqa: E402

from moenerf import cost  # noqa: E402
from moenerf.moe import MoEConfig, build_moe  # noqa: E402
from moenerf.render import render_image  # noqa: E402
from moenerf.train import build_optimizer, render_settings_for  # noqa: E402


class _Scene:
    """What render_settings_for reads of a scene (the bench's rays start at radius 3)."""

    near, far, background = 0.1, 6.0, (1.0, 1.0, 1.0)


def scale_decoders(experts: list, top_hidden: int) -> list:
    """Rebuild each expert's colour MLP with a width proportional to its voxels per axis, the
    highest keeping ``top_hidden`` (the paper's "resolution methods favour low-resolution
    models": an expert whose per-point cost falls with its resolution)."""
    from moenerf.fields import build_field

    top = experts[-1].resolution()["voxel_grid"][0]
    out = []
    for e in experts:
        n = e.resolution()["voxel_grid"][0]
        hidden = max(8, int(round(top_hidden * n / top)))
        kw = {**e.init_kwargs(), "mlp_hidden": hidden}
        f = build_field("dense", **kw)
        with torch.no_grad():
            f.density_grid.grid.copy_(e.density_grid.grid)
            f.feature_grid.grid.copy_(e.feature_grid.grid)
        out.append(f)
    return out


def split_flops(meter: cost.FlopMeter, single: bool) -> dict[str, float]:
    parts = {"filter": 0.0, "gate": 0.0, "experts": 0.0}
    for name, flops in meter.flops.items():
        if name == "filter" or (single and name.endswith(".density")):
            parts["filter"] += flops
        elif name == "gate":
            parts["gate"] += flops
        else:
            parts["experts"] += flops
    return parts


def shares(meter: cost.FlopMeter, m: int) -> str:
    counts = [meter.points.get(f"expert{i}.forward", 0) for i in range(m)]
    total = sum(counts)
    return "/".join(f"{c / total:.2f}" for c in counts) if total else "-"


def measure(m: int, args) -> list[dict]:
    experts = make_experts(args.base, m, args.hidden, args.seed)
    if args.decoder == "scaled":
        experts = scale_decoders(experts, args.hidden)
    filt = {"init": args.filter, "step": args.step}
    gate = {"resolution": args.gate_res or None}
    configs = {
        "highest alone": copy.deepcopy(experts[-1]),
        "Top-1": build_moe(copy.deepcopy(experts), MoEConfig(top_k=1, gate=gate, filter=filt)),
        "Top-2": build_moe(copy.deepcopy(experts), MoEConfig(top_k=2, gate=gate, filter=filt)),
        "Ens": build_moe(copy.deepcopy(experts), MoEConfig(ensemble=True, filter=filt)),
    }
    settings = {k: render_settings_for(f, _Scene(), 0.5, 1e-4) for k, f in configs.items()}

    gen = torch.Generator().manual_seed(args.seed + 7)
    o, d, _ = ray_batch(args.image * args.image, gen)
    rows: dict[str, dict] = {}
    for name, f in configs.items():
        f.eval()
        with cost.FlopMeter() as meter, torch.no_grad():
            out = render_image(f, o, d, settings[name], None, chunk=8192)
        parts = split_flops(meter, name == "highest alone")
        total = sum(parts.values())
        rows[name] = {
            "M": m, "config": name,
            "step voxels": round(settings[name].step_size / settings["highest alone"].step_size, 3),
            "points/ray": out["num_samples"] / o.shape[0],
            "GFLOPs/img": total / 1e9,
            "filter": parts["filter"] / 1e9, "gate": parts["gate"] / 1e9, "experts": parts["experts"] / 1e9,
            "gate share": parts["gate"] / total if total else 0.0,
            "expert shares": shares(meter, m) if name != "highest alone" else "-",
        }
        if name != "highest alone":
            rows[name]["gate/cheapest"] = (f.gate.flops_per_point() / min(e.flops_per_point()["forward"] for e in f.experts)
                                           if f.gate is not None else 0.0)
    base_flops = rows["highest alone"]["GFLOPs/img"]
    for r in rows.values():
        r["x highest"] = r["GFLOPs/img"] / base_flops if base_flops else float("nan")
    rows["Top-2"]["x Ens"] = rows["Top-2"]["GFLOPs/img"] / rows["Ens"]["GFLOPs/img"]

    if args.steps <= 0:  # FLOPs and points only (deterministic: no need for an idle machine)
        return list(rows.values())
    optimizers = {k: build_optimizer(f) for k, f in configs.items()}
    for f in configs.values():
        f.train()
    timings: dict[str, dict] = {k: {} for k in configs}
    for it in range(args.warmup + args.steps):
        batch = ray_batch(args.batch, gen)
        jitter = torch.rand(args.batch, generator=gen)
        for name, f in configs.items():  # interleaved: same batch, same load
            step(f, optimizers[name], batch, settings[name], jitter, timings[name], measure=it >= args.warmup)
    base_step = statistics.median(timings["highest alone"]["step"])
    for name, t in timings.items():
        med = statistics.median(t["step"])
        rows[name]["step ms"] = 1e3 * med
        rows[name]["step x"] = med / base_step
        rows[name]["saved MiB"] = statistics.median(t["saved"]) / 2**20
    return list(rows.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experts", default="3,5", help="values of M, comma-separated")
    ap.add_argument("--base", type=int, default=40, help="voxels per axis of the lowest expert")
    ap.add_argument("--hidden", type=int, default=64, help="colour-MLP width of the (highest) expert (the pipelines' 64)")
    ap.add_argument("--decoder", default="equal", choices=["equal", "scaled"], help="equal widths, or width ~ voxels per axis")
    ap.add_argument("--filter", default="lowest", choices=["lowest", "highest"], help="which expert V_D is baked from")
    ap.add_argument("--step", default="finest", help="filter.step: finest | lowest | source | an expert index")
    ap.add_argument("--gate-res", type=int, default=0, help="V_G voxels per axis (0: the mixture's default)")
    ap.add_argument("--image", type=int, default=100, help="an image is image x image rays")
    ap.add_argument("--batch", type=int, default=1024, help="rays per training step (the pipelines' 1024)")
    ap.add_argument("--steps", type=int, default=8, help="timed training steps (0: FLOPs and points only)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    for m in [int(v) for v in args.experts.split(",")]:
        rows = measure(m, args)
        print_table(rows, f"M={m} dense experts from {args.base}^3 (x2 voxels each), decoders {args.decoder} "
                          f"(highest {args.hidden} wide), V_D from {args.filter}, step in voxels of the {args.step} expert; "
                          f"{args.image}x{args.image}-ray image; step: {args.batch} rays, median of {args.steps}, "
                          f"{args.threads} thread(s)")
        print()
    print(f"peak RSS of the process: {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
