"""Dense-grid expert on the built-in scenes: training samples/s, achieved FLOP/s as a
ratio to the float32 matmul ceiling measured in the same run, and the PSNR-vs-training-
seconds curve (test PSNR at checkpoints of the training time).

    python bench/bench_dense.py                      # all built-in scenes, default config
    python bench/bench_dense.py --scenes diffuse --seconds 120 --eval-images 5

The curve is the figure to hold against the official TensoRF code on a machine like ours
(DESIGN.md, "Speed on the CPU": ~31.5 dB at 175 s, 33.2 dB at 350 s, 34.0 dB at 630 s).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import matmul_ceiling_gflops, peak_rss_mib, print_table  # noqa: E402

from moenerf.data.blender import load_blender  # noqa: E402
from moenerf.data.simulate import simulate  # noqa: E402
from moenerf.evaluate import EvalConfig, evaluate_field  # noqa: E402
from moenerf.fields import build_field  # noqa: E402
from moenerf.train import TrainConfig, train_field  # noqa: E402


def expert_defaults(family: str) -> dict:
    import yaml

    path = Path(__file__).resolve().parents[1] / "conf" / "expert" / f"{family}.yaml"
    data = yaml.safe_load(path.read_text()) if path.is_file() else {}
    return dict(data.get("kwargs") or {})


def run_scene(name: str, data_root: Path, args) -> list[dict]:
    data = data_root / name
    if not (data / "transforms_train.json").is_file():
        simulate(name, data)
    scene = load_blender(data)
    torch.manual_seed(0)
    field = build_field(args.family, aabb=scene.aabb.tolist(), **expert_defaults(args.family))
    cfg = TrainConfig(steps=args.steps, batch_rays=args.batch_rays, progress=False, log_every=25)
    curve: list[dict] = []
    checkpoints = [float(s) for s in args.curve.split(",")]
    train_time = 0.0
    flops_per_sample = field.flops_per_point()["forward"]
    # train in slices of wall time; evaluate (outside the timed part) after each slice
    for target in checkpoints:
        slice_cfg = TrainConfig(**{**cfg.__dict__, "max_seconds": target})
        result = train_field(field, scene, slice_cfg, out_dir=args.workdir / name)
        field = result.field
        train_time = result.total_seconds
        ev = evaluate_field(field, scene, EvalConfig(max_images=args.eval_images, write_renders=False),
                            occupancy=result.occupancy)
        hist = result.history[-1] if result.history else {}
        curve.append({
            "scene": name,
            "train s": round(train_time, 1),
            "step": result.final_step,
            "test PSNR": ev["metrics"]["psnr"]["mean"],
            "SSIM": ev["metrics"]["ssim"]["mean"],
            "rays/s": hist.get("rays_per_s"),
            "samples/ray": hist.get("samples_per_ray"),
            # forward + backward ~ 3x the forward FLOPs per sample (the usual convention)
            "train GFLOP/s": (hist.get("rays_per_s", 0) * hist.get("samples_per_ray", 0) * 3 * flops_per_sample) / 1e9,
        })
        if result.final_step >= args.steps:
            break
    return curve


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="diffuse,glossy,translucent")
    p.add_argument("--family", default="dense")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-rays", type=int, default=TrainConfig.batch_rays)
    p.add_argument("--curve", default="60,120,240,420,600", help="training seconds at which to evaluate")
    p.add_argument("--eval-images", type=int, default=10)
    p.add_argument("--data", default=None, help="folder for simulated datasets (default: a temp folder)")
    args = p.parse_args()
    ceiling = matmul_ceiling_gflops()
    print(f"float32 matmul ceiling: {ceiling:.1f} GFLOP/s with {torch.get_num_threads()} threads")
    with tempfile.TemporaryDirectory() as tmp:
        data_root = Path(args.data) if args.data else Path(tmp) / "data"
        args.workdir = Path(tmp) / "runs"
        rows = []
        for name in args.scenes.split(","):
            rows += run_scene(name, data_root, args)
    for r in rows:
        r["of ceiling"] = r["train GFLOP/s"] / ceiling
    print_table(rows, title=f"{args.family} expert: test PSNR vs training seconds")
    print(f"peak RSS: {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
