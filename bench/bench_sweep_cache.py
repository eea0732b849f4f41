"""What the stage cache saves on a sweep: a 3x3 lambda x M sweep (tiny settings) run once with
stage caching and once with caching disabled, in-process, one job after the other.

    .venv/bin/python bench/bench_sweep_cache.py [--lambdas 1e-4,1e-3,1e-2] [--experts 2,3,4]
                                                [--preset tiny] [--tracking] [--threads 1] [--set KEY=VALUE ...]

Prints the wall time of each sweep, their ratio, the stages and optimisation steps each one
executed, and the no-cache cost estimated from the cached sweep's own stage times (every stage
of every job at the time it took when it ran) as a cross-check of the measured ratio.  With the
tiny preset fixed per-stage costs (evaluation, the report's plots) weigh as much as training;
``--set train.pretrain.steps=200`` shows a sweep where training dominates.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_sweep(workdir: Path, points: list[list[str]], cache: bool, tracking: bool, threads: int) -> dict:
    from pipelines.config import compose_config
    from pipelines.run import run_pipeline, steps_executed

    t0 = time.perf_counter()
    jobs = []
    for overrides in points:
        cfg = compose_config([*overrides, f"workdir={workdir}", f"cache={str(cache).lower()}", f"threads={threads}",
                              "tracking=local" if tracking else "tracking=off"])
        jobs.append(run_pipeline(cfg))
    wall = time.perf_counter() - t0
    stages = [s for j in jobs for s in j["stages"].values()]
    return {
        "wall": wall,
        "jobs": jobs,
        "stages_run": sum(not s["cached"] for s in stages),
        "stages_reused": sum(bool(s["cached"]) for s in stages),
        "steps": sum(steps_executed(j) for j in jobs),
        "stage_seconds_run": sum(float(s["seconds"] or 0) for s in stages if not s["cached"]),
        "stage_seconds_all": sum(float(s["seconds"] or 0) for s in stages),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lambdas", default="1e-4,1e-3,1e-2")
    p.add_argument("--experts", default="2,3,4")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--tracking", action="store_true", help="track to a SQLite MLflow store (off: measure compute only)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra Hydra override (repeatable)")
    p.add_argument("--only-cached", action="store_true", help="skip the uncached sweep; report the estimate only")
    p.add_argument("--keep", help="keep the work folders under this directory")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from pipelines.config import expand_sweep

    points = expand_sweep([f"experiment={args.preset}", f"moe.lambda_aux={args.lambdas}", f"moe.num_experts={args.experts}", *args.set])
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-sweep-cache-"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        print(f"sweep: {len(points)} jobs (lambda in {{{args.lambdas}}} x M in {{{args.experts}}}), preset {args.preset}, "
              f"{args.threads} thread(s), tracking {'on' if args.tracking else 'off'}")
        # one throwaway job first: lazy imports, kernel warm-up and the first plot would otherwise
        # be charged to whichever sweep runs first
        run_sweep(root / "warmup", points[:1], True, args.tracking, args.threads)
        cached = run_sweep(root / "cached", points, True, args.tracking, args.threads)
        print(f"with stage cache : {cached['wall']:8.1f} s wall   stages run {cached['stages_run']:3d}, reused {cached['stages_reused']:3d}   "
              f"optimisation steps {cached['steps']}")
        estimate = cached["stage_seconds_all"] / max(cached["stage_seconds_run"], 1e-9)
        print(f"estimated no-cache cost from the stage times: {cached['stage_seconds_all']:.1f} s of stages vs "
              f"{cached['stage_seconds_run']:.1f} s run -> {estimate:.2f}x")
        if not args.only_cached:
            uncached = run_sweep(root / "uncached", points, False, args.tracking, args.threads)
            print(f"without cache    : {uncached['wall']:8.1f} s wall   stages run {uncached['stages_run']:3d}, reused "
                  f"{uncached['stages_reused']:3d}   optimisation steps {uncached['steps']}")
            print(f"ratio (no cache / cache): wall {uncached['wall'] / cached['wall']:.2f}x, "
                  f"optimisation steps {uncached['steps'] / max(cached['steps'], 1):.2f}x")
            diff = [(a["meta"]["lambda_aux"], a["meta"]["num_experts"], m["label"]) for a, b in zip(cached["jobs"], uncached["jobs"])
                    for m, n in zip(a["models"], b["models"]) if m["psnr"] != n["psnr"]]
            print("results identical with and without the cache" if not diff else f"results differ for {diff}")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
