"""Models built from the presets: released parameter counts (on abstract models)."""

from __future__ import annotations

import pytest
from flax import nnx

from voxdet_jax.configs import ABLATION_ROWS, VoxDetLiDARConfig, get_model_config
from voxdet_jax.models import build_model
from voxdet_jax.nn.layers import count_params


def _abstract_params(cfg):
    return count_params(nnx.eval_shape(lambda: build_model(cfg)))


def test_released_param_counts():
    """Spec §4.8: 22,084,900 trainable parameters with the aux head, 21,862,308 without."""
    cfg = get_model_config("voxdet_l_semantickitti")
    assert cfg == VoxDetLiDARConfig()
    assert cfg.feature_shape == (128, 128, 16) and cfg.offset_shape == (64, 64, 8)
    assert _abstract_params(cfg) == 22_084_900
    assert _abstract_params(cfg.replace(aux_head=False)) == 21_862_308


def test_released_ablation_param_deltas():
    """Switching components off removes exactly their released parameter counts (spec §4.8 building blocks)."""
    base = get_model_config("voxdet_l_semantickitti").replace(aux_head=False)
    full = 21_862_308
    vaa = 4 * (4 * 16_384 + 4 * 256)
    assert _abstract_params(base.replace(use_cls_aggregation=False)) == full - vaa
    assert _abstract_params(base.replace(num_inst_layer=2)) == full - vaa // 2
    tpv = 571_958
    assert _abstract_params(base.replace(sve="cls")) == full - 2 * tpv
    assert _abstract_params(base.replace(sve="reg")) == full - 2 * tpv
    branch = 2 * (33_024 + 442_624)  # one branch's lateral + fpn convs
    assert _abstract_params(base.replace(sve="shared")) == full - branch - 2 * tpv
    assert _abstract_params(base.replace(sve="none")) == full - branch - 4 * tpv
    bbox = 221_696
    row_a = base.replace(**ABLATION_ROWS["a"])
    assert _abstract_params(row_a) == full - branch - 4 * tpv - vaa - bbox


def test_build_model_rejects_what_is_not_a_model_config():
    with pytest.raises(ValueError, match="registered model config"):
        build_model({"channels": 8})
