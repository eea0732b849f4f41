"""The API's fast composition (config-group choices memoised, values applied by Hydra's own
override step) gives exactly what ``pipelines.config.compose_config`` gives."""

from __future__ import annotations

import pytest

from pipelines.config import CONF_DIR, ConfigValidationError, compose_config
from service.composition import Composer

pytestmark = pytest.mark.slow  # two Hydra compositions per case

CASES = [
    ["experiment=tiny", "seed=7"],  # train.*.seed interpolates ${seed}
    ["experiment=tiny", "moe.num_experts=3", "moe.top_k=[1,2]", "moe.lambda_aux=0.001"],
    ["scene=glossy", "expert=hash", "train.pretrain.steps=5"],
    ["experiment=quick", "expert.kwargs.view_freqs=2", "++expert.kwargs.mlp_layers=3", "eval.max_images=1"],
    ["experiment=tiny", "+expert.kwargs.extra=1"],  # an added key (the service refuses it later)
    ["experiment=tiny", "tracking.experiment=lab", "name=x", "workdir=/tmp/w", "cache=true"],
]


@pytest.mark.parametrize("overrides", CASES)
def test_fast_composition_equals_hydra_composition(overrides):
    from pipelines.graph import build_plan

    composer = Composer(CONF_DIR)
    fast = composer.compose(overrides, ())
    assert fast == compose_config(overrides)
    assert composer.fast == 1 and composer.slow == 0  # it really took the fast path
    # the API plans the composed config without a second validate() pass: the same plan
    assert build_plan(fast, validated=True).to_dict() == build_plan(fast).to_dict()


def test_errors_come_from_the_full_composition():
    composer = Composer(CONF_DIR)
    with pytest.raises(ConfigValidationError) as fast:
        composer.compose(["experiment=tiny", "moe.nosuch=1"], ())
    with pytest.raises(ConfigValidationError) as full:
        compose_config(["experiment=tiny", "moe.nosuch=1"])
    assert (fast.value.field, fast.value.reason) == (full.value.field, full.value.reason)
    assert composer.slow == 1
