"""The paper's claims, re-measured: ``python -m pipelines.claims [size=full|smoke] [claims=C1,C5] [OVERRIDE ...]``.

Each claim of the paper (C1..C8, :data:`CLAIMS`; what each measures: docs/claims.md) is a sweep:
a list of pipeline jobs -- ``python -m pipelines.run`` configs, composed by the same Hydra
composition from the size's overrides (``conf/claims/<size>.yaml``) -- run one after another
in this process over one work folder.  The stage cache therefore trains each expert, each
mixture and each control once for every claim that uses it: the dense M=3 diffuse pipeline is
a job of C1, C2, C3, C4, C6, C7 and C8 and runs once.  ``claims=C5`` reruns one claim (whatever
it shares with the others comes from the cache).

MLflow: one ``claims`` run holds one run per claim, which holds its jobs' pipeline runs; the
report (:mod:`pipelines.claims_report`: a table per claim beside the paper's figure, a verdict
in words, the PSNR-vs-GFLOPs plot of the paper's Fig. 3 per scene) is logged to the ``claims``
run and written to ``<workdir>/claims/<time>/``.

Why not ``python -m pipelines.run -m``: a claim's jobs are not a Cartesian grid (C4's variants
change different keys, C8 crosses scenes with lambdas), and the verdicts need every job of a
claim at once; composing each job with ``compose_config`` gives the same configs and the same
stage keys as ``pipelines.run`` would.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

CONF_DIR = Path(__file__).resolve().parent.parent / "conf" / "claims"
CLAIM_IDS = ("C1", "C2", "C3", "C4", "C5", "C6", "C7", "C8")


@dataclass
class Job:
    """One pipeline of a claim: ``label`` names it in the claim's table, ``overrides`` make its config."""

    claim: str
    label: str
    overrides: list[str]
    axes: dict[str, Any] = field(default_factory=dict)


def load_size(name: str) -> dict[str, Any]:
    """``conf/claims/<name>.yaml`` as a plain dict (the axes of every claim at that size)."""
    from omegaconf import OmegaConf

    path = CONF_DIR / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in CONF_DIR.glob("*.yaml"))
        raise ValueError(f"size: unknown claims size {name!r}; known: {', '.join(known)}")
    size = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    size["name"] = name
    return size


def _standard(size: dict[str, Any], family: str = "dense", scene: str | None = None, num_experts: int | None = None) -> list[str]:
    """The overrides of the claims' common pipeline: ``family``'s experts on ``scene``, M experts, Top-2."""
    return [*size["families"][family], *size.get("base", []), f"scene={scene or size['scene']}",
            f"moe.num_experts={int(num_experts or size['num_experts'])}"]


def _single_expert_variants(size: dict[str, Any]) -> list[tuple[str, list[str]]]:
    """C4: the baseline's expert alone (M=1, trained like the baseline: pretraining + the finetune's
    steps, optimizer state kept), and its three naive upgrades, as override lists."""
    from moenerf.fields import families
    from pipelines.config import compose_config

    cfg = compose_config(_standard(size))
    M = int(cfg["moe"]["num_experts"])
    factor = float(cfg["expert"]["capacity_factors"][M - 1])
    kwargs = cfg["expert"]["kwargs"]
    if cfg["expert"]["family"] != "dense":
        raise ValueError("C4's variants are defined for the dense family (size: families.dense)")
    width = int(families()["dense"].scale_capacity(dict(kwargs), factor)["mlp_hidden"])
    step = float(cfg["train"]["pretrain"].get("step_ratio") or 0.5)
    single = ["moe.num_experts=1", "moe.top_k=[]", "moe.ensemble=false", "controls=[baseline]", "eval.experts=false"]
    return [
        ("single expert", [*single, f"expert.capacity_factors=[{factor}]"]),
        # 2x the voxels per axis (8x the voxels), the decoder kept at the reference's width
        ("2x resolution", [*single, f"expert.capacity_factors=[{8 * factor}]", "expert.kwargs.decoder_scaling=fixed",
                           f"expert.kwargs.mlp_hidden={width}"]),
        ("2x MLP width", [*single, f"expert.capacity_factors=[{factor}]", "expert.kwargs.decoder_scaling=fixed",
                          f"expert.kwargs.mlp_hidden={2 * width}"]),
        ("half step", [*single, f"expert.capacity_factors=[{factor}]", f"train.pretrain.step_ratio={step / 2}",
                       f"eval.step_ratio={step / 2}"]),
    ]


def claim_jobs(claim: str, size: dict[str, Any]) -> list[Job]:
    """The pipelines of ``claim`` at ``size``; a job another claim shares is the same config
    (hence the same stage keys: served by the cache)."""
    std = _standard(size)
    if claim == "C1":
        return [Job(claim, f"{fam}/{scene}", _standard(size, fam, scene), {"family": fam, "scene": scene})
                for fam in size["families"] for scene in size["scenes"]]
    if claim == "C2":
        return [Job(claim, f"M={m}", [*_standard(size, num_experts=m), "moe.ensemble=true"], {"M": int(m)})
                for m in size["ensemble_experts"]]
    if claim == "C3":
        return [Job(claim, "paper weights (Eq. 11-12)", std, {"weights": "paper"}),
                Job(claim, "uniform weights (Eq. 10)", [*std, "moe.weights=uniform"], {"weights": "uniform"})]
    if claim == "C4":
        return [Job(claim, "Top-2 mixture", std, {"variant": "mixture"}),
                *[Job(claim, name, [*std, *ov], {"variant": name}) for name, ov in _single_expert_variants(size)]]
    if claim == "C5":
        m = int(size["topk_experts"])
        ks = ",".join(str(k) for k in range(1, m + 1))
        return [Job(claim, f"M={m}", [*_standard(size, num_experts=m), f"moe.top_k=[{ks}]", "moe.ensemble=true"], {"M": m})]
    if claim == "C6":
        jobs = [Job(claim, "grid gate, default resolution", std, {"kind": "grid", "resolution": "default"})]
        jobs += [Job(claim, f"grid gate, {r}^3", [*std, f"moe.gate.resolution={int(r)}"], {"kind": "grid", "resolution": int(r)})
                 for r in size["gate_resolutions"]]
        jobs += [Job(claim, f"{kind} gate", [*std, f"moe.gate.kind={kind}"], {"kind": kind, "resolution": None})
                 for kind in size["gate_kinds"]]
        return jobs
    if claim == "C7":
        return [Job(claim, "pretrained experts", std, {"scratch": False}),
                Job(claim, "experts from scratch", [*std, "scratch=true", "controls=[]", "eval.experts=false"], {"scratch": True})]
    if claim == "C8":
        return [Job(claim, f"{scene}, lambda={lam:g}", [*_standard(size, scene=scene), f"moe.lambda_aux={lam}"],
                    {"scene": scene, "lambda": float(lam)})
                for scene in size["scenes"] for lam in size["lambdas"]]
    raise ValueError(f"claims: unknown claim {claim!r}; known: {', '.join(CLAIM_IDS)}")


def job_record(job: Job, summary: dict[str, Any]) -> dict[str, Any]:
    """What the claims report keeps of a finished pipeline."""
    return {"claim": job.claim, "label": job.label, "axes": job.axes, "overrides": job.overrides,
            "run_id": summary.get("run_id"), "seconds": summary.get("seconds"), "meta": summary.get("meta"),
            "models": summary["models"], "report": (summary.get("report_files") or {}).get("report"),
            "stages_ran": sum(1 for s in summary["stages"].values() if not s["cached"]),
            "stages_cached": sum(1 for s in summary["stages"].values() if s["cached"])}


def run_claims(size_name: str = "full", claims: list[str] | None = None, overrides: list[str] = (), *,
               echo: Callable[[str], None] | None = None, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Run the ``claims`` (default: all) at ``size_name`` and write the report; ``overrides``
    apply to every job (``workdir=...``, ``tracking=off``, ``threads=1``, ...)."""
    from pipelines.claims_report import analyse, write_claims_report
    from pipelines.config import compose_config
    from pipelines.run import run_pipeline
    from pipelines.tracking import Tracker, resolve_tracking

    say = echo or (lambda s: None)
    size = load_size(size_name)
    selected = list(claims or CLAIM_IDS)
    for c in selected:
        if c not in CLAIM_IDS:
            raise ValueError(f"claims: unknown claim {c!r}; known: {', '.join(CLAIM_IDS)}")
    plan = {c: claim_jobs(c, size) for c in selected}
    configs = {c: [compose_config([*j.overrides, *overrides]) for j in jobs] for c, jobs in plan.items()}  # errors before any run
    first = next(iter(configs.values()))[0]
    workdir = Path(first["workdir"])
    out = Path(out_dir) if out_dir else workdir / "claims" / time.strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    tracking = resolve_tracking(first.get("tracking"), workdir)
    tracker = Tracker(tracking) if tracking else None
    parent = tracker.start_run(f"claims:{size_name}:{','.join(selected)}", tags={"moenerf.kind": "claims"}) if tracker else None
    t0 = time.perf_counter()
    records: dict[str, list[dict[str, Any]]] = {}
    tables = []
    try:
        n_total = sum(len(j) for j in plan.values())
        n = 0
        for claim, jobs in plan.items():
            run = tracker.start_run(f"claim:{claim}", parent_run_id=parent, tags={"moenerf.kind": "claim"}) if tracker else None
            records[claim] = []
            for job, cfg in zip(jobs, configs[claim]):
                n += 1
                say(f"== {claim} {job.label} (job {n}/{n_total}) ==")
                summary = run_pipeline(cfg, parent_run_id=run, run_name=f"{claim}:{job.label}", echo=echo)
                records[claim].append(job_record(job, summary))
            table = analyse(claim, records[claim])
            tables.append(table)
            say(f"{claim}: {table['verdict']}")
            if tracker:
                tracker.set_tags(run, {"verdict": table["verdict"][:5000]})
                tracker.log_dict(run, table, "claim.json")
                tracker.end_run(run, "FINISHED")
            # after every claim, so a run stopped part-way keeps the tables of the claims it finished
            files = write_claims_report(tables, records, size, out, seconds=time.perf_counter() - t0,
                                        overrides=list(overrides), pending=[c for c in selected if c not in records])
        seconds = time.perf_counter() - t0
    except BaseException as exc:
        if tracker:
            with contextlib.suppress(Exception):
                tracker.end_run(parent, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED", exc)
        raise
    if tracker:
        for path in files.values():
            tracker.log_artifact(parent, path, "report")
        tracker.log_metrics(parent, {"claims_seconds": seconds})
        tracker.set_tags(parent, {f"verdict.{t['id']}": t["verdict"][:250] for t in tables})
        tracker.end_run(parent, "FINISHED")
    return {"tables": tables, "files": {k: str(v) for k, v in files.items()}, "run_id": parent, "seconds": seconds}


USAGE = """usage: python -m pipelines.claims [size=full|smoke] [claims=C1,C2,...] [OVERRIDE ...]

Re-measure the paper's claims (docs/claims.md): each claim is a sweep of pipelines.run jobs over
one work folder (the stage cache shares experts between claims); the report sets each of our
figures beside the paper's, with a verdict in words.

  size=NAME     conf/claims/NAME.yaml: full (default; about two hours on 2 cores, cache cold)
                or smoke (minutes; its figures mean nothing)
  claims=LIST   which claims, comma-separated (default: all of C1..C8)
  OVERRIDE      any pipelines.run override, applied to every job: workdir=DIR (default: outputs),
                tracking=off, threads=1, ...
"""


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in args):
        print(USAGE)
        return 0
    size, claims, overrides = "full", None, []
    for a in args:
        if a.startswith("size="):
            size = a.split("=", 1)[1]
        elif a.startswith("claims="):
            claims = [c.strip().upper() for c in a.split("=", 1)[1].split(",") if c.strip()]
        elif "=" in a:
            overrides.append(a)
        else:
            print(f"pipelines.claims: error: {a!r} is not KEY=VALUE (see --help)", file=sys.stderr)
            return 2
    from pipelines.config import ConfigValidationError

    try:
        result = run_claims(size, claims, overrides, echo=lambda s: print(s, flush=True))
    except (ValueError, ConfigValidationError) as exc:
        print(f"pipelines.claims: error: {exc}", file=sys.stderr)
        return 2
    print()
    for t in result["tables"]:
        print(f"{t['id']} ({t['title']}): {t['verdict']}")
    print(f"claims report: {result['files']['report']}  ({result['seconds'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
