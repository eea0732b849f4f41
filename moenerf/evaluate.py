"""Evaluation on held-out views and the auditable ``results.json``.

For every test view: render (chunked, no gradients), clip to [0, 1], compute
PSNR / SSIM / LPIPS against the ground truth composited on the same background,
and count FLOPs from what actually ran (a :class:`~moenerf.cost.FlopMeter`
around the renders).  The file records the aggregate and per-image metrics, the
evaluation protocol, the FLOP and parameter conventions, the config and timings.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import platform
import statistics
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

import moenerf
from moenerf.config import EvalConfig  # noqa: F401  (defined in the torch-free moenerf.config; importable from here)
from moenerf.cost import FLOPS_CONVENTION, FlopMeter
from moenerf.data.images import write_image
from moenerf.data.scene import Scene
from moenerf.fields.base import Field
from moenerf.guards import NonFiniteError, check_finite_field
from moenerf.metrics import IMAGE_METRIC_PROTOCOL, PARAMETER_CONVENTION, count_nonzero, load_lpips, lpips_or_none, psnr, ssim
from moenerf.occupancy import OccupancyGrid
from moenerf.render import RenderSettings, render_image
from moenerf.train import render_settings_for

RESULTS_NAME = "results.json"
SSIM_MIN_SIZE = 11  # the gaussian window
LPIPS_MIN_SIZE = 31  # AlexNet's second pooling


def _sha256(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def _stats(values: list[float | None]) -> dict[str, float | None]:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "std": None}
    return {"mean": float(statistics.fmean(vals)), "std": float(statistics.pstdev(vals)) if len(vals) > 1 else 0.0}


def build_eval_occupancy(field: Field, settings: RenderSettings, resolution: int) -> OccupancyGrid | None:
    if resolution <= 0:
        return None
    grid = OccupancyGrid(field.aabb, resolution)
    grid.update(field.skip_density, settings.step_size, settings.skip_threshold)
    return grid


def evaluate_field(
    field: Field,
    scene: Scene,
    cfg: EvalConfig | None = None,
    out_dir: str | Path | None = None,
    extra: dict[str, Any] | None = None,
    occupancy: OccupancyGrid | dict | None = None,
) -> dict[str, Any]:
    """Evaluate and (with ``out_dir``) write ``results.json`` and ``renders/``.  ``extra`` is
    merged into the file (config, training info, budget statements).  ``occupancy``: the
    empty-space grid the field was trained with (``TrainResult.occupancy`` or its state dict);
    without it one is built from ``field.skip_density``."""
    cfg = cfg or EvalConfig()
    field.eval()
    check_finite_field(field, "evaluation")  # a NaN field must not score (all its samples would be skipped)
    split = scene.split(cfg.split)
    n_views = split.num_images if cfg.max_images <= 0 else min(cfg.max_images, split.num_images)
    settings = render_settings_for(field, scene, cfg.step_ratio, cfg.skip_threshold)
    device = field.aabb.device
    out_dir = Path(out_dir) if out_dir is not None else None
    render_dir = out_dir / "renders" if out_dir is not None else None
    if render_dir is not None and cfg.write_renders:
        render_dir.mkdir(parents=True, exist_ok=True)

    lpips_model, lpips_reason = load_lpips(cfg.lpips_weights)
    if min(split.height, split.width) < LPIPS_MIN_SIZE:
        lpips_model, lpips_reason = None, f"images of {split.height}x{split.width} are smaller than LPIPS-alex needs ({LPIPS_MIN_SIZE}x{LPIPS_MIN_SIZE})"
    if isinstance(occupancy, dict):
        occupancy = OccupancyGrid.from_state_dict(occupancy)
    if occupancy is None:
        occupancy = build_eval_occupancy(field, settings, cfg.occupancy_resolution)
    field.begin_evaluation()
    origins_all, dirs_all = split.rays()
    per_image: list[dict[str, Any]] = []
    meter = FlopMeter()
    render_seconds = 0.0
    total_samples = 0
    H, W = split.height, split.width
    observer = field.evaluation_observer()  # a mixture records the grid entries read, for its pruned ||w||_0
    views: list[tuple[torch.Tensor, torch.Tensor, dict[str, Any]]] = []
    for i in range(n_views):
        o, d = origins_all[i].to(device), dirs_all[i].to(device)
        observed = observer.seconds if observer is not None else 0.0
        t0 = time.perf_counter()
        with meter, torch.no_grad(), (observer if observer is not None else contextlib.nullcontext()):
            out = render_image(field, o, d, settings, occupancy, cfg.chunk)
        render_seconds += time.perf_counter() - t0 - ((observer.seconds - observed) if observer is not None else 0.0)
        views.append((o, d, {k: out[k] for k in ("rgb", "opacity", "depth")}))
        total_samples += out["num_samples"]
        if not bool(torch.isfinite(out["rgb"]).all()):
            bad = int((~torch.isfinite(out["rgb"]).all(dim=-1)).sum())
            raise NonFiniteError(f"evaluation: view {split.names[i]}: the field renders {bad} non-finite pixels")
        pred = out["rgb"].reshape(H, W, 3).clamp(0, 1).float().cpu().numpy()
        gt = split.images[i].numpy()
        name = Path(split.names[i]).name
        row = {
            "name": split.names[i],
            "psnr": psnr(pred, gt),
            "ssim": ssim(pred, gt) if min(H, W) >= SSIM_MIN_SIZE else None,
            "lpips": lpips_or_none(pred, gt, lpips_model) if min(H, W) >= LPIPS_MIN_SIZE else None,
            "samples_per_ray": out["num_samples"] / (H * W),
            "prediction_sha256": _sha256((pred * 255).round().astype(np.uint8)),
        }
        per_image.append(row)
        if render_dir is not None and cfg.write_renders:
            write_image(render_dir / f"{name}.png", pred)
            if i < cfg.extra_images_views:
                _write_extra_images(field, o, d, settings, occupancy, cfg.chunk, H, W, render_dir, name)

    nonzero = count_nonzero(field)
    flops = meter.summary()
    # what the field adds on its own (a mixture: routing shares, pruned ||w||_0): Field.extra_results
    rays = (origins_all[:n_views].reshape(-1, 3).to(device), dirs_all[:n_views].reshape(-1, 3).to(device))
    field_extra = field.extra_results(rays, settings, occupancy, cfg.chunk, views=spread(views, cfg.check_views))
    results: dict[str, Any] = {
        "moenerf_version": moenerf.__version__,
        "evaluated_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "scene": {"name": scene.name, "split": cfg.split, "num_images": n_views, "height": H, "width": W,
                  "background": list(scene.background), "near": scene.near, "far": scene.far,
                  "aabb": scene.aabb.tolist(), "images": scene.meta.get("images")},
        "field": {"family": field.family, "aabb": field.aabb.tolist(), "resolution": field.resolution(), "init_kwargs_keys": sorted(field.init_kwargs())},
        "metrics": {
            "psnr": _stats([r["psnr"] for r in per_image]),
            "ssim": _stats([r["ssim"] for r in per_image]),
            "lpips": _stats([r["lpips"] for r in per_image]),
            "lpips_unavailable_reason": lpips_reason,
            "lpips_weights": getattr(lpips_model, "sources", None),  # which file(s) the score came from
            "ssim_unavailable_reason": None if min(H, W) >= SSIM_MIN_SIZE else f"images of {H}x{W} are smaller than the {SSIM_MIN_SIZE}x{SSIM_MIN_SIZE} SSIM window",
            "gflops_per_image": flops["total_flops"] / max(n_views, 1) / 1e9,
            "nonzero_parameters": nonzero["nonzero"],
            "total_parameters": nonzero["total"],
            "samples_per_ray": total_samples / max(n_views * H * W, 1),
        },
        "per_image": per_image,
        "cost": {"flops_by_component_per_image": {k: v["flops"] / max(n_views, 1) for k, v in flops["by_component"].items()},
                 "points_by_component_per_image": {k: v["points"] / max(n_views, 1) for k, v in flops["by_component"].items()},
                 "flops_share_by_part": flops_share_by_part(flops),
                 "parameters_by_tensor": nonzero["tensors"]},
        "timings": {"render_seconds": render_seconds, "render_seconds_per_image": render_seconds / max(n_views, 1)},
        "protocol": {
            "image_metrics": IMAGE_METRIC_PROTOCOL,
            "flops": FLOPS_CONVENTION,
            "parameters": PARAMETER_CONVENTION,
            "render": {**asdict(cfg), "step_size": settings.step_size},
        },
        "environment": {"torch": torch.__version__, "python": platform.python_version(), "threads": torch.get_num_threads(),
                        "device": str(device)},
    }
    for section, value in field_extra.items():
        if section == "metrics":
            results["metrics"].update(value)
        else:
            results[section] = value
    if extra:
        results.update(extra)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / (RESULTS_NAME + ".tmp")
        tmp.write_text(json.dumps(results, indent=2, default=_json_default))
        tmp.replace(out_dir / RESULTS_NAME)
    return results


def spread(items: list, count: int) -> list:
    """``count`` of ``items`` spread evenly from the first to the last (all of them when there
    are no more than ``count``; none for 0), in their order."""
    n = len(items)
    if count <= 0 or n == 0:
        return []
    if count >= n:
        return list(items)
    return [items[round(i * (n - 1) / max(count - 1, 1))] for i in range(count)]


def flops_share_by_part(flops: dict[str, Any]) -> dict[str, float]:
    """Share of the total FLOPs per part of the field: cost components grouped by the name
    before the first dot (``expert0.forward`` and ``expert0.density`` are ``expert0``; a mixture's
    ``filter`` and ``gate`` are parts of their own).  Sums to 1 (empty for no FLOPs)."""
    total = float(flops["total_flops"])
    parts: dict[str, float] = {}
    for name, rec in flops["by_component"].items():
        part = name.split(".", 1)[0]
        parts[part] = parts.get(part, 0.0) + float(rec["flops"])
    return {k: v / total for k, v in sorted(parts.items())} if total > 0 else {}


def _write_extra_images(field, origins, dirs, settings, occupancy, chunk, H, W, render_dir: Path, name: str) -> None:
    def render_view(any_field: Field) -> dict[str, torch.Tensor]:
        out = render_image(any_field, origins, dirs, settings, occupancy, chunk)
        return {"rgb": out["rgb"].reshape(H, W, 3), "opacity": out["opacity"].reshape(H, W), "depth": out["depth"].reshape(H, W)}

    with torch.no_grad():
        pictures = field.extra_images(render_view)
    for key, img in pictures.items():
        write_image(render_dir / f"{name}_{key}.png", img.clamp(0, 1).float().cpu().numpy())


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
