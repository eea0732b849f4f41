"""Pictures an evaluate stage logs with ``MlflowClient.log_image`` (MLflow's image grid).

- ``view/<name>``: ground truth | prediction | error map for a few fixed test views (the first
  ``VIEWS`` of the split, so every model shows the same views under the same keys and the
  compare page sets the models side by side).  The error map is |prediction - truth| averaged
  over RGB on a FIXED scale (0 to ``ERROR_MAX``, inferno), so a brighter map is a worse model
  whichever runs are compared.
- ``gate/<name>``: a mixture's gate map (``moenerf.moe.visualize``) with a legend that says
  which colour is which expert and at which resolution (its voxel grid).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

VIEWS = 3
ERROR_MAX = 0.25  # |error| at which the error map saturates (a fixed scale: maps compare across runs)
GAP = 2  # white pixels between the three panels
MIN_HEIGHT = 96  # smaller views are logged enlarged by a whole factor (nearest neighbour)


def error_map(pred: np.ndarray, gt: np.ndarray, vmax: float = ERROR_MAX) -> np.ndarray:
    """[H, W, 3] in [0, 1]: the mean absolute RGB error through the inferno colour map."""
    from matplotlib import colormaps

    err = np.abs(pred.astype(np.float64) - gt.astype(np.float64)).mean(axis=-1)
    return colormaps["inferno"](np.clip(err / vmax, 0.0, 1.0))[..., :3]


def triptych(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """uint8 [H, 3W + 2*GAP, 3]: ground truth | prediction | error map."""
    gt, pred = gt[..., :3].astype(np.float64), pred[..., :3].astype(np.float64)
    gap = np.ones((gt.shape[0], GAP, 3))
    row = np.concatenate([gt, gap, pred, gap, error_map(pred, gt)], axis=1)
    return (np.clip(row, 0, 1) * 255).round().astype(np.uint8)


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
    """Log the triptychs (and, for a mixture, the gate maps with a legend) of the first ``views``
    test views whose renders exist; returns the keys logged."""
    import matplotlib.pyplot as plt

    keys = []
    for i in range(min(views, split.num_images)):
        name = Path(split.names[i]).name
        pred_path = render_dir / f"{name}.png"
        if not pred_path.is_file():
            continue
        key = f"view/{name}"
        row = triptych(split.images[i].numpy(), _read_png(pred_path))
        zoom = max(1, MIN_HEIGHT // row.shape[0])  # tiny test scenes: whole pixels, big enough to see
        client.log_image(run_id, row.repeat(zoom, axis=0).repeat(zoom, axis=1), key=key, step=0)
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
