"""Camera VoxDet: parameter counts and the official key set at full size (abstract, nothing allocated), bad inputs.

The numbers against the official torch model (voxdet_camera_e2e.npz) are in tests/porting/test_parity_cli.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO_ROOT, in_ci
from flax import nnx

from voxdet_jax.configs import get_model_config
from voxdet_jax.models import VoxDetCamera, build_model
from voxdet_jax.nn.layers import count_params
from voxdet_jax.porting.convert import abstract_model, official_key_shapes
from voxdet_jax.porting.torch_state import torch_key_table

KEYS_FILE = REPO_ROOT.parent / "shared" / "spec" / "official_state_dict_keys.txt"


def _camera_keys():
    if not KEYS_FILE.is_file():
        if in_ci():
            pytest.fail(f"{KEYS_FILE} not found")
        pytest.skip(f"{KEYS_FILE} not found")
    return official_key_shapes(KEYS_FILE, "VoxDet camera")


def _torch_shapes(model) -> dict[str, tuple[tuple[int, ...], bool]]:
    """``{torch key: (torch shape, is a trainable parameter)}`` of an abstract model, without allocating."""
    out = {}
    for key, leaf in torch_key_table(model, "model.").items():
        v = leaf.variable
        sds = v.get_value()
        torch_shape = leaf.to_torch(np.broadcast_to(np.zeros((), np.float32), sds.shape)).shape
        out[key] = (tuple(torch_shape), isinstance(v, nnx.Param))
    return out


@pytest.mark.parametrize(
    "preset, expected",
    [("voxdet_c_semantickitti", 52_757_158), ("voxdet_c_kitti360", 52_757_030), ("tiny_camera_synthetic", 6_500_907)],
)
def test_param_counts(preset, expected):
    """Spec §4.8 (released 52,757,158; KITTI-360 64 fewer in each head); tiny = the e2e fixture's n_params."""
    assert count_params(abstract_model(get_model_config(preset))) == expected


def test_full_size_key_set_is_the_official_one():
    """Every official key (parameters, BN statistics, the frozen LSS constants, the buffers) is one model variable
    with the official torch shape, and trainable exactly when the official one is a parameter."""
    official = _camera_keys()
    got = _torch_shapes(abstract_model(get_model_config("voxdet_c_semantickitti")))
    assert sorted(set(official) - set(got)) == [] and sorted(set(got) - set(official)) == []
    wrong = {k: (got[k][0], s) for k, (s, _) in official.items() if got[k][0] != s}
    assert wrong == {}
    kinds = {k: kind for k, (_, kind) in official.items()}
    assert all(got[k][1] == (kinds[k] == "param") for k in official), [
        k for k in official if got[k][1] != (kinds[k] == "param")
    ]
    n = sum(int(np.prod(s)) for s, kind in official.values() if kind == "param")
    assert n == 52_757_158  # the key file's own count agrees with the model's


def test_kitti360_shapes_differ_only_where_the_spec_says():
    sk = _torch_shapes(abstract_model(get_model_config("voxdet_c_semantickitti")))
    k360 = _torch_shapes(abstract_model(get_model_config("voxdet_c_kitti360")))
    assert set(sk) == set(k360)
    diff = {k: (sk[k][0], k360[k][0]) for k in sk if sk[k][0] != k360[k][0]}
    assert diff == {
        "model.pts_bbox_head.cls_convs.0.3.weight": ((20, 64, 1, 1, 1), (19, 64, 1, 1, 1)),
        "model.pts_bbox_head_aux.occ_convs.0.3.weight": ((20, 64, 1, 1, 1), (19, 64, 1, 1, 1)),
        "model.img_view_transformer.frustum": ((112, 48, 160, 3), (112, 48, 176, 3)),
        "model.proposal_layer.image_grid": ((1, 2, 384, 1280), (1, 2, 384, 1408)),
        "model.VoxFormer_head.image_grid": ((1, 2, 384, 1280), (1, 2, 384, 1408)),
    }


def test_build_model_dispatches_on_the_camera_kind():
    cfg = get_model_config("tiny_camera_synthetic")
    model = abstract_model(cfg)  # nnx.eval_shape(lambda: build_model(cfg)), cached
    assert isinstance(model, VoxDetCamera) and model.config == cfg
    assert build_model.__module__ == "voxdet_jax.models" and "voxdet_c" in __import__("voxdet_jax.models").models.MODELS
    with pytest.raises(ValueError, match="VoxDetCameraConfig"):
        VoxDetCamera(get_model_config("tiny_synthetic"), rngs=nnx.Rngs(0))


def _good_inputs(cfg, b=2):
    h, w = cfg.input_size
    eye3 = np.broadcast_to(np.eye(3, dtype=np.float32), (b, 1, 3, 3))
    cams = (eye3, np.zeros((b, 1, 3), np.float32), np.broadcast_to(np.eye(4, dtype=np.float32), (b, 1, 4, 4)),
            eye3, np.zeros((b, 1, 3), np.float32), np.broadcast_to(np.eye(4, dtype=np.float32), (b, 4, 4)))  # fmt: skip
    return np.zeros((b, 1, h, w, 3), np.float32), cams, np.zeros((b, h, w), np.float32)


def test_bad_inputs_name_the_argument():
    """Checked before anything runs (on the abstract model): the image size of the preset, the camera parameter
    shapes, the depth map's resolution."""
    cfg = get_model_config("tiny_camera_synthetic")
    model = abstract_model(cfg)
    img, cams, depth = _good_inputs(cfg)
    got_img, got_cams, got_depth = model.check_inputs(img[:, 0], cams, depth[:, None])  # (B, H, W, 3), (B, 1, H, W)
    assert got_img.shape == (2, 1, 96, 320, 3) and got_depth.shape == (2, 96, 320) and len(got_cams) == 6
    with pytest.raises(ValueError, match=r"img must be 96x320 \(the preset's input_size"):
        model.check_inputs(np.zeros((2, 1, 384, 1280, 3), np.float32), cams, depth)
    with pytest.raises(ValueError, match=r"img must be a float image \(B, 1, H, W, 3\)"):
        model.check_inputs(np.zeros((2, 1, 3, 96, 320), np.float32), cams, depth)  # torch layout
    bad = list(cams)
    bad[2] = np.broadcast_to(np.eye(3, dtype=np.float32), (2, 1, 3, 3))
    with pytest.raises(ValueError, match=r"cam_params intrins must be float \(2, 1, 4, 4\) \(the 4x4 P2"):
        model.check_inputs(img, bad, depth)
    with pytest.raises(ValueError, match="cam_params must be the 6 arrays"):
        model.check_inputs(img, cams[:5], depth)
    with pytest.raises(ValueError, match=r"cam_params: missing \['bda'\]"):
        model.check_inputs(img, dict(zip(("rots", "trans", "intrins", "post_rots", "post_trans"), cams)), depth)
    with pytest.raises(ValueError, match=r"stereo_depth must be a float depth map \(B, H, W\) = \(2, 96, 320\)"):
        model.check_inputs(img, cams, np.zeros((2, 48, 160), np.float32))
