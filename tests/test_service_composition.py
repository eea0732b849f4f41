"""The API's fast composition (config-group choices memoised, values applied by Hydra's own
override step, or on the plain path by the base's own OmegaConf nodes) gives exactly what
``pipelines.config.compose_config`` gives."""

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


# the plain path: scalar values set on keys the base has (interpolations followed, values
# converted by the node's type: '32' -> 32, 1 -> 1.0), over several bases
PLAIN = [
    ["experiment=tiny", "seed=7"],  # train.pretrain.seed and train.finetune.seed are ${seed}
    ["experiment=tiny", "seed=7", "train.finetune.seed=1"],  # one interpolation overridden, one followed
    ["experiment=tiny", "train.pretrain.seed=5"],  # the interpolating leaf itself
    ["experiment=tiny", "moe.num_experts=4", "moe.lambda_aux=1"],  # an int for a float field
    ["experiment=tiny", "data.resolution='32'", "name='a b'"],  # quoted: a string for an int field, a spaced name
    ["experiment=tiny", "moe.ensemble=false", "eval.max_images=null", "tracking.experiment=lab"],
    ["experiment=quick", "train.finetune.steps=7", "expert.kwargs.view_freqs=2"],  # ++ forced on a free-form leaf
    ["scene=glossy", "expert=hash", "train.pretrain.steps=5", "seed=2"],
    ["scene=tabletop", "moe.lambda_aux=0.0001"],
    ["experiment=tiny", "workdir='/tmp/w'", "cache=true"],  # what the server adds
]
# not the plain path (another step decides), still the same config
NOT_PLAIN = [
    ["experiment=tiny", "moe.top_k=[1,2]"],  # a list value
    ["experiment=tiny", "moe.top_k=2", "moe.num_experts=2"],  # a scalar where the base holds a list
    ["experiment=tiny", "+expert.kwargs.extra=1"],  # an added key
    ["experiment=tiny", "~eval.max_images"],  # a deleted key
    ["experiment=tiny", "++eval.nosuch=1"],  # a forced new key
]


@pytest.mark.parametrize("overrides", PLAIN + NOT_PLAIN)
def test_plain_path_equals_hydra_composition(overrides):
    composer = Composer(CONF_DIR)
    try:
        expected = compose_config(overrides)
    except ConfigValidationError as exc:
        assert overrides in NOT_PLAIN, f"{overrides}: {exc}"  # every plain case is a valid config
        with pytest.raises(ConfigValidationError) as fast:
            composer.compose(overrides, ())
        assert (fast.value.field, fast.value.reason) == (exc.field, exc.reason)
        return
    assert composer.compose(overrides, ()) == expected
    assert composer.plain == (1 if overrides in PLAIN else 0)
    assert composer.compose(overrides, ()) == expected  # again, from the prepared base
    assert composer.compose(overrides[:1], ()) == compose_config(overrides[:1])  # the base itself, unchanged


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
    ["experiment=tiny", "seed=null"],  # None for a field that takes none
    ["experiment=tiny", "moe.top_k=5"],  # k > M: validate()'s refusal
    ["experiment=tiny", "train.pretrain.seed=abc"],
    ["experiment=tiny", "moe.num_experts=0"],
    ["experiment=tiny", "data.background=grey"],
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
