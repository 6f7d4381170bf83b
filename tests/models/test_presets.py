"""Presets of VoxDet-L: released parameter counts (on abstract models), validation, overrides."""

from __future__ import annotations

import pytest
from flax import nnx

from voxdet_jax.models.presets import ABLATION_ROWS, PRESETS, VoxDetLiDARConfig, build_model, get_preset
from voxdet_jax.nn.layers import count_params


def _abstract_params(cfg):
    return count_params(nnx.eval_shape(lambda: build_model(cfg)))


def test_released_param_counts():
    """Spec §4.8: 22,084,900 trainable parameters with the aux head, 21,862,308 without."""
    cfg = get_preset("voxdet_l_semantickitti")
    assert cfg == VoxDetLiDARConfig()
    assert cfg.feature_shape == (128, 128, 16) and cfg.offset_shape == (64, 64, 8)
    assert _abstract_params(cfg) == 22_084_900
    assert _abstract_params(cfg.replace(aux_head=False)) == 21_862_308


def test_released_ablation_param_deltas():
    """Switching components off removes exactly their released parameter counts (spec §4.8 building blocks)."""
    base = get_preset("voxdet_l_semantickitti").replace(aux_head=False)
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


def test_get_preset_and_replace():
    assert set(PRESETS) >= {"voxdet_l_semantickitti", "tiny_synthetic"}
    tiny = get_preset("tiny_synthetic")
    assert tiny.label_shape == (128, 128, 16) and tiny.feature_shape == (64, 64, 8)
    assert tiny.channels == 32 and tiny.num_groups == 8
    with pytest.raises(ValueError, match="tiny_synthetic"):
        get_preset("nope")
    with pytest.raises(ValueError, match="unknown VoxDetLiDARConfig field"):
        tiny.replace(chanels=3)
    assert tiny.replace(label_shape=[64, 64, 8]).label_shape == (64, 64, 8)
    assert VoxDetLiDARConfig().voxel_size == pytest.approx((0.2, 0.2, 0.2))


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(label_shape=(100, 128, 16)), "multiples of 8"),
        (dict(label_shape=(128, 128)), "3 entries"),
        (dict(channels=30), "num_groups"),
        (dict(head_channels=12), "head_channels"),
        (dict(sampler="nearest"), "sampler"),
        (dict(sve="both"), "sve"),
        (dict(conv_impl="cudnn"), "conv_impl"),
        (dict(dtype="float16"), "dtype"),
        (dict(use_reg_branch=False), "use_reg_branch"),
        (dict(use_reg_branch=False, use_cls_aggregation=False), "regression FPN branch"),
        (dict(drop_path_rate=1.0), "drop_path_rate"),
        (dict(num_inst_layer=-1), "num_inst_layer"),
        (dict(backbone_layers=(2, 0, 2)), "block"),
        (dict(point_cloud_range=(0, 0, 0, -1, 1, 1)), "point_cloud_range"),
    ],
)
def test_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        VoxDetLiDARConfig(**overrides)
