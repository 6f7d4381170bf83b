"""Model configs: presets, validation with the one allowed-value list per option, replace()."""

from __future__ import annotations

import pytest

from voxdet_jax import choices
from voxdet_jax.configs import PRESETS, VoxDetLiDARConfig, get_model_config, model_config_from_dict
from voxdet_jax.configs.model import model_config_to_dict


def test_get_model_config_and_replace():
    assert set(PRESETS) >= {"voxdet_l_semantickitti", "tiny_synthetic"}
    tiny = get_model_config("tiny_synthetic")
    assert tiny.label_shape == (64, 64, 8) and tiny.feature_shape == (32, 32, 4)
    assert tiny.channels == 16 and tiny.num_groups == 4
    with pytest.raises(ValueError, match="tiny_synthetic"):
        get_model_config("nope")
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


def test_one_list_of_allowed_values_per_option():
    """The error of a bad value lists exactly the tuple in voxdet_jax.choices (one home per option)."""
    for field, allowed in (("sampler", choices.SAMPLERS), ("sve", choices.SVE_MODES),
                           ("conv_impl", choices.CONV_IMPLS), ("dtype", choices.DTYPES)):  # fmt: skip
        with pytest.raises(
            ValueError, match=f"{field} must be one of {allowed!r}".replace("(", r"\(").replace(")", r"\)")
        ):
            VoxDetLiDARConfig(**{field: "nope"})
        for value in allowed:
            if field == "sve" and value in ("shared", "none"):
                continue
            VoxDetLiDARConfig(**{field: value})


def test_model_config_dict_round_trip_and_tag():
    cfg = get_model_config("synthetic_study_c")
    d = model_config_to_dict(cfg)
    assert d["kind"] == "voxdet_l" == VoxDetLiDARConfig.kind
    assert model_config_from_dict(d) == cfg
    del d["kind"]  # files written before the tag: VoxDet-L
    assert model_config_from_dict(d) == cfg
