"""Real training steps, timed: one expert of the quick preset trained from scratch on a simulated
scene (occupancy refreshes, carving, skipping, the trainer's guards: everything a pipeline stage
does per step), reporting CPU and wall seconds per step, training PSNR and peak RSS.

``bench_families.py`` times the fields alone on a fixed batch; this one times what a stage pays.
With ``--baseline REV`` the revision's ``moenerf`` (``git archive``) is run beside the working
tree's, ``--rounds`` times alternately, and the ratio of the best CPU seconds is printed: a
speed-up measured under the same conditions.  ``--native`` compares the working tree with its
own native lookups off (``MOENERF_NATIVE=0``, moenerf/fields/native) instead.  ``--together``
runs each round's two children at once, one per core: on a machine whose speed drifts within
minutes both then see the same drift.  The PSNR column shows whether the numerics moved.

    .venv/bin/python bench/bench_train_step.py                        # expert2 of the quick preset
    .venv/bin/python bench/bench_train_step.py --factor 1 --steps 300 --baseline b92d05b
    .venv/bin/python bench/bench_train_step.py --data DIR              # an existing dataset folder
    .venv/bin/python bench/bench_train_step.py --native --together --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_families import export_revision  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
import torch
from moenerf.data.formats import load_scene
from moenerf.fields import build_field, families
from moenerf.scenebox import scene_box
from moenerf.train import TrainConfig, train_field
a = json.loads(sys.argv[1])
torch.set_num_threads(a["threads"])
torch.manual_seed(0)
scene = load_scene(a["data"])
cfg = TrainConfig(steps=a["steps"], batch_rays=a["rays"], checkpoint_every=0, checkpoint_seconds=0,
                  checkpoint_fraction=0, log_every=50, occupancy_every=100, occupancy_start=50, progress=False, seed=0)
box, _ = scene_box(scene, cfg)
kwargs = families()[a["family"]].scale_capacity({**a["kwargs"], "aabb": box.tolist()}, a["factor"])
field = build_field(a["family"], **kwargs)
c0, t0 = time.process_time(), time.perf_counter()
res = train_field(field, scene, cfg)
cpu, wall = time.process_time() - c0, time.perf_counter() - t0
last = res.history[-1]
import moenerf
print(json.dumps({"moenerf": moenerf.__file__, "cpu_ms_per_step": 1000 * cpu / a["steps"], "wall_ms_per_step": 1000 * wall / a["steps"],
                  "train_psnr": last["psnr"], "samples_per_ray": last["samples_per_ray"],
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def start(code_root: str | None, spec: dict, native: bool = True) -> tuple[subprocess.Popen, str | None]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([p for p in (code_root, str(ROOT), env.get("PYTHONPATH")) if p])
    env["MOENERF_NATIVE"] = "1" if native else "0"
    # run from a neutral folder: ``python -c`` puts the current folder first on sys.path, which
    # would shadow the revision's code with a checkout's
    child = subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(spec)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=tempfile.gettempdir())
    return child, code_root


def finish(started: tuple[subprocess.Popen, str | None]) -> dict:
    child, code_root = started
    stdout, stderr = child.communicate()
    out = subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr)
    if out.returncode != 0:
        raise SystemExit(f"training child failed ({code_root or 'working tree'}):\n{out.stderr[-1500:]}")
    row = json.loads(out.stdout.strip().splitlines()[-1])
    expected = Path(code_root or ROOT).resolve()
    if expected not in Path(row["moenerf"]).resolve().parents:
        raise SystemExit(f"the child imported moenerf from {row['moenerf']}, not from {expected}")
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="", help="a dataset folder (default: the diffuse scene simulated at --resolution)")
    p.add_argument("--resolution", type=int, default=100)
    p.add_argument("--family", default="dense")
    p.add_argument("--factor", type=float, default=4.0, help="capacity factor of the expert (quick preset: 1, 2, 4)")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--rays", type=int, default=1024)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--baseline", default="", help="a git revision to run beside the working tree")
    p.add_argument("--native", action="store_true", help="compare the working tree with its native lookups off")
    p.add_argument("--together", action="store_true", help="run each round's two children at once, one per core")
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    if args.native and args.baseline:
        raise SystemExit("bench_train_step: --native compares the working tree with itself; leave out --baseline")
    base = export_revision(args.baseline) if args.baseline else ""
    other = args.baseline if base else ("native off" if args.native else "")
    tmp = ""
    try:
        data = args.data
        if not data:
            tmp = tempfile.mkdtemp(prefix="moenerf-bench-scene-")
            data = str(Path(tmp) / "diffuse")
            subprocess.run([sys.executable, "-m", "moenerf", "simulate", "diffuse", "--out", data, "--resolution",
                            str(args.resolution), "--num-train", "100", "--num-val", "0", "--num-test", "1"],
                           check=True, capture_output=True, cwd=ROOT)
        # the quick preset's smallest expert (conf/experiment/quick.yaml, conf/expert/dense.yaml), scaled by
        # --factor as the pipeline scales it: the decoder widens with the voxels per axis (63 wide at x4)
        kwargs = ({"num_voxels": 110592, "mlp_hidden": 40, "upsample_steps": [], "decoder_scaling": "resolution"}
                  if args.family == "dense" else {})
        spec = {"data": data, "family": args.family, "kwargs": kwargs, "factor": args.factor, "steps": args.steps,
                "rays": args.rays, "threads": args.threads}
        rows: dict[str, list[dict]] = {"working tree": [], other: []} if other else {"working tree": []}
        for _ in range(max(1, args.rounds) if other else 1):
            if not other:
                rows["working tree"].append(finish(start(None, spec)))
                continue
            pair = [(None, True), (None, False)] if args.native else [(None, True), (base, True)]
            if args.together:
                started = [start(root, spec, native) for root, native in pair]
                results = [finish(s) for s in started]
            else:
                results = [finish(start(root, spec, native)) for root, native in pair]
            rows["working tree"].append(results[0])
            rows[other].append(results[1])
    finally:
        for d in (base, tmp):
            if d:
                shutil.rmtree(d, ignore_errors=True)
    print(f"{args.family} x{args.factor:g}, {args.steps} steps of {args.rays} rays, {args.threads} thread(s), "
          f"{'data ' + args.data if args.data else f'diffuse at {args.resolution} px'}")
    print(f"{'code':14s} {'CPU ms/step':>12s} {'wall ms/step':>13s} {'train PSNR':>11s} {'samples/ray':>12s} {'peak RSS MiB':>13s}   (each run)")
    best = {}
    for name, runs in rows.items():
        for r in runs:
            print(f"{name:14s} {r['cpu_ms_per_step']:12.1f} {r['wall_ms_per_step']:13.1f} {r['train_psnr']:11.2f} "
                  f"{r['samples_per_ray']:12.1f} {r['peak_rss_mib']:13.0f}")
        best[name] = min(r["cpu_ms_per_step"] for r in runs)
    if other:
        ratios = [b["cpu_ms_per_step"] / a["cpu_ms_per_step"] for a, b in zip(rows["working tree"], rows[other])]
        print(f"CPU per step, best of {args.rounds}: {other} {best[other]:.1f} ms, working tree "
              f"{best['working tree']:.1f} ms: {best[other] / best['working tree']:.2f}x less CPU per step "
              f"(per round{', run together' if args.together else ''}: {', '.join(f'{r:.2f}x' for r in ratios)})")


if __name__ == "__main__":
    main()
