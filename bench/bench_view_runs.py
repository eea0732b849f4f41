"""The dense expert's colour MLP with the view encoding once per sample against once per ray.

The renderer packs each ray's samples together with the ray's direction, so the view encoding
and its first-layer product need computing once per ray (``encoding.view_encoding``, ``MLP(...,
groups=)``).  This times one forward and backward of the colour MLP, the view encoding included,
both ways on the same batch, alternated call by call in one process (so a drift of the machine's
speed hits both alike), and prints the medians, their ratio, the largest output difference and
the peak RSS.

    .venv/bin/python bench/bench_view_runs.py                       # the quick preset's expert2 decoder
    .venv/bin/python bench/bench_view_runs.py --hidden 40 --rays 4096 --repeats 20
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import peak_rss_mib, print_table  # noqa: E402

from moenerf.fields.encoding import MLP, positional_encoding, positional_encoding_dim, view_encoding  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hidden", type=int, default=63, help="decoder width (the quick preset's expert2: 63)")
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--features", type=int, default=12)
    ap.add_argument("--view-freqs", type=int, default=4)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--samples", type=int, default=32, help="mean samples per ray (each ray 10 to 2x-10)")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    for name in ("rays", "repeats", "threads"):
        if getattr(args, name) < 1:
            raise SystemExit(f"bench_view_runs: --{name} must be >= 1, got {getattr(args, name)}")
    if args.samples < 11:
        raise SystemExit(f"bench_view_runs: --samples must be >= 11 (each ray gets 10 to 2x-10), got {args.samples}")
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    mlp = MLP([args.features + positional_encoding_dim(3, args.view_freqs)] + [args.hidden] * args.layers + [3])
    counts = torch.randint(10, 2 * args.samples - 9, (args.rays,), generator=gen)
    ray_of_sample = torch.repeat_interleave(torch.arange(args.rays), counts)
    dirs = torch.nn.functional.normalize(torch.randn(args.rays, 3, generator=gen), dim=1)
    feat = torch.randn(ray_of_sample.shape[0], args.features, generator=gen, requires_grad=True)

    def step(per_ray: bool) -> torch.Tensor:
        d = dirs.index_select(0, ray_of_sample)
        if per_ray:
            view, runs = view_encoding(d, args.view_freqs, feat.dtype)
        else:
            view, runs = positional_encoding(d, args.view_freqs), None
        out = mlp(feat, view, groups=runs)
        out.sum().backward()
        return out.detach()

    outs = {False: step(False), True: step(True)}  # warm-up, and the outputs compared
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.repeats):
        for per_ray in (False, True):
            t0 = time.process_time()
            step(per_ray)
            times[per_ray].append(time.process_time() - t0)
    med = {k: 1000 * statistics.median(v) for k, v in times.items()}
    rows = [{"view encoding": "per sample", "CPU ms (median)": round(med[False], 2)},
            {"view encoding": "per ray", "CPU ms (median)": round(med[True], 2)}]
    print_table(rows, f"colour MLP {mlp.widths}, forward + backward, {feat.shape[0]} samples of {args.rays} rays, "
                      f"{args.threads} thread(s), {args.repeats} alternated calls each")
    print(f"per ray / per sample: {med[True] / med[False]:.3f}x the CPU time; "
          f"max |output difference| {float((outs[True] - outs[False]).abs().max()):.2e}; "
          f"peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
