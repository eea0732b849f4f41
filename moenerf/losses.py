"""The photometric loss every field trains on (the paper's L_nerf, Eq. 2)."""

from __future__ import annotations

import torch
from torch import Tensor


def photometric_loss(rgb: Tensor, target: Tensor) -> Tensor:
    """Mean squared colour error over the batch's rays AND their three channels.

    Eq. 2 writes L_nerf = 1/|B| sum_r ||C^(r) - C(r)||_2^2, a sum over the channels; this is
    that divided by 3, the ``MSE(rgb_marched, target)`` of the authors' code (and of DVGO,
    TensoRF and ngp_pl).  The convention fixes what the mixture's lambda means: L_tot =
    L_nerf + lambda * L_rw-aux with this L_nerf, so the paper's lambda = 1e-3 weighs the
    auxiliary loss 3x more, relative to the photometric term, than under the channel sum.
    It also makes -10 log10(loss) the batch's PSNR.  rgb, target: [R, 3].
    """
    return torch.mean((rgb - target) ** 2)
