"""The expert families side by side: training and rendering samples/s, achieved FLOP/s as a
ratio to the float32 matmul ceiling measured in the same run, and peak memory.

For each registered family (dense, tensorf, hash, ...) it builds the field with its default
constructor arguments (what ``moenerf fit --expert NAME`` trains), or with the kwargs of
``conf/expert/NAME.yaml`` (``--source conf``: the smallest expert of a mixture), optionally
rescaled with the family's own ``scale_capacity`` to the parameter count of one family
(``--match dense``).  Then, on one batch of rays x samples spread along camera rays through a
box like the built-in scenes' (as the renderer would sample them, before any skipping):

* train samples/s: ``field(x, d)`` + an MSE on colour and a density term + backward + one step
  of the trainer's optimizer (``moenerf.train.build_optimizer``: Adam, fused where available);
* render samples/s: ``field(x, d)`` under ``torch.no_grad()``;
* GFLOP/s from ``flops_per_point()["forward"]`` x samples/s (x3 for training: forward plus
  a backward of about twice the forward), and its ratio to the matmul ceiling;
* peak RSS: each family runs in its own process, so the figure is that family's alone.

Timings are the median of ``--repeats`` runs after a warm-up.  On a machine shared with
other work the medians still move by tens of percent from run to run; compare families
within one run, and read the ceiling ratio (measured in the same run) rather than raw rates.

``--baseline REV`` measures a git revision's code beside the working tree's, in the same run:
the revision's ``moenerf`` is exported to a temporary folder (``git archive``), and each family
is measured ``--rounds`` times alternately with each code (a process each), keeping each one's
best median, so a change's speed-up is a ratio of two figures taken under the same conditions
(the ``x baseline`` columns).  The batch, the kwargs and the seeds are the same for both.

    .venv/bin/python bench/bench_families.py                       # 4096 rays x 64 samples, 2 threads
    .venv/bin/python bench/bench_families.py --source conf --match dense
    .venv/bin/python bench/bench_families.py --rays 1024 --families tensorf,hash --repeats 5
    .venv/bin/python bench/bench_families.py --baseline b92d05b --threads 1
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import matmul_ceiling_gflops, peak_rss_mib, print_table  # noqa: E402

# The built-in diffuse scene's box (a non-cubic one, like most scenes).
AABB = [[-1.05, -1.05, -0.65], [1.05, 1.05, 0.49]]


def conf_kwargs(family: str) -> dict:
    import yaml

    path = Path(__file__).resolve().parents[1] / "conf" / "expert" / f"{family}.yaml"
    if not path.is_file():
        return {}
    return dict((yaml.safe_load(path.read_text()) or {}).get("kwargs") or {})


def field_kwargs(family: str, source: str) -> dict:
    kwargs = conf_kwargs(family) if source == "conf" else {}
    return {"aabb": AABB, **kwargs}


def build(family: str, kwargs: dict):
    from moenerf.fields import build_field

    return build_field(family, **kwargs)


def matched_kwargs(family: str, kwargs: dict, target_params: int) -> dict:
    """Rescale ``kwargs`` with the family's scale_capacity until its parameter count is near the target."""
    from moenerf.fields import families

    cls = families()[family]
    for _ in range(3):
        params = build(family, kwargs).num_parameters()
        if abs(params - target_params) <= 0.05 * target_params:
            break
        try:
            kwargs = cls.scale_capacity(dict(kwargs), target_params / params)
        except NotImplementedError:
            break
    return kwargs


def ray_samples(rays: int, samples: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Points spread evenly along rays from cameras on a sphere (radius 4) that look at the box,
    ray-major like the renderer's packed samples: x, d [rays * samples, 3]."""
    from moenerf.cameras import ray_aabb_intersect

    g = torch.Generator().manual_seed(seed)
    aabb = torch.tensor(AABB)
    cam = torch.nn.functional.normalize(torch.randn(rays, 3, generator=g), dim=-1) * 4.0
    target = aabb[0] + torch.rand(rays, 3, generator=g) * (aabb[1] - aabb[0])
    d = torch.nn.functional.normalize(target - cam, dim=-1)
    t0, t1 = ray_aabb_intersect(cam, d, aabb)
    s = (torch.arange(samples, dtype=torch.float32) + torch.rand(rays, 1, generator=g)) / samples  # [R, S]
    t = t0[:, None] + (t1 - t0).clamp(min=0)[:, None] * s
    x = (cam[:, None, :] + d[:, None, :] * t[..., None]).reshape(-1, 3)
    x = torch.minimum(torch.maximum(x, aabb[0]), aabb[1])
    return x.contiguous(), d[:, None, :].expand(rays, samples, 3).reshape(-1, 3).contiguous()


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up: allocator, caches, optimizer state
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure_family(family: str, kwargs: dict, rays: int, samples: int, repeats: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    from moenerf.train import build_optimizer

    field = build(family, kwargs)
    x, d = ray_samples(rays, samples)
    target = torch.rand(x.shape[0], 3, generator=torch.Generator().manual_seed(1))
    optimizer = build_optimizer(field)
    n = x.shape[0]

    def train_step() -> None:
        rgb, sigma = field(x, d)
        loss = torch.mean((rgb - target) ** 2) + 1e-4 * sigma.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def render() -> None:
        with torch.no_grad():
            field(x, d)

    def density() -> None:
        with torch.no_grad():
            field.density(x)

    field.train()
    t_train = _median_seconds(train_step, repeats)
    field.eval()
    t_render = _median_seconds(render, repeats)
    t_density = _median_seconds(density, repeats)
    fpp = field.flops_per_point()
    return {
        "family": family,
        "params": field.num_parameters(),
        "fwd FLOP/pt": int(fpp["forward"]),
        "train samples/s": n / t_train,
        "render samples/s": n / t_render,
        "density samples/s": n / t_density,
        "train GFLOP/s": 3 * fpp["forward"] * n / t_train / 1e9,
        "render GFLOP/s": fpp["forward"] * n / t_render / 1e9,
        "peak RSS MiB": peak_rss_mib(),
        "resolution": str(field.resolution().get("voxel_grid")),
    }


def set_allocator(choice: str) -> str:
    """The C allocator of this (fresh) process, before torch allocates: ``heap`` is what the CLI
    and every pipeline stage set (``moenerf.allocator.keep_heap``), ``system`` glibc's default.
    The working tree's module is loaded by path, so a baseline revision gets the same setting."""
    import importlib.util
    import os

    path = Path(__file__).resolve().parents[1] / "moenerf" / "allocator.py"
    spec = importlib.util.spec_from_file_location("_bench_allocator", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    os.environ[module.ENV] = choice
    return module.keep_heap()


def _child(queue, code_root, allocator, *args) -> None:
    if code_root:  # another revision's moenerf, ahead of the working tree's
        sys.path.insert(0, code_root)
    try:
        applied = set_allocator(allocator)
        import moenerf

        expected = Path(code_root or Path(__file__).resolve().parents[1]).resolve()
        if expected not in Path(moenerf.__file__).resolve().parents:
            raise RuntimeError(f"imported moenerf from {moenerf.__file__}, not from {expected}")
        queue.put({**measure_family(*args), "allocator": applied})
    except Exception as e:  # report, do not hang the parent
        queue.put({"family": args[0], "error": f"{type(e).__name__}: {e}"})


def export_revision(rev: str) -> str:
    """The ``moenerf`` package of git revision ``rev`` in a temporary folder; its path."""
    repo = Path(__file__).resolve().parents[1]
    out = tempfile.mkdtemp(prefix="moenerf-baseline-")
    try:
        archive = subprocess.run(["git", "-C", str(repo), "archive", rev, "moenerf"], check=True, capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        shutil.rmtree(out, ignore_errors=True)
        raise SystemExit(f"--baseline {rev}: git archive failed: {e.stderr.decode().strip()}") from None
    subprocess.run(["tar", "-x", "-C", out], input=archive, check=True)
    return out


def run_child(ctx, code_root: str, allocator: str, *args) -> dict:
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, code_root, allocator, *args))
    proc.start()
    row = queue.get()
    proc.join()
    return row


def best(rows: list[dict]) -> dict:
    """Of several measurements of one family, the one with the highest train rate (least disturbed)."""
    ok = [r for r in rows if "error" not in r]
    return max(ok, key=lambda r: r["train samples/s"]) if ok else rows[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--families", default="dense,tensorf,hash", help="comma separated; missing ones are skipped")
    p.add_argument("--source", choices=("defaults", "conf"), default="defaults",
                   help="constructor defaults (moenerf fit) or conf/expert/NAME.yaml kwargs")
    p.add_argument("--match", default="", help="rescale every family to this family's parameter count")
    p.add_argument("--rays", type=int, default=4096)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--baseline", default="", help="a git revision to measure beside the working tree (e.g. a commit of main)")
    p.add_argument("--rounds", type=int, default=2, help="with --baseline: alternations of the two codes per family")
    p.add_argument("--allocator", choices=("heap", "system"), default="heap",
                   help="the working tree's C allocator: heap (what the CLI and the stages set) or glibc's default")
    p.add_argument("--baseline-allocator", choices=("heap", "system"), default="system",
                   help="the baseline's: system (what its CLI had before moenerf.allocator) or heap (same as the tree)")
    args = p.parse_args()

    from moenerf.fields import families

    known = families()
    wanted = [f for f in args.families.split(",") if f]
    missing = [f for f in wanted if f not in known]
    if missing:
        print(f"skipping families that are not registered: {', '.join(missing)}")
    wanted = [f for f in wanted if f in known]
    all_kwargs = {f: field_kwargs(f, args.source) for f in wanted}
    if args.match:
        if args.match not in known:
            raise SystemExit(f"--match {args.match!r}: not a registered family")
        target = build(args.match, field_kwargs(args.match, args.source)).num_parameters()
        all_kwargs = {f: matched_kwargs(f, kw, target) for f, kw in all_kwargs.items()}

    baseline_root = export_revision(args.baseline) if args.baseline else ""  # a bad revision fails first
    torch.set_num_threads(args.threads)
    ceiling_before = matmul_ceiling_gflops()
    ctx = mp.get_context("spawn")
    rows, base_rows = [], []
    try:
        for family in wanted:
            child_args = (family, all_kwargs[family], args.rays, args.samples, args.repeats, args.threads)
            if not baseline_root:
                rows.append(run_child(ctx, "", args.allocator, *child_args))
                continue
            mine, theirs = [], []
            for _ in range(max(1, args.rounds)):
                mine.append(run_child(ctx, "", args.allocator, *child_args))
                theirs.append(run_child(ctx, baseline_root, args.baseline_allocator, *child_args))
            rows.append(best(mine))
            base_rows.append(best(theirs))
    finally:
        if baseline_root:
            shutil.rmtree(baseline_root, ignore_errors=True)
    ceiling = max(ceiling_before, matmul_ceiling_gflops())
    for r in rows + base_rows:
        if "error" not in r:
            r["train / ceiling"] = r["train GFLOP/s"] / ceiling
            r["render / ceiling"] = r["render GFLOP/s"] / ceiling
    for r, b in zip(rows, base_rows):
        if "error" not in r and "error" not in b:
            r["train x baseline"] = r["train samples/s"] / b["train samples/s"]
            r["render x baseline"] = r["render samples/s"] / b["render samples/s"]
            r["density x baseline"] = r["density samples/s"] / b["density samples/s"]
    print(f"{args.rays} rays x {args.samples} samples = {args.rays * args.samples:,} points per batch, "
          f"{args.threads} threads, kwargs from {args.source}{', matched to ' + args.match if args.match else ''}; "
          f"float32 matmul ceiling {ceiling:.1f} GFLOP/s (best of before/after); allocator {args.allocator}"
          + (f", baseline's {args.baseline_allocator}" if args.baseline else ""))
    print_table(rows, "families side by side (median of %d%s)" % (
        args.repeats, f", best of {args.rounds} rounds alternated with {args.baseline}" if args.baseline else ""))
    if base_rows:
        print_table(base_rows, f"the same at {args.baseline}")
    for family in wanted:
        kw = {k: v for k, v in all_kwargs[family].items() if k != "aabb"}
        print(f"  {family}: {kw or 'constructor defaults'}")


if __name__ == "__main__":
    main()
