"""Experiment presets and --set overrides."""

import json

import pytest

from voxdet_jax.train.config import ExperimentConfig, apply_overrides, get_experiment


def test_presets_build_and_roundtrip_json():
    for name in ("tiny_synthetic", "voxdet_l_semantickitti"):
        cfg = get_experiment(name)
        back = ExperimentConfig.from_dict(json.loads(cfg.to_json()))
        assert back == cfg


def test_released_training_setup():
    cfg = get_experiment("voxdet_l_semantickitti")
    assert cfg.train.total_steps == 25010
    assert (cfg.train.b1, cfg.train.b2, cfg.train.weight_decay, cfg.train.clip_norm) == (0.9, 0.999, 0.01, None)
    assert cfg.train.max_lr == 3e-4 and cfg.data.batch_size == 4


def test_overrides_parse_types():
    cfg = apply_overrides(
        get_experiment("tiny_synthetic"),
        [
            "train.steps=7",
            "train.max_lr=1e-3",
            "train.clip_norm=none",
            "data.gt_refine=false",
            "model.dtype=bfloat16",
            "model.num_inst_layer=1",
        ],
    )
    assert cfg.train.steps == 7 and cfg.train.max_lr == 1e-3 and cfg.train.clip_norm is None
    assert cfg.data.gt_refine is False and cfg.model.dtype == "bfloat16" and cfg.model.num_inst_layer == 1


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
