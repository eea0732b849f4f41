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


# unknown keys and wrong types: the fast path skips validate()'s schema merge, so OmegaConf
# must refuse these while setting the value, and the full composition then words the error
BAD = [
    ["experiment=tiny", "moe.nosuch=1"],
    ["experiment=tiny", "moe.num_experts=abc"],
    ["experiment=tiny", "train.pretrain.steps=1.5"],
    ["experiment=tiny", "moe.ensemble=maybe"],
    ["experiment=tiny", "data.resolution=[1,2]"],
    ["experiment=tiny", "+nosuch=1"],
]


@pytest.mark.parametrize("overrides", BAD)
def test_errors_come_from_the_full_composition(overrides):
    composer = Composer(CONF_DIR)
    with pytest.raises(ConfigValidationError) as fast:
        composer.compose(overrides, ())
    with pytest.raises(ConfigValidationError) as full:
        compose_config(overrides)
    assert (fast.value.field, fast.value.reason) == (full.value.field, full.value.reason)
    assert composer.slow == 1
