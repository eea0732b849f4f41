"""Mixture probes without the pipeline: pretrain the experts once, then finetune and evaluate
one mixture configuration per call (what docs/moe.md's "Efficiency" tables came from).

    # the scene and the experts, once (into DIR): 48^3 / 61^3 / 76^3 dense experts with equal
    # 64-wide decoders (e0 e1 e2) and resolution-scaled ones (w0 w1, 40 and 51 wide), and the
    # baseline: e2 trained PRE + FT steps
    python bench/bench_moe_probe.py DIR pretrain e0 e1 e2 w0 w1 base
    # one mixture over e0 e1 e2 (experts "e") or w0 w1 e2 ("w"), FT finetune steps (0: as built),
    # MoEConfig as JSON; prints one JSON line (PSNR, GFLOPs/img, points per ray, FLOP split,
    # shares) and appends it to DIR/results.jsonl
    python bench/bench_moe_probe.py DIR mixture top1_st w '{"top_k": 1, "gate": {"straight_through": true}}'
    python bench/bench_moe_probe.py DIR single base

Sizes: 100x100 diffuse scene, 100 train / 10 test views, 1024 rays per step, PRE=1000 pretraining
and FT=500 finetune steps (``--pre``, ``--ft``), ``--threads`` torch threads (1).  Run it under
the shared machine's heavy-job lock: it trains.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moenerf.data.blender import load_blender  # noqa: E402
from moenerf.evaluate import EvalConfig, evaluate_field  # noqa: E402
from moenerf.fields import build_field  # noqa: E402
from moenerf.fields.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from moenerf.moe import build_moe  # noqa: E402
from moenerf.train import TrainConfig, train_field  # noqa: E402

EXPERTS = {"e0": (110592, 64), "e1": (221184, 64), "e2": (442368, 64), "w0": (110592, 40), "w1": (221184, 51)}
SETS = {"e": ["e0", "e1", "e2"], "w": ["w0", "w1", "e2"]}
REPO = Path(__file__).resolve().parents[1]


def scene(root: Path):
    data = root / "diffuse"
    if not data.exists():
        import yaml

        from moenerf.data.simulate import simulate

        spec = yaml.safe_load((REPO / "conf" / "scene" / "diffuse.yaml").read_text())
        simulate(spec, root / "diffuse.partial", resolution=100, num_train=100, num_val=0, num_test=10)
        (root / "diffuse.partial").rename(data)
    return load_blender(data, background="white")


def train_cfg(steps: int, seed: int, occupancy_start: int) -> TrainConfig:
    return TrainConfig(steps=steps, batch_rays=1024, checkpoint_every=500, log_every=50, occupancy_every=100,
                       occupancy_start=occupancy_start, progress=False, seed=seed)


def pretrain(root: Path, names: list[str], args) -> None:
    sc = scene(root)
    for name in names:
        out = root / name
        if name == "base":  # the highest expert's training state, continued FT steps
            out.mkdir(parents=True, exist_ok=True)
            if not (out / "checkpoint.pt").exists():
                shutil.copyfile(root / "e2" / "checkpoint.pt", out / "checkpoint.pt")
            voxels, hidden, steps = EXPERTS["e2"][0], EXPERTS["e2"][1], args.pre + args.ft
        else:
            (voxels, hidden), steps = EXPERTS[name], args.pre
        field = build_field("dense", aabb=sc.aabb.tolist(), num_voxels=voxels, mlp_hidden=hidden, upsample_steps=[])
        t = time.time()
        res = train_field(field, sc, train_cfg(steps, args.seed, 50), out_dir=out)
        occ = res.occupancy.state_dict() if res.occupancy is not None else None
        save_checkpoint(out / "field.pt", res.field, occupancy=occ)
        print(f"{name}: trained {steps} steps in {time.time() - t:.0f} s", flush=True)


def evaluate(root: Path, name: str, field, occupancy, extra: dict) -> None:
    out = root / "runs" / name
    r = evaluate_field(field, scene(root), EvalConfig(write_renders=False, extra_images_views=0), out_dir=out,
                       occupancy=occupancy)
    m = r["metrics"]
    row = {"name": name, "psnr": round(m["psnr"]["mean"], 3), "gflops": round(m["gflops_per_image"], 3),
           "points_per_ray": round(m["samples_per_ray"], 2),
           "flops_share": {k: round(v, 3) for k, v in r["cost"]["flops_share_by_part"].items()},
           "shares": {k: round(v, 3) for k, v in (m.get("point_shares") or {}).items()}, **extra}
    print(json.dumps(row), flush=True)
    with open(root / "results.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("what", choices=["pretrain", "mixture", "single"])
    ap.add_argument("rest", nargs="*")
    ap.add_argument("--pre", type=int, default=1000)
    ap.add_argument("--ft", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    root = args.dir
    if args.what == "pretrain":
        pretrain(root, args.rest or list(EXPERTS) + ["base"], args)
    elif args.what == "single":
        field, extra = load_checkpoint(root / args.rest[0] / "field.pt")
        evaluate(root, args.rest[0], field, extra.get("occupancy"), {})
    else:
        name, which = args.rest[0], args.rest[1]
        cfg = json.loads(args.rest[2]) if len(args.rest) > 2 else {}
        loaded = [load_checkpoint(root / n / "field.pt") for n in SETS[which]]
        moe = build_moe([f for f, _ in loaded], cfg, occupancies=[x.get("occupancy") for _, x in loaded])
        t = time.time()
        occupancy = None
        if args.ft > 0:
            res = train_field(moe, scene(root), train_cfg(args.ft, args.seed, 0))
            moe, occupancy = res.field, res.occupancy
        evaluate(root, name, moe, occupancy, {"experts": which, "cfg": cfg, "finetune_steps": args.ft,
                                              "train_s": round(time.time() - t, 1)})


if __name__ == "__main__":
    main()
