"""Official VoxDet-L state dicts -> NNX and back: the full-size key set, layouts value by value, strict errors.

The synthetic state dict has exactly the keys and shapes of ``spec/official_state_dict_keys.txt`` (LiDAR section,
parsed), random values; nothing runs the model forward (the e2e numbers are in test_parity_cli.py).
"""

import numpy as np
import pytest
from conftest import REPO_ROOT, in_ci
from flax import nnx

from voxdet_jax.nn.layers import count_params
from voxdet_jax.porting import convert
from voxdet_jax.porting.convert import config_from_official, from_torch, official_key_shapes, to_torch

KEYS_FILE = REPO_ROOT.parent / "shared" / "spec" / "official_state_dict_keys.txt"
PRESET = "voxdet_l_semantickitti"


def _keys_or_skip(section="VoxDetLiDAR"):
    if not KEYS_FILE.is_file():
        if in_ci():
            pytest.fail(f"{KEYS_FILE} not found")
        pytest.skip(f"{KEYS_FILE} not found")
    return official_key_shapes(KEYS_FILE, section)


@pytest.fixture(scope="module")
def official_sd():
    """``{key without 'model.': array}`` with the official shapes; floats random, num_batches_tracked int64."""
    rng = np.random.default_rng(0)
    sd = {}
    for key, (shape, _kind) in _keys_or_skip().items():
        assert key.startswith("model.")
        if key.endswith("num_batches_tracked"):
            sd[key[6:]] = np.array(rng.integers(0, 10**6), np.int64)
        else:
            sd[key[6:]] = rng.standard_normal(shape, dtype=np.float32)
    return sd


@pytest.fixture(scope="module")
def converted(official_sd):
    return from_torch(official_sd, PRESET)


def _torch_to_channel_last(w):
    """Independent of TORCH_LAYOUT: Conv3d OIDHW->DHWIO, Conv2d/DeformConv2d OIHW->HWIO, Linear OI->IO."""
    perms = {5: (2, 3, 4, 1, 0), 4: (2, 3, 1, 0), 2: (1, 0)}
    return np.transpose(w, perms[w.ndim]) if w.ndim in perms else w


def test_key_file_is_the_full_lidar_model(official_sd):
    n = sum(v.size for k, v in official_sd.items() if not k.endswith(("running_mean", "running_var", "tracked")))
    assert n == 22_084_900  # spec §4.8: the parsed key set is the whole released model


def test_every_parameter_lands_in_place_and_layout(official_sd, converted):
    assert count_params(converted) == 22_084_900
    flat = {".".join(str(p) for p in path): v.get_value() for path, v in nnx.to_flat_state(nnx.state(converted))}
    flat = {k: v for k, v in flat.items() if ".rngs." not in k}  # DropPath RNG state has no torch key
    assert set(flat) == set(official_sd)  # NNX paths == torch module paths: nothing extra, nothing missing
    for key, w in official_sd.items():
        got = np.asarray(flat[key])
        if key.endswith("num_batches_tracked"):
            assert got.shape == () and int(got) == int(w), key
        else:
            assert got.dtype == np.float32, key
            np.testing.assert_array_equal(got, _torch_to_channel_last(w), err_msg=key)


def test_back_to_torch_bit_identical(official_sd, converted):
    back = to_torch(converted)
    assert sorted(back) == sorted(_keys_or_skip())  # exactly the official key set, with "model."
    for key, w in official_sd.items():
        b = back["model." + key]
        assert b.dtype == w.dtype and b.shape == w.shape, key
        assert b.tobytes() == w.tobytes(), key
    # and from the nnx.State (what an orbax checkpoint holds)
    again = to_torch(nnx.state(converted), PRESET, prefix="")
    assert all(again[k].tobytes() == official_sd[k].tobytes() for k in official_sd)
    with pytest.raises(ValueError, match=r"no value for 111 torch keys: .*running_mean"):
        to_torch(nnx.state(converted, nnx.Param), PRESET)  # params only: the BN statistics are not there


def test_renamed_key_and_changed_shape_are_listed_exactly(official_sd):
    bad = dict(official_sd)
    bad["pts_bbox_head.refine_conv.1.key_norm.weigth"] = bad.pop("pts_bbox_head.refine_conv.1.key_norm.weight")
    bad["voxel_neck.fpn_convs.0.conv.weight"] = np.zeros((128, 128, 3, 3, 1), np.float32)
    bad["lidar_tokenizer.point_mlp.2.num_batches_tracked"] = np.float32(3.0)
    with pytest.raises(ValueError) as info:
        from_torch(bad, PRESET)
    msg = str(info.value)
    assert "missing keys (1): pts_bbox_head.refine_conv.1.key_norm.weight\n" in msg
    assert "unexpected keys (1): pts_bbox_head.refine_conv.1.key_norm.weigth\n" in msg
    assert "shape/dtype mismatches (2): " in msg
    assert (
        "voxel_neck.fpn_convs.0.conv.weight: expected torch shape (128, 128, 3, 3, 3), got (128, 128, 3, 3, 1)" in msg
    )
    assert "lidar_tokenizer.point_mlp.2.num_batches_tracked: expected an integer array, got dtype float32" in msg


def test_wrong_preset_reports_shapes(official_sd):
    report = convert.check_state_dict(official_sd, "tiny_synthetic")
    lateral = [m for m in report.mismatched if m.startswith("voxel_neck.lateral_convs.0.conv.weight:")]
    assert lateral == [
        "voxel_neck.lateral_convs.0.conv.weight: expected torch shape (16, 32, 1, 1, 1), got (128, 256, 1, 1, 1)"
    ]
    assert "... and " in report.message()  # long lists are shortened in the message, complete in the report
    assert not report.ok and report.unexpected  # tiny has fewer blocks: the extra blocks' keys are unexpected
    assert "voxel_backbone.layers.0.1.conv1.conv.weight" in report.unexpected


def test_camera_checkpoint_for_a_lidar_preset_is_named():
    cam = _keys_or_skip("VoxDet camera")
    # zero-stride views: the 52.8M-parameter camera state dict without allocating it
    sd = {k: np.broadcast_to(np.zeros((), np.float32), s) for k, (s, _) in cam.items()}
    with pytest.raises(ValueError) as info:
        from_torch(sd, PRESET)
    msg = str(info.value)
    assert "camera VoxDet checkpoint" in msg and "img_backbone" in msg and "camera (voxdet_c_*) preset" in msg
    assert "missing keys" in msg and "lidar_tokenizer.point_mlp" in msg and "voxel_backbone.layers" in msg
    assert "unexpected keys" in msg and "depth_net" in msg


def test_not_a_voxdet_checkpoint():
    with pytest.raises(ValueError, match="not a VoxDet checkpoint"):
        from_torch({"backbone.conv.weight": np.zeros((1,), np.float32)}, "tiny_synthetic")


def test_config_from_official_meta(official):
    meta = official("voxdet_lidar_e2e")["meta"]
    cfg = config_from_official(meta)
    assert (cfg.channels, cfg.num_groups, cfg.label_shape, cfg.head_width) == (16, 4, (16, 16, 8), 8)
    assert (cfg.backbone_layers, cfg.occ_encoder_layers, cfg.sampler) == ((2, 2, 2), (3, 3, 3), "official")
    assert count_params(convert.abstract_model(cfg)) == meta["n_params"] == 421_076
    with pytest.raises(ValueError, match="'VoxDetLiDAR' \\(LiDAR\\) and 'VoxDet' \\(camera\\)"):
        config_from_official({"type": "CGFormer"})
    with pytest.raises(ValueError, match="grid_size"):
        broken = {
            **meta["model_cfg"],
            "lidar_tokenizer": {**meta["model_cfg"]["lidar_tokenizer"], "grid_size": [8, 8, 8]},
        }
        config_from_official(broken)


def test_paper_fidelity_warns(capsys):
    with pytest.warns(UserWarning, match="model.sampler='paper'"):
        assert convert.warn_if_not_official("paper", "official")
    assert "WARNING" in capsys.readouterr().out
    assert not convert.warn_if_not_official("official", "official")


# ---------------------------------------------------------------------------------------------------------------
# the camera model (official VoxDet): the full-size key set, both ways

CAMERA_PRESET = "voxdet_c_semantickitti"


@pytest.fixture(scope="module")
def camera_sd():
    """The official camera key set (``spec/official_state_dict_keys.txt``, camera section) with random values of
    the official shapes: floats, ``num_batches_tracked`` int64, the ``vox_coords`` buffer int64 (torch's dtype)."""
    rng = np.random.default_rng(1)
    sd = {}
    for key, (shape, _kind) in _keys_or_skip("VoxDet camera").items():
        k = key[len("model.") :]
        if k.endswith("num_batches_tracked"):
            sd[k] = np.array(rng.integers(0, 10**6), np.int64)
        elif k.endswith("vox_coords"):
            sd[k] = rng.integers(0, 2**18, shape, dtype=np.int64)
        else:
            sd[k] = rng.standard_normal(shape, dtype=np.float32)
    return sd


def test_camera_round_trip_is_bit_identical(camera_sd):
    """torch -> NNX -> torch on the whole released camera model: the same key set, dtypes and bytes (the frozen
    LSS constants and the buffers too: a converted checkpoint carries its own values)."""
    model = from_torch(camera_sd, CAMERA_PRESET)
    assert type(model).__name__ == "VoxDetCamera" and count_params(model) == 52_757_158
    frustum = np.asarray(model.img_view_transformer.frustum.get_value())
    np.testing.assert_array_equal(frustum, camera_sd["img_view_transformer.frustum"])  # not recomputed
    back = to_torch(model, prefix="")
    assert set(back) == set(camera_sd)
    for key, w in camera_sd.items():
        b = back[key]
        assert b.dtype == w.dtype and b.shape == w.shape, (key, b.dtype, w.dtype, b.shape, w.shape)
        assert b.tobytes() == w.tobytes(), key


def test_lidar_checkpoint_for_a_camera_preset_is_named(official_sd):
    with pytest.raises(ValueError) as info:
        from_torch(official_sd, CAMERA_PRESET)
    msg = str(info.value)
    assert "VoxDet-L (LiDAR) checkpoint" in msg and "lidar_tokenizer" in msg and "LiDAR (voxdet_l_*) preset" in msg
    assert "missing keys" in msg and "img_backbone" in msg


def test_camera_config_from_official_meta():
    from conftest import fixtures_dir

    path = fixtures_dir().parent / "torch_official_camera" / "voxdet_camera_e2e.npz"
    if not path.is_file():
        if in_ci():
            pytest.fail(f"{path} not found")
        pytest.skip(f"{path} not found")
    with np.load(path) as z:
        meta, stem = str(z["meta_json"]), z["sd/img_backbone.conv1.0.weight"]
    cfg = config_from_official(meta, state_dict={"img_backbone.conv1.0.weight": stem})
    assert type(cfg).__name__ == "VoxDetCameraConfig"
    assert (cfg.channels, cfg.num_groups, cfg.label_shape, cfg.input_size) == (16, 4, (32, 32, 8), (96, 320))
    assert (cfg.img_stem_width, cfg.img_widths, cfg.neck_channels) == (8, (4, 8, 16, 32), 16)
    assert (cfg.occ_encoder_layers, cfg.depth_bins, cfg.voxformer_layers, cfg.voxformer_points) == (
        (2, 2, 2),
        112,
        3,
        8,
    )
    assert count_params(convert.abstract_model(cfg)) == 7_597_590  # the fixture's n_params
    assert config_from_official(meta).img_stem_width == 32  # without the state dict: the released stem
    import json

    broken = json.loads(meta)
    broken["model_cfg"]["VoxFormer_head"]["embed_dims"] = 32
    with pytest.raises(ValueError, match="VoxFormer_head.embed_dims 32 must equal"):
        config_from_official(broken)
