"""DVGO's masked Adam, probed for quality: the quick preset's highest expert trained from scratch
with dense Adam (what moenerf does) and with grid rows that got no gradient this step left out
of the update (their values and moments untouched, as DVGO's CUDA ``masked_adam`` does), on the
feature grid alone or on both grids; each evaluated on the test views.

A masked update is what would let a sparse backward skip the dense grid gradient, the dense Adam
pass and the gradient guard's norm over the whole grid, about a tenth of a dense training step
(docs/moe.md, "A third machine, and DVGO's masked Adam").  The masking here is computed from the dense
gradient, so this probe is no faster: it measures only what masking does to the quality.

    .venv/bin/python bench/probe_masked_adam.py                       # 1500 steps, about 8 minutes
    .venv/bin/python bench/probe_masked_adam.py --steps 300 --variants dense,features
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from moenerf import train as trainer  # noqa: E402

VARIANTS = {"dense": (), "features": ("feature_grid",), "grids": ("feature_grid", "density_grid")}


class MaskedAdam(torch.optim.Adam):
    """Adam where, in the param groups named in ``masked``, a row of a grid (its last axis: the
    channels of one vertex) whose gradient is all zero keeps its value and both moments; the
    rows with a gradient take Adam's update with the bias correction of the group's step count.
    Other groups take torch's Adam unchanged."""

    def __init__(self, params, masked: tuple[str, ...], **kwargs) -> None:
        super().__init__(params, **kwargs)
        self.masked = tuple(masked)

    @torch.no_grad()
    def step(self, closure=None):
        held = []
        for group in self.param_groups:
            if group.get("name") not in self.masked:
                continue
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32)
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros_like(p)
                state["step"] += 1
                t = float(state["step"])
                channels = p.shape[-1]
                g = p.grad.reshape(-1, channels)
                rows = (g != 0).any(dim=1).nonzero()[:, 0]
                g = g.index_select(0, rows)
                m_all, v_all = state["exp_avg"].view(-1, channels), state["exp_avg_sq"].view(-1, channels)
                m = m_all.index_select(0, rows).mul_(beta1).add_(g, alpha=1 - beta1)
                v = v_all.index_select(0, rows).mul_(beta2).addcmul_(g, g, value=1 - beta2)
                denom = (v / (1 - beta2**t)).sqrt_().add_(group["eps"])
                p.view(-1, channels).index_add_(0, rows, m / denom, alpha=-group["lr"] / (1 - beta1**t))
                m_all.index_copy_(0, rows, m)
                v_all.index_copy_(0, rows, v)
                held.append((p, p.grad))
                p.grad = None  # the masked rows are done: torch's Adam below skips this tensor
        try:
            return super().step(closure)
        finally:
            for p, g in held:
                p.grad = g


def masked_optimizer(masked: tuple[str, ...]):
    """A stand-in for :func:`moenerf.train.build_optimizer`: its param groups (learning rates,
    betas, fused) in a :class:`MaskedAdam`, so the unmasked groups step exactly as in training."""
    build_plain = trainer.build_optimizer

    def build(field, base_lrs=None):
        return MaskedAdam(build_plain(field, base_lrs).param_groups, masked)

    return build


def run_variant(name: str, scene, args) -> dict:
    from moenerf.evaluate import EvalConfig, evaluate_field
    from moenerf.fields import build_field, families
    from moenerf.scenebox import scene_box
    from moenerf.train import TrainConfig, train_field

    torch.manual_seed(0)
    cfg = TrainConfig(steps=args.steps, batch_rays=args.rays, checkpoint_every=0, checkpoint_seconds=0,
                      checkpoint_fraction=0, log_every=50, occupancy_every=100, occupancy_start=50, progress=False,
                      seed=0)
    box, _ = scene_box(scene, cfg)
    # the quick preset's smallest expert (conf/experiment/quick.yaml, conf/expert/dense.yaml), scaled by --factor
    kwargs = {"num_voxels": 110592, "mlp_hidden": 40, "upsample_steps": [], "decoder_scaling": "resolution",
              "aabb": box.tolist()}
    field = build_field("dense", **families()["dense"].scale_capacity(kwargs, args.factor))
    original = trainer.build_optimizer
    trainer.build_optimizer = original if not VARIANTS[name] else masked_optimizer(VARIANTS[name])
    try:
        c0 = time.process_time()
        res = train_field(field, scene, cfg)
        cpu = time.process_time() - c0
    finally:
        trainer.build_optimizer = original
    results = evaluate_field(field, scene, EvalConfig(max_images=args.eval_images, write_renders=False),
                             occupancy=res.occupancy)
    return {"variant": name, "test_psnr": results["metrics"]["psnr"]["mean"], "train_psnr": res.history[-1]["psnr"],
            "cpu_s": cpu, "views": results["scene"]["num_images"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", default="dense,features,grids", help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--resolution", type=int, default=100)
    p.add_argument("--factor", type=float, default=4.0, help="capacity factor of the expert (quick preset: 1, 2, 4)")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--rays", type=int, default=1024)
    p.add_argument("--eval-images", type=int, default=50, help="test views evaluated (0: all)")
    args = p.parse_args()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        raise SystemExit(f"--variants: unknown {', '.join(unknown) or '(none given)'}; known: {', '.join(VARIANTS)}")
    torch.set_num_threads(1)
    from moenerf.data.formats import load_scene

    with tempfile.TemporaryDirectory(prefix="moenerf-probe-") as tmp:
        data = str(Path(tmp) / "diffuse")
        subprocess.run([sys.executable, "-m", "moenerf", "simulate", "diffuse", "--out", data, "--resolution",
                        str(args.resolution), "--num-train", "100", "--num-val", "0", "--num-test", "50"],
                       check=True, capture_output=True, cwd=ROOT)
        scene = load_scene(data)
        rows = [run_variant(v, scene, args) for v in variants]
    print(f"the dense expert x{args.factor:g}, {args.steps} steps of {args.rays} rays, one thread, diffuse at {args.resolution} px, "
          f"{rows[0]['views']} test views")
    print(f"{'Adam':10s} {'test PSNR':>10s} {'vs dense':>9s} {'train PSNR':>11s} {'train CPU s':>12s}")
    ref = next((r["test_psnr"] for r in rows if r["variant"] == "dense"), None)
    for r in rows:
        delta = f"{r['test_psnr'] - ref:+9.2f}" if ref is not None else f"{'':>9s}"
        print(f"{r['variant']:10s} {r['test_psnr']:10.2f} {delta} {r['train_psnr']:11.2f} {r['cpu_s']:12.1f}")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB "
          "(the masked variants compute their masks from dense gradients: their CPU seconds are not a speed)")


if __name__ == "__main__":
    main()
