"""Experiment configs: presets, JSON round trips (old config.json files included), --set overrides."""

import json

import pytest

from voxdet_jax.configs import PRESETS, ExperimentConfig, apply_overrides, get_experiment, override_keys


def test_presets_build_and_roundtrip_json():
    for name in PRESETS:
        cfg = get_experiment(name)
        assert cfg.name == name
        d = json.loads(cfg.to_json())
        kind = "voxdet_c" if "camera" in name or name.startswith("voxdet_c_") else "voxdet_l"
        assert d["model"]["kind"] == ("cgformer_seg_depth" if "depth_pretrain" in name else kind)
        assert ExperimentConfig.from_dict(d) == cfg


def test_released_training_setup():
    cfg = get_experiment("voxdet_l_semantickitti")
    assert cfg.train.total_steps == 25010
    assert (cfg.train.b1, cfg.train.b2, cfg.train.weight_decay, cfg.train.clip_norm) == (0.9, 0.999, 0.01, None)
    assert cfg.train.max_lr == 3e-4 and cfg.data.batch_size == 4


def test_released_camera_training_setup():
    sk, k360 = get_experiment("voxdet_c_semantickitti"), get_experiment("voxdet_c_kitti360")
    assert (sk.train.total_steps, sk.train.max_lr, sk.data.batch_size) == (25010, 3e-4, 4)  # 2 GPUs x 2 (spec §7)
    assert (sk.train.loss_weights, sk.train.gt_refine) == ("camera_semantickitti", True)
    assert (k360.train.total_steps, k360.train.max_lr) == (27010, 2e-4)
    assert (k360.train.loss_weights, k360.train.gt_refine) == ("camera_kitti360", False)  # no car filter (§2.8)


def test_camera_overrides_parse_tuples():
    cfg = apply_overrides(
        get_experiment("tiny_camera_synthetic"), ["model.input_size=(128, 320)", "model.dbound=(2, 58, 0.5)"]
    )
    assert cfg.model.input_size == (128, 320) and cfg.model.feature_map_shape == (16, 40)
    assert cfg.model.dbound == (2.0, 58.0, 0.5) and cfg.model.depth_bins == 112


def test_overrides_parse_types():
    cfg = apply_overrides(
        get_experiment("tiny_synthetic"),
        [
            "train.steps=7",
            "train.max_lr=1e-3",
            "train.clip_norm=none",
            "train.gt_refine=false",
            "model.dtype=bfloat16",
            "model.num_inst_layer=1",
        ],
    )
    assert cfg.train.steps == 7 and cfg.train.max_lr == 1e-3 and cfg.train.clip_norm is None
    assert cfg.train.gt_refine is False and cfg.model.dtype == "bfloat16" and cfg.model.num_inst_layer == 1


@pytest.mark.parametrize(
    "override,match",
    [
        ("train.nope=1", "unknown key"),
        ("nosection.steps=1", "keys look like"),
        ("train.steps=abc", "cannot parse"),
        ("train.steps", "key=value"),
        ("train.steps=0", "train.steps must be > 0"),
        ("model.dtype=float16", "dtype"),
        ("model.label_shape=(10,10,10)", "multiples of 8"),
    ],
)
def test_bad_overrides_name_the_key(override, match):
    with pytest.raises(ValueError, match=match):
        apply_overrides(get_experiment("tiny_synthetic"), [override])


def test_unknown_preset_lists_valid_names():
    with pytest.raises(ValueError, match="tiny_synthetic"):
        get_experiment("nope")


def test_old_spelling_of_gt_refine_is_an_alias():
    cfg = apply_overrides(get_experiment("tiny_synthetic"), ["data.gt_refine=false"])
    assert cfg.train.gt_refine is False and not hasattr(cfg.data, "gt_refine")


def test_config_json_of_the_previous_release_loads():
    """``config.json`` as the previous release wrote it: no ``model.kind``, ``gt_refine`` under ``data``."""
    d = json.loads(get_experiment("tiny_synthetic").to_json())
    del d["model"]["kind"]
    d["train"].pop("gt_refine")
    d["data"]["gt_refine"] = False
    cfg = ExperimentConfig.from_dict(d)
    assert cfg.model == get_experiment("tiny_synthetic").model and cfg.train.gt_refine is False


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["model"].update(kind="camera_v9"), "model.kind must be one of"),
        (lambda d: d["model"].update(chanels=3), "unknown model config keys: chanels"),
        (lambda d: d["data"].update(nope=1), "unknown data config keys: nope"),
        (lambda d: d.pop("model"), "missing the key 'model'"),
        (lambda d: d.update(train=[1]), "train config must be a mapping"),
    ],
)
def test_bad_config_json_names_the_key(edit, match):
    d = json.loads(get_experiment("tiny_synthetic").to_json())
    edit(d)
    with pytest.raises(ValueError, match=match):
        ExperimentConfig.from_dict(d)


def test_override_keys_list_every_field():
    keys = override_keys(get_experiment("tiny_synthetic"))
    assert {"channels", "conv_impl", "remat"} <= set(keys["model"]) and "kind" not in keys["model"]
    assert "gt_refine" in keys["train"] and "gt_refine" not in keys["data"]
    for section, names in keys.items():
        for name in names:  # every listed key is accepted by --set with its current value
            value = getattr(getattr(get_experiment("tiny_synthetic"), section), name)
            raw = str(list(value)) if isinstance(value, tuple) else str(value)
            apply_overrides(get_experiment("tiny_synthetic"), [f"{section}.{name}={raw}"])
