"""Non-strict loading of a depth-pretraining checkpoint into the camera model (spec §7), on the mini configs:
from a torch state dict (dict, Lightning nesting, file) and from a voxdet-jax work directory."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from filled_model import MINI_CAMERA, MINI_PRETRAIN, filled_model
from flax import nnx

from voxdet_jax.configs import DepthPretrainConfig, ExperimentConfig, TrainConfig
from voxdet_jax.porting.checkpoints import write_state_dict
from voxdet_jax.porting.init_from import init_from, init_train_state
from voxdet_jax.porting.torch_state import export_torch_state_dict
from voxdet_jax.train import checkpoint as ckpt_lib
from voxdet_jax.train.loop import make_tx
from voxdet_jax.train.state import TrainState, create_train_state

FRONT_END = ("img_backbone", "img_neck", "depth_net")


def _flat(*states) -> dict[str, np.ndarray]:
    out = {}
    for s in states:
        out.update({".".join(map(str, p)): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(s)})
    return out


@pytest.fixture(scope="module")
def models():
    camera, pretrain = filled_model(MINI_CAMERA, seed=0), filled_model(MINI_PRETRAIN, seed=1)
    return camera, pretrain


def _check(camera, pretrain, new, report):
    """Loaded = the pretraining's front end (params and BN statistics) with its values, the rest untouched."""
    before = _flat(nnx.state(camera, nnx.Param), nnx.state(camera, nnx.BatchStat))
    source = _flat(nnx.state(pretrain, nnx.Param), nnx.state(pretrain, nnx.BatchStat))
    after = _flat(*new)
    front = {k for k in source if k.split(".")[0] in FRONT_END}
    assert set(after) == set(before)
    assert set(report.loaded) == front and len(report.loaded) == len(front)
    assert set(report.missing) == set(before) - front
    assert {k.split(".")[0] for k in report.missing} == {
        "img_view_transformer",
        "proposal_layer",
        "VoxFormer_head",
        "occ_encoder_backbone",
        "pts_bbox_head",
        "pts_bbox_head_aux",
    } - {"img_view_transformer", "proposal_layer"}  # fmt: skip  (the LSS / proposal layers own no parameters)
    assert report.by_module("loaded") == {m: sum(k.startswith(m + ".") for k in front) for m in FRONT_END}
    assert len(report.unexpected) == 20 and all(k.startswith("plugin_head.") for k in report.unexpected)
    for k in front:
        np.testing.assert_array_equal(after[k], source[k], err_msg=k)
        assert after[k].dtype == before[k].dtype
    for k in report.missing:
        np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    assert any(not np.array_equal(before[k], source[k]) for k in front)  # the load changed something


def test_from_an_official_torch_checkpoint(models, tmp_path, capsys):
    camera, pretrain = models
    target = (nnx.state(camera, nnx.Param), nnx.state(camera, nnx.BatchStat))
    sd = {"model." + k: v for k, v in export_torch_state_dict(pretrain).items()}  # the Lightning checkpoint's keys
    new, report = init_from(target, {"state_dict": sd, "epoch": 3}, config=MINI_CAMERA)
    assert isinstance(new, tuple) and len(new) == 2
    _check(camera, pretrain, new, report)
    assert "loaded: " in capsys.readouterr().out
    path = write_state_dict(export_torch_state_dict(pretrain), tmp_path / "pretrain.npz")  # 'model.' prefixed
    new2, report2 = init_from(list(target), path, config=MINI_CAMERA, verbose=False)
    assert isinstance(new2, list) and report2.loaded == report.loaded and report2.unexpected == report.unexpected
    with pytest.raises(ValueError, match="config="):
        init_from(target, path)
    # a params-only target: the source's batch statistics are then unexpected (reported, not loaded)
    params, report3 = init_from(target[0], sd, config=MINI_CAMERA, verbose=False)
    n_stats = len(nnx.to_flat_state(nnx.state(pretrain, nnx.BatchStat)))
    assert isinstance(params, nnx.State) and len(report3.unexpected) == 20 + n_stats - 9  # 9 in plugin_head


def test_from_a_work_directory(models, tmp_path):
    camera, pretrain = models
    exp = ExperimentConfig(name="mini_pretrain", model=MINI_PRETRAIN, train=TrainConfig(steps=100))
    _, abstract = create_train_state(nnx.eval_shape(lambda: pretrain), make_tx(exp), abstract=True)
    zeros = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), abstract.opt_state)  # tx.init without compiling
    _, params, stats, other = nnx.split(pretrain, nnx.Param, nnx.BatchStat, ...)
    state = TrainState(step=np.int32(7), params=params, opt_state=zeros, batch_stats=stats, other=other)
    ckpt_lib.write_config(tmp_path, exp.to_json())
    ck = ckpt_lib.Checkpointer(tmp_path, keep=1)
    try:
        ck.save(7, state, {}, {"step": 7})
    finally:
        ck.close()
    _, params, stats, other = nnx.split(camera, nnx.Param, nnx.BatchStat, ...)
    fresh = TrainState(step=np.int32(0), params=params, opt_state=(), batch_stats=stats, other=other)
    loaded, report = init_train_state(fresh, tmp_path, config=MINI_CAMERA, verbose=False)
    _check(camera, pretrain, (loaded.params, loaded.batch_stats), report)
    assert loaded.other is other and int(loaded.step) == 0


def test_shape_mismatch_and_bad_sources_are_errors(models, tmp_path):
    camera, _ = models
    target = nnx.state(camera, nnx.Param)
    other = filled_model(DepthPretrainConfig.from_camera(MINI_CAMERA, neck_channels=16, seg_channels=(8, 8, 8)))
    with pytest.raises(ValueError, match=r"in depth_net \(\d+\), img_neck \(\d+\): depth_net\.depth_net"):
        init_from(target, export_torch_state_dict(other), config=MINI_CAMERA, verbose=False)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        init_from(target, tmp_path / "missing.ckpt", config=MINI_CAMERA)
    with pytest.raises(FileNotFoundError, match="config.json"):
        init_from(target, tmp_path)
    with pytest.raises(ValueError, match="nnx.State"):
        init_from({"a": np.zeros(2)}, tmp_path)
