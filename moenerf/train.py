"""The optimisation loop: random ray batches over all training pixels.

Works for any field -- a single expert or a mixture -- because it only uses the
field interface: it adds every loss the field reports and every regulariser it
declares, logs every statistic it reports, rebuilds the optimizer when the
field's schedule changes its parameters, and refreshes an occupancy grid from
``field.skip_density`` to skip empty space.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import asdict, dataclass, field as dc_field
from pathlib import Path
from typing import Any, Callable

import torch
from tqdm.auto import tqdm

from moenerf.cameras import ray_aabb_intersect
from moenerf.config import TrainConfig  # noqa: F401  (defined in the torch-free moenerf.config; importable from here)
from moenerf.data.scene import Scene
from moenerf.fields.base import Field
from moenerf.fields.checkpoint import CheckpointError, field_from_payload_record, field_record, read_payload
from moenerf.guards import NonFiniteError, check_finite_field, gradient_problem, step_problem
from moenerf.losses import photometric_loss
from moenerf.metrics.image import psnr_from_mse
from moenerf.occupancy import OccupancyGrid, carved_grid
from moenerf.render import RenderSettings, render_rays, step_from_voxels

CHECKPOINT_NAME = "checkpoint.pt"


@dataclass
class TrainResult:
    field: Field
    start_step: int  # the step training (re)started from: > 0 means it resumed from a checkpoint
    steps_run: int  # optimisation steps executed by this call
    final_step: int
    seconds: float  # training wall time of this call
    total_seconds: float  # including the time recorded in a resumed checkpoint
    history: list[dict[str, float]] = dc_field(default_factory=list)
    # the empty-space grid the field was trained with: it travels with the field (as TensoRF's
    # alpha mask does), because space it marks empty was never trained and may hold fog
    occupancy: OccupancyGrid | None = None
    skipped_steps: int = 0  # steps whose update was dropped for a non-finite loss or gradient


def render_settings_for(field: Field, scene: Scene, step_ratio: float, skip_threshold: float) -> RenderSettings:
    step = step_from_voxels(field.aabb.cpu(), field.resolution()["voxel_grid"], step_ratio)
    # the field sees (and may adjust) what it will be rendered with: see Field.adopt_render_settings
    return field.adopt_render_settings(RenderSettings(step, scene.near, scene.far, scene.background, skip_threshold))


def training_rays(scene: Scene, aabb: torch.Tensor, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All training pixels' rays and colours, minus rays that miss the box (no signal when the
    background is known, as TensoRF does)."""
    split = scene.split("train")
    origins, dirs = split.rays()
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    target = split.images.reshape(-1, 3)
    t0, t1 = ray_aabb_intersect(origins, dirs, aabb.cpu())
    hit = torch.minimum(t1, torch.tensor(scene.far)) > torch.maximum(t0, torch.tensor(scene.near))
    return origins[hit].to(device), dirs[hit].to(device), target[hit].to(device)


def build_optimizer(field: Field, base_lrs: dict[str, float] | None = None) -> torch.optim.Optimizer:
    groups = field.param_groups()
    for g in groups:
        g["initial_lr"] = g["lr"] if base_lrs is None else base_lrs.get(g["name"], g["lr"])
    kwargs: dict[str, Any] = {"betas": (0.9, 0.99)}
    try:
        return torch.optim.Adam(groups, fused=True, **kwargs)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(groups, **kwargs)


def _set_lr(optimizer: torch.optim.Optimizer, step: int, cfg: TrainConfig) -> None:
    factor = cfg.lr_decay ** (step / max(cfg.steps, 1))
    for g in optimizer.param_groups:
        g["lr"] = g["initial_lr"] * factor


NONFINITE_POLICIES = ("stop", "skip")
STATE_KEYS = ("field", "optimizer", "step", "seconds", "occupancy", "history", "rng")


def save_training_state(path: Path, field: Field, optimizer, step: int, seconds: float, occupancy, history, generator,
                        skipped: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": 1,
        "skipped_steps": skipped,
        "field": field_record(field),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "seconds": seconds,
        "occupancy": occupancy.state_dict() if occupancy is not None else None,
        "history": history,
        "rng": generator.get_state(),
    }
    tmp = path.with_suffix(".tmp")
    with _without_crc32():
        torch.save(payload, tmp)
    tmp.replace(path)  # atomic: a kill mid-write leaves the previous checkpoint intact


@contextlib.contextmanager
def _without_crc32():
    """torch.save without the zip records' CRC-32s, which torch.load does not check: the resumable
    state is written several times a stage (a mixture's: 130 MB), and the checksums took about
    half of each write (0.12-0.32 against 0.06 CPU s for 128 MB).  A torn file is still refused
    (the zip's directory is at its end); restored afterwards, so other files keep theirs."""
    from torch.utils.serialization import config

    before = config.save.compute_crc32
    config.save.compute_crc32 = False
    try:
        yield
    finally:
        config.save.compute_crc32 = before


def load_training_state(path: Path, field: Field, device) -> dict[str, Any]:
    """The checkpoint at ``path`` with its field rebuilt (``state["field"]``), refused in one line
    when the file is torn or when it holds another kind of field than the one asked to train."""
    state = read_payload(path, STATE_KEYS)
    record = state["field"]
    wanted = f"{type(field).__module__}.{type(field).__qualname__}"
    if isinstance(record, dict) and record.get("class") != wanted:
        raise CheckpointError(f"{path}: holds a {record.get('family', record.get('class'))} field, not the "
                              f"{field.family} being trained; use another output folder or start over")
    state["field"] = field_from_payload_record(record, device, path)
    return state


def _checkpoint_due(cfg: TrainConfig, step: int, since_last: float) -> bool:
    if step >= cfg.steps:
        return False  # the final checkpoint follows the loop
    if cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0:
        return True
    if cfg.checkpoint_fraction > 0 and step % max(1, math.ceil(cfg.steps * cfg.checkpoint_fraction)) == 0:
        return True
    return cfg.checkpoint_seconds > 0 and since_last >= cfg.checkpoint_seconds


def train_field(
    field: Field,
    scene: Scene,
    cfg: TrainConfig,
    out_dir: str | Path | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train ``field`` on ``scene``'s train split.  With ``out_dir``, checkpoints as
    ``cfg.checkpoint_*`` say and at the end, and resumes from ``out_dir/checkpoint.pt`` when one
    exists (the returned field is then the resumed one; a line on stderr says so)."""
    if cfg.nonfinite not in NONFINITE_POLICIES:
        raise ValueError(f"nonfinite must be one of {', '.join(NONFINITE_POLICIES)}, got {cfg.nonfinite!r}")
    device = field.aabb.device
    generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    ckpt_path = Path(out_dir) / CHECKPOINT_NAME if out_dir is not None else None

    start_step, prior_seconds, history, occupancy, skipped = 0, 0.0, [], None, 0
    optimizer = build_optimizer(field)
    if ckpt_path is not None and ckpt_path.is_file():
        state = load_training_state(ckpt_path, field, device)
        field = state["field"]
        optimizer = build_optimizer(field)
        try:
            optimizer.load_state_dict(state["optimizer"])
            generator.set_state(state["rng"])
        except (ValueError, KeyError, RuntimeError, TypeError) as e:
            raise CheckpointError(f"{ckpt_path}: optimizer state does not fit the field ({' '.join(str(e).split())[:120]})") from None
        start_step, prior_seconds, history = state["step"], state["seconds"], state["history"]
        skipped = int(state.get("skipped_steps", 0))
        if state["occupancy"] is not None:
            occupancy = OccupancyGrid.from_state_dict(state["occupancy"])
        print(f"moenerf: resuming from step {start_step} of {cfg.steps} ({ckpt_path})", file=sys.stderr, flush=True)
    check_finite_field(field, "training" if start_step == 0 else f"resumed training at step {start_step}")
    if occupancy is None and cfg.carve and cfg.occupancy_resolution > 0:
        split = scene.split("train")
        # carving projects world points through the cameras: not for a box in NDC space
        if split.ndc_near is None and bool((split.alphas <= cfg.carve_threshold).any()):
            occupancy = carved_grid(field.aabb, cfg.occupancy_resolution, split, cfg.carve_threshold)
    field.train()

    origins, dirs, target = training_rays(scene, field.aabb, device)
    if origins.shape[0] == 0:
        raise ValueError(f"scene {scene.name!r}: no training ray hits the scene box {field.aabb.tolist()}")
    settings = render_settings_for(field, scene, cfg.step_ratio, cfg.skip_threshold)

    t_begin = time.perf_counter()
    step = start_step
    bar = tqdm(total=cfg.steps, initial=start_step, disable=not cfg.progress, desc=f"train {field.family}", dynamic_ncols=True)
    window_rays, window_t = 0, time.perf_counter()
    last_checkpoint = t_begin
    try:
        while step < cfg.steps:
            if field.update_schedule(step):
                lrs = {g["name"]: g["initial_lr"] for g in optimizer.param_groups}
                optimizer = build_optimizer(field, lrs)
                settings = render_settings_for(field, scene, cfg.step_ratio, cfg.skip_threshold)
            if cfg.occupancy_every > 0 and step >= cfg.occupancy_start and (step - cfg.occupancy_start) % cfg.occupancy_every == 0:
                occupancy = occupancy or OccupancyGrid(field.aabb, cfg.occupancy_resolution)
                field.eval()
                occupancy.update(field.skip_density, settings.step_size, cfg.skip_threshold)
                field.train()
            _set_lr(optimizer, step, cfg)

            idx = torch.randint(0, origins.shape[0], (cfg.batch_rays,), generator=generator).to(device)
            jitter = torch.rand(cfg.batch_rays, generator=generator).to(device) if cfg.jitter else None
            out = render_rays(field, origins.index_select(0, idx), dirs.index_select(0, idx), settings, occupancy, jitter)
            mse = photometric_loss(out.rgb, target.index_select(0, idx))
            losses, stats = field.collect_reports()
            losses.update(field.regularization())
            if cfg.opacity_entropy_weight > 0:
                o = out.opacity.clamp(1e-6, 1 - 1e-6)
                entropy = -(o * torch.log(o) + (1 - o) * torch.log(1 - o)).mean()
                losses["opacity_entropy"] = cfg.opacity_entropy_weight * entropy
            loss = mse + sum(losses.values()) if losses else mse
            optimizer.zero_grad(set_to_none=True)
            terms = {"mse": mse, **losses}
            problem = step_problem(step, loss, terms, field, f"training {field.family}")
            if problem is None and loss.requires_grad:  # every sample may have been skipped: nothing to learn
                loss.backward()
                problem = gradient_problem(step, loss, terms, field)
                if problem is None:
                    optimizer.step()
            if problem is not None:
                if cfg.nonfinite == "stop":
                    raise NonFiniteError(problem + " (nonfinite='skip', fit --on-nonfinite skip, drops such steps instead)")
                skipped += 1
                optimizer.zero_grad(set_to_none=True)
            step += 1
            window_rays += cfg.batch_rays

            if step % cfg.log_every == 0 or step == cfg.steps:
                now = time.perf_counter()
                psnr = psnr_from_mse(float(mse.detach()))
                record = {
                    "step": step,
                    "loss": float(loss.detach()),
                    "mse": float(mse.detach()),
                    "psnr": psnr,
                    "rays_per_s": window_rays / max(now - window_t, 1e-9),
                    "samples_per_ray": len(out.samples) / cfg.batch_rays,
                    "seconds": prior_seconds + now - t_begin,
                    "skipped_steps": skipped,
                    **{f"loss/{k}": float(v.detach()) for k, v in losses.items()},
                    **{f"stat/{k}": v for k, v in stats.items()},
                }
                if occupancy is not None:
                    record["occupied_fraction"] = float(occupancy.occupied.float().mean())
                history.append(record)
                if on_log is not None:
                    on_log(step, record)
                bar.set_postfix(loss=f"{record['loss']:.4f}", psnr=f"{psnr:.2f}", rays_s=f"{record['rays_per_s']:.0f}")
                window_rays, window_t = 0, now
            bar.update(1)
            if ckpt_path is not None and _checkpoint_due(cfg, step, time.perf_counter() - last_checkpoint):
                save_training_state(ckpt_path, field, optimizer, step, prior_seconds + time.perf_counter() - t_begin,
                                    occupancy, history, generator, skipped)
                last_checkpoint = time.perf_counter()
            if cfg.max_seconds > 0 and prior_seconds + time.perf_counter() - t_begin >= cfg.max_seconds:
                break
    finally:
        bar.close()
    seconds = time.perf_counter() - t_begin
    if ckpt_path is not None:
        save_training_state(ckpt_path, field, optimizer, step, prior_seconds + seconds, occupancy, history, generator, skipped)
    field.eval()
    return TrainResult(field, start_step, step - start_step, step, seconds, prior_seconds + seconds, history, occupancy,
                       skipped)


def config_dict(cfg: TrainConfig) -> dict[str, Any]:
    return asdict(cfg)
