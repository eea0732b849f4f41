"""The mixture of experts (the paper's Sec. 3, Fig. 2), one module per part:

* :mod:`~moenerf.moe.density_filter`  Sec. 3.2, V_D drops empty space before the gate
* :mod:`~moenerf.moe.gate`            Sec. 3.3, G(x) = softmax(MLP(interp(x, V_G))); linear / Switch-NeRF gates
* :mod:`~moenerf.moe.router`          Sec. 3.4, top-k, sparse dispatch, the weighted combine (Eq. 9)
* :mod:`~moenerf.moe.losses`          Sec. 3.5, L_aux / L_rw-aux and the resolution weights (Eq. 10-12)
* :mod:`~moenerf.moe.mixture`         the mixture as a field, and the ensemble baseline
* :mod:`~moenerf.moe.prune`           ||w||_0 after pruning grid entries no routed point reads
* :mod:`~moenerf.moe.visualize`       Fig. 5: the gate's expected assignment and per-expert renders
"""

from moenerf.moe.losses import load_balance_loss, resolution_weights
from moenerf.moe.mixture import MoEConfig, MoEField, build_moe
from moenerf.moe.prune import prune_unread

__all__ = ["MoEConfig", "MoEField", "build_moe", "load_balance_loss", "resolution_weights", "prune_unread"]
