"""Command line: ``python -m moenerf`` (or the ``moenerf`` console script).

    moenerf simulate SCENE --out DIR            write a simulated scene as a Blender-format dataset
    moenerf fit DIR --expert dense --out RUN    train one expert, evaluate it, write RUN/results.json
    moenerf fit DIR --moe RUN1,RUN2,RUN3 --top-k 2 --out RUN
                                                finetune a mixture of pretrained experts jointly
    moenerf evaluate RUN                        re-evaluate a saved run's checkpoint
    moenerf demo [--scene diffuse]              simulate + fit + evaluate + print the table

Errors are one line on stderr and exit code 2; nothing already written is removed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

RUN_CONFIG = "run.json"
FIELD_CHECKPOINT = "field.pt"


def _parse_sets(items: list[str] | None) -> dict[str, Any]:
    """``--set key=value`` pairs; values are parsed as JSON when they can be (numbers, lists)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _train_config(args) -> "Any":
    from moenerf.train import TrainConfig

    cfg = TrainConfig()
    for name in ("steps", "batch_rays", "seed", "max_seconds", "checkpoint_every", "checkpoint_seconds"):
        value = getattr(args, name, None)
        if value is not None:
            setattr(cfg, name, value)
    cfg.nonfinite = getattr(args, "on_nonfinite", None) or cfg.nonfinite
    cfg.progress = not args.no_progress
    return cfg


def _eval_config(args) -> "Any":
    from moenerf.evaluate import EvalConfig

    cfg = EvalConfig()
    if getattr(args, "eval_max_images", None) is not None:
        cfg.max_images = args.eval_max_images
    if getattr(args, "lpips_weights", None):
        cfg.lpips_weights = args.lpips_weights
    return cfg


def _load_scene(data: str, background: str, downscale: int, mixed_images: str = "refuse"):
    from moenerf.data.blender import load_blender

    return load_blender(data, background=background, downscale=downscale, mixed_images=mixed_images)


def cmd_simulate(args) -> int:
    from moenerf.data.simulate import simulate

    t0 = time.perf_counter()
    out = simulate(args.scene, args.out, num_train=args.num_train, num_val=args.num_val, num_test=args.num_test,
                   resolution=args.resolution, supersample=args.supersample)
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def _build_moe(args, scene):
    from moenerf.fields.checkpoint import load_checkpoint
    from moenerf.moe import MoEConfig, build_moe

    runs = [r for r in args.moe.split(",") if r]
    if len(runs) < 2 and not args.allow_single:
        raise ValueError("--moe needs at least two expert runs, comma separated")
    loaded = []
    for run in runs:
        field, extra = load_checkpoint(Path(run) / FIELD_CHECKPOINT)
        loaded.append((field.num_parameters(), run, field, extra.get("occupancy")))
    loaded.sort(key=lambda item: item[0])  # increasing resolution
    cfg = MoEConfig(top_k=args.top_k, ensemble=args.ensemble, lambda_aux=args.lambda_aux, **_parse_sets(args.moe_set))
    # the experts' trained occupancy grids: their carved-away space was never optimised, so the
    # density filter baked from an expert must not read it as matter
    moe = build_moe([f for _, _, f, _ in loaded], cfg, occupancies=[o for *_, o in loaded])
    return moe, {"experts": [r for _, r, _, _ in loaded], "moe": {k: v for k, v in vars(cfg).items()}}


def cmd_fit(args) -> int:
    import torch

    from moenerf.evaluate import evaluate_field
    from moenerf.fields import build_field
    from moenerf.fields.checkpoint import save_checkpoint
    from moenerf.train import config_dict, train_field

    torch.manual_seed(args.seed or 0)
    scene = _load_scene(args.data, args.background, args.downscale, args.mixed_images)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.moe:
        field, what = _build_moe(args, scene)
    else:
        kwargs = _parse_sets(args.set)
        field = build_field(args.expert, aabb=scene.aabb.tolist(), **kwargs)
        what = {"expert": args.expert, "expert_kwargs": kwargs}
    field = field.to(args.device)
    train_cfg, eval_cfg = _train_config(args), _eval_config(args)
    run_config = {"data": str(Path(args.data)), "background": args.background, "downscale": args.downscale,
                  "mixed_images": args.mixed_images,
                  **what, "train": config_dict(train_cfg), "eval": vars(eval_cfg)}
    _claim_run_folder(out, run_config, args.force_new)
    (out / RUN_CONFIG).write_text(json.dumps(run_config, indent=2))
    result = train_field(field, scene, train_cfg, out_dir=out)
    occupancy = result.occupancy.state_dict() if result.occupancy is not None else None
    save_checkpoint(out / FIELD_CHECKPOINT, result.field, train_step=result.final_step, occupancy=occupancy)
    training = {"start_step": result.start_step, "steps_run": result.steps_run, "final_step": result.final_step,
                "train_seconds": result.total_seconds, "skipped_steps": result.skipped_steps, "history": result.history}
    results = evaluate_field(result.field, scene, eval_cfg, out, extra={"config": run_config, "training": training},
                             occupancy=occupancy)
    print(format_table([summary_row(results, args.moe and "moe" or args.expert)]))
    print(f"renders: {out / 'renders'}   results: {out / 'results.json'}")
    return 0


def _claim_run_folder(out: Path, run_config: dict, force_new: bool) -> None:
    """Refuse a run folder made by another command (naming the differing keys); with
    ``--force-new`` discard its checkpoint, field and results instead (so the folder never
    shows one run's results under another's config) and train from step 0."""
    from moenerf.evaluate import RESULTS_NAME
    from moenerf.runfolder import check_same_run
    from moenerf.train import CHECKPOINT_NAME

    if force_new:
        for name in (CHECKPOINT_NAME, FIELD_CHECKPOINT, RESULTS_NAME):
            (out / name).unlink(missing_ok=True)
        return
    check_same_run(out / RUN_CONFIG, run_config)


def cmd_evaluate(args) -> int:
    from moenerf.evaluate import EvalConfig, evaluate_field
    from moenerf.fields.checkpoint import load_checkpoint

    run = Path(args.run)
    config_path = run / RUN_CONFIG
    if not config_path.is_file():
        raise FileNotFoundError(f"{run} is not a run folder: {RUN_CONFIG} is missing")
    run_config = json.loads(config_path.read_text())
    field, extra = load_checkpoint(run / FIELD_CHECKPOINT, args.device)
    scene = _load_scene(args.data or run_config["data"], run_config["background"], run_config["downscale"],
                        run_config.get("mixed_images", "refuse"))
    eval_cfg = EvalConfig(**run_config.get("eval", {}))
    if args.eval_max_images is not None:
        eval_cfg.max_images = args.eval_max_images
    if args.lpips_weights:
        eval_cfg.lpips_weights = args.lpips_weights
    previous = json.loads((run / "results.json").read_text()) if (run / "results.json").is_file() else {}
    results = evaluate_field(field, scene, eval_cfg, run, extra={"config": run_config, "training": previous.get("training")},
                             occupancy=extra.get("occupancy"))
    print(format_table([summary_row(results, field.family)]))
    return 0


def cmd_demo(args) -> int:
    base = Path(args.workdir)
    data = base / "data" / args.scene
    if not (data / "transforms_train.json").is_file():
        cmd_simulate(argparse.Namespace(scene=args.scene, out=str(data), num_train=None, num_val=None, num_test=None,
                                        resolution=None, supersample=None))
    fit_args = build_parser().parse_args(["fit", str(data), "--expert", args.expert, "--out", str(base / "runs" / f"{args.scene}-{args.expert}")]
                                         + (["--steps", str(args.steps)] if args.steps else []))
    return cmd_fit(fit_args)


def summary_row(results: dict, label: str) -> dict[str, Any]:
    m = results["metrics"]
    training = results.get("training") or {}
    return {
        "model": label,
        "PSNR": m["psnr"]["mean"],
        "SSIM": m["ssim"]["mean"],
        "LPIPS": m["lpips"]["mean"],
        "GFLOPs/img": m["gflops_per_image"],
        "||w||_0": m["nonzero_parameters"],
        "train s": training.get("train_seconds"),
        "render s/img": results["timings"]["render_seconds_per_image"],
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    def fmt(v: Any) -> str:
        if v is None:
            return "n/a"
        if isinstance(v, float):
            return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
        if isinstance(v, int) and v > 10**5:
            return f"{v / 1e6:.2f}M"
        return str(v)

    keys = list(rows[0])
    cells = [[fmt(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    lines = ["  ".join(k.rjust(w) for k, w in zip(keys, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="moenerf", description="Boost a grid NeRF with a mixture of experts.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="write a simulated scene as a Blender-format dataset")
    s.add_argument("scene", help="a built-in scene name (conf/scene/NAME.yaml) or a scene YAML path")
    s.add_argument("--out", required=True)
    s.add_argument("--num-train", type=int)
    s.add_argument("--num-val", type=int)
    s.add_argument("--num-test", type=int)
    s.add_argument("--resolution", type=int, help="image width and height in pixels")
    s.add_argument("--supersample", type=int, help="sub-pixel rays per axis for anti-aliasing")
    s.set_defaults(func=cmd_simulate)

    def common(q):
        q.add_argument("--device", default="cpu")
        q.add_argument("--eval-max-images", type=int, help="evaluate only the first N test views")
        q.add_argument("--lpips-weights", help="torchvision AlexNet checkpoint (alexnet-owt-7be5be79.pth)")
        q.add_argument("--no-progress", action="store_true")

    f = sub.add_parser("fit", help="train one expert (or a mixture of experts) and evaluate it")
    f.add_argument("data", help="a Blender-format dataset folder")
    f.add_argument("--out", required=True, help="run folder (resumes if it holds a checkpoint)")
    f.add_argument("--expert", default="dense", help="expert family: dense, tensorf, hash")
    f.add_argument("--set", action="append", metavar="KEY=VALUE", help="expert constructor argument (repeatable)")
    f.add_argument("--moe", help="comma-separated run folders of pretrained experts: finetune them as a mixture")
    f.add_argument("--top-k", type=int, default=2)
    f.add_argument("--ensemble", action="store_true", help="the ensemble baseline (k=M, G_i=1/M, no gate)")
    f.add_argument("--lambda-aux", type=float, default=1e-3)
    f.add_argument("--moe-set", action="append", metavar="KEY=VALUE", help="MoEConfig field (repeatable)")
    f.add_argument("--allow-single", action="store_true", help=argparse.SUPPRESS)
    f.add_argument("--steps", type=int)
    f.add_argument("--batch-rays", type=int)
    f.add_argument("--seed", type=int)
    f.add_argument("--max-seconds", type=float)
    f.add_argument("--checkpoint-every", type=int, help="checkpoint every N steps (besides every 10%% of the steps)")
    f.add_argument("--checkpoint-seconds", type=float, help="checkpoint whenever this much training time passed (default 60)")
    f.add_argument("--force-new", action="store_true",
                   help="start over in an --out folder made by another command: its checkpoint is discarded")
    f.add_argument("--on-nonfinite", choices=["stop", "skip"],
                   help="a NaN/inf loss or gradient stops training (default) or drops that step, counted")
    f.add_argument("--background", default="white", choices=["white", "black"])
    f.add_argument("--downscale", type=int, default=1)
    f.add_argument("--mixed-images", choices=["refuse", "allow"], default="refuse",
                   help="images of one dataset in different channels/bit depths: refuse (default) or read "
                        "each by its own channels (no alpha: opaque)")
    common(f)
    f.set_defaults(func=cmd_fit)

    e = sub.add_parser("evaluate", help="re-evaluate a saved run")
    e.add_argument("run")
    e.add_argument("--data", help="dataset folder (default: the one the run was trained on)")
    common(e)
    e.set_defaults(func=cmd_evaluate)

    d = sub.add_parser("demo", help="simulate a built-in scene, train a dense expert, print the table")
    d.add_argument("--scene", default="diffuse")
    d.add_argument("--expert", default="dense")
    d.add_argument("--steps", type=int)
    d.add_argument("--workdir", default="outputs")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, KeyError, NotADirectoryError, PermissionError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"moenerf: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
