"""Model configs: presets, validation with the one allowed-value list per option, replace()."""

from __future__ import annotations

import pytest

from voxdet_jax import choices
from voxdet_jax.configs import (
    PRESETS,
    OccupancyConfig,
    VoxDetCameraConfig,
    VoxDetLiDARConfig,
    get_model_config,
    model_config_from_dict,
)
from voxdet_jax.configs.model import MODEL_CONFIGS, model_config_to_dict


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


def test_camera_config_released_values_and_derived_shapes():
    cfg = get_model_config("voxdet_c_semantickitti")
    assert type(cfg) is VoxDetCameraConfig and MODEL_CONFIGS["voxdet_c"] is VoxDetCameraConfig
    assert cfg.occ_encoder_layers == (2, 2, 2) and cfg.label_shape == (256, 256, 32) and cfg.channels == 128
    assert cfg.input_size == (384, 1280) and cfg.feature_map_shape == (48, 160) and cfg.depth_bins == 112
    assert cfg.img_neck_in_channels == (256, 512, 1024, 2048) and cfg.feature_shape == (128, 128, 16)
    grid = cfg.grid_config  # the official grid_config: 2 x the 0.2 m label voxel
    assert grid["xbound"] == pytest.approx((0.0, 51.2, 0.4)) and grid["zbound"] == pytest.approx((-2.0, 4.4, 0.4))
    assert grid["dbound"] == (2.0, 58.0, 0.5)
    k360 = get_model_config("voxdet_c_kitti360")
    assert (k360.num_classes, k360.input_size, k360.feature_map_shape) == (19, (384, 1408), (48, 176))
    tiny = get_model_config("tiny_camera_synthetic")
    assert (tiny.feature_map_shape, tiny.feature_shape, tiny.img_neck_in_channels) == (
        (12, 40),
        (16, 16, 4),
        (16, 32, 64, 128),
    )


def test_shared_fields_have_one_home():
    """The 3-D-half fields are declared once, on OccupancyConfig; each model adds only its front end."""
    import dataclasses

    shared = {f.name for f in dataclasses.fields(OccupancyConfig)}
    for klass in (VoxDetLiDARConfig, VoxDetCameraConfig):
        assert issubclass(klass, OccupancyConfig) and shared <= {f.name for f in dataclasses.fields(klass)}
    own = {k: set(vars(k).get("__annotations__", {})) - {"kind"} for k in (VoxDetLiDARConfig, VoxDetCameraConfig)}
    assert own[VoxDetLiDARConfig] == {"point_in_channels", "backbone_layers"}
    assert own[VoxDetCameraConfig] & shared == {"occ_encoder_layers"}  # only its default differs ((2, 2, 2))
    assert VoxDetLiDARConfig().occ_encoder_layers == (3, 3, 3)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(input_size=(380, 1280)), "input_size"),
        (dict(input_size=(384,)), "2 entries"),
        (dict(dbound=(58, 2, 0.5)), "dbound"),
        (dict(channels=20, num_groups=4, head_channels=8), "voxformer_heads"),
        (dict(img_widths=(4, 8, 16)), "4 entries"),
        (dict(img_drop_path_rate=1.0), "img_drop_path_rate"),
        (dict(label_shape=(100, 128, 16)), "multiples of 8"),  # the shared checks apply too
        (dict(sve="both"), "sve"),
    ],
)
def test_camera_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        VoxDetCameraConfig(**overrides)


def test_camera_config_dict_round_trip_and_replace():
    cfg = get_model_config("voxdet_c_kitti360")
    d = model_config_to_dict(cfg)
    assert d["kind"] == "voxdet_c"
    assert model_config_from_dict(d) == cfg
    assert model_config_from_dict({**d, "input_size": [384, 1280]}).input_size == (384, 1280)  # JSON lists
    with pytest.raises(ValueError, match="unknown VoxDetCameraConfig field"):
        cfg.replace(point_in_channels=6)
    with pytest.raises(ValueError, match="model.kind must be one of"):
        model_config_from_dict({**d, "kind": "voxdet_x"})
