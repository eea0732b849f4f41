"""Pictures an evaluate stage logs with ``MlflowClient.log_image`` (MLflow's image grid).

- ``view/<name>``: ground truth | prediction over error map | its colour scale, a 2x2 tile, for a
  few fixed test views (the first ``VIEWS`` of the split, so every model shows the same views
  under the same keys and the image grid sets the models side by side).  The error map is
  |prediction - truth| averaged over RGB on a FIXED scale (0 to ``ERROR_MAX``, inferno), so a
  brighter map is a worse model whichever runs are compared; the fourth panel says so.  Square,
  because MLflow's image cards show a square thumbnail (``log_image`` writes one of at most 256 px
  a side): a 1x3 row would get a third of it.
- ``gate/<name>``: a mixture's gate map (``moenerf.moe.visualize``) with a legend that says
  which colour is which expert and at which resolution (its voxel grid).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

VIEWS = 3
ERROR_MAX = 0.25  # |error| at which the error map saturates (a fixed scale: maps compare across runs)
GAP = 2  # white pixels between the panels
MIN_PANEL = 128  # smaller views are logged enlarged by a whole factor (nearest neighbour) to at least this height


def error_map(pred: np.ndarray, gt: np.ndarray, vmax: float = ERROR_MAX) -> np.ndarray:
    """[H, W, 3] in [0, 1]: the mean absolute RGB error through the inferno colour map."""
    from matplotlib import colormaps

    err = np.abs(pred.astype(np.float64) - gt.astype(np.float64)).mean(axis=-1)
    return colormaps["inferno"](np.clip(err / vmax, 0.0, 1.0))[..., :3]


def scale_bar(width: int) -> np.ndarray:
    """[1, width, 3] in [0, 1]: the error map's colours from 0 (left) to ``ERROR_MAX`` (right)."""
    from matplotlib import colormaps

    return colormaps["inferno"](np.linspace(0.0, 1.0, width))[None, :, :3]


def scale_panel(height: int, width: int, vmax: float = ERROR_MAX) -> np.ndarray:
    """[height, width, 3] in [0, 1]: what the tile's panels are and the error map's scale (a bar
    from 0 to ``vmax``, the same colours as :func:`error_map`)."""
    from PIL import Image, ImageDraw, ImageFont

    size = max(8, height // 11)
    font = ImageFont.load_default(size=size)
    im = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(im)
    margin = max(2, width // 16)
    lines = ["top: truth | prediction", "left: |error|,", "mean over RGB"]
    y = margin
    for line in lines:
        draw.text((margin, y), line, fill="black", font=font)
        y += int(size * 1.3)
    y += size // 2
    bar_h = max(4, height // 8)
    out = np.asarray(im, dtype=np.float64) / 255.0
    bar_w = width - 2 * margin
    out[y : y + bar_h, margin : margin + bar_w] = scale_bar(bar_w)
    im = Image.fromarray((out * 255).round().astype(np.uint8))
    draw = ImageDraw.Draw(im)
    y += bar_h + 2
    draw.text((margin, y), "0", fill="black", font=font)
    right = f"{vmax:g}+"
    draw.text((margin + bar_w - draw.textlength(right, font=font), y), right, fill="black", font=font)
    return np.asarray(im, dtype=np.float64) / 255.0


def tile(gt: np.ndarray, pred: np.ndarray, zoom: int = 1) -> np.ndarray:
    """uint8 [2*zoom*H + GAP, 2*zoom*W + GAP, 3]: ground truth | prediction over error map | scale,
    each view enlarged ``zoom`` times (whole pixels)."""
    gt, pred = gt[..., :3].astype(np.float64), pred[..., :3].astype(np.float64)
    err = error_map(pred, gt)
    gt, pred, err = (a.repeat(zoom, axis=0).repeat(zoom, axis=1) for a in (gt, pred, err))
    h, w = gt.shape[:2]
    col = np.ones((h, GAP, 3))
    top = np.concatenate([gt, col, pred], axis=1)
    bottom = np.concatenate([err, col, scale_panel(h, w)], axis=1)
    out = np.concatenate([top, np.ones((GAP, top.shape[1], 3)), bottom], axis=0)
    return (np.clip(out, 0, 1) * 255).round().astype(np.uint8)


def gate_legend(picture: np.ndarray, labels: list[str], colours: list[tuple[float, float, float]], title: str):
    """A matplotlib figure of the gate picture with one legend entry per expert."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=100)
    ax.imshow(np.clip(picture, 0, 1), interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    ax.legend(handles=[Patch(color=c, label=lab) for c, lab in zip(colours, labels)], loc="center left",
              bbox_to_anchor=(1.02, 0.5), fontsize=8, frameon=False)
    fig.tight_layout()
    return fig


def _expert_labels(field: Any) -> list[str]:
    out = []
    for i, expert in enumerate(field.experts):
        grid = expert.resolution().get("voxel_grid")
        out.append(f"expert {i}: {'x'.join(map(str, grid))} voxels" if grid else f"expert {i}")
    return out


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0


def log_evaluation_images(client: Any, run_id: str, split: Any, render_dir: Path, field: Any,
                          views: int = VIEWS) -> list[str]:
    """Log the tiles (and, for a mixture, the gate maps with a legend) of the first ``views``
    test views whose renders exist; returns the keys logged."""
    import matplotlib.pyplot as plt

    keys = []
    for i in range(min(views, split.num_images)):
        name = Path(split.names[i]).name
        pred_path = render_dir / f"{name}.png"
        if not pred_path.is_file():
            continue
        key = f"view/{name}"
        gt = split.images[i].numpy()
        zoom = max(1, -(-MIN_PANEL // gt.shape[0]))  # small views: whole pixels, big enough to see
        client.log_image(run_id, tile(gt, _read_png(pred_path), zoom), key=key, step=0)
        keys.append(key)
        experts = getattr(field, "experts", None)
        if experts is None or getattr(field, "gate", None) is None:  # not a mixture, or the ensemble (G_i = 1/M: no map)
            continue
        m = len(experts)
        gate_path = render_dir / f"{name}_{'gate_assignment' if m == 3 else 'gate_argmax'}.png"
        if not gate_path.is_file():
            continue
        if m == 3:  # moenerf.moe.visualize: the three assignments as R, G, B
            colours, what = [(1, 0, 0), (0, 1, 0), (0, 0, 1)], "expected assignment (R, G, B = experts 0, 1, 2)"
        else:
            from moenerf.moe.visualize import PALETTE

            colours = [tuple(PALETTE[j % len(PALETTE)].tolist()) for j in range(m)]
            what = "most-assigned expert, scaled by opacity"
        fig = gate_legend(_read_png(gate_path), _expert_labels(field), colours, f"gate, {name}: {what}")
        legend_path = render_dir / f"{name}_gate_legend.png"
        try:
            fig.savefig(legend_path, bbox_inches="tight")  # tight: the legend sits outside the axes
        finally:
            plt.close(fig)
        client.log_artifact(run_id, str(legend_path), "gate")
        client.log_image(run_id, (_read_png(legend_path) * 255).round().astype(np.uint8), key=f"gate/{name}", step=0)
        keys.append(f"gate/{name}")
    return keys
