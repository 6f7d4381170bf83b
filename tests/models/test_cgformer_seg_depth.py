"""CGFormerSegDepth (the camera model's depth pretraining): parameter count and key set of the released model
(abstract), the seg head against torch, the configs, and a gradient of loss(forward(...)) on the mini config.

The loss values against NumPy and torch references are in tests/test_losses.py (``depth_kld_loss`` ...).
"""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
from conftest import REPO_ROOT, in_ci, torch_or_skip
from filled_model import MINI_CAMERA, MINI_PRETRAIN, camera_batch, filled_model
from flax import nnx

from voxdet_jax.configs import DepthPretrainConfig, ExperimentConfig, get_experiment, get_model_config
from voxdet_jax.configs.model import FRONT_END_FIELDS
from voxdet_jax.models import CGFormerSegDepth, build_model
from voxdet_jax.models import cgformer_seg_depth as seg_depth
from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.seg_head import plugin_segmentation_head
from voxdet_jax.porting.convert import abstract_model, official_key_shapes
from voxdet_jax.porting.torch_state import export_torch_state_dict, load_torch_state_dict, torch_key_table

KEYS_FILE = REPO_ROOT.parent / "shared" / "spec" / "official_state_dict_keys.txt"
FRONT_END = ("img_backbone", "img_neck", "depth_net")
# plugin_segmentation_head(128, [128, 64, 32], 20), counted by hand: deconvs 128*128*4 + 128*64*4 + 64*32*4,
# BN affine 2 * (128 + 64 + 32), pred 32 * 20 + 20
SEG_HEAD_PARAMS = 128 * 128 * 4 + 128 * 64 * 4 + 64 * 32 * 4 + 2 * (128 + 64 + 32) + 32 * 20 + 20


def test_released_param_count_and_front_end_keys_are_the_official_camera_ones():
    """The released pretraining = the official camera model's img_backbone + img_neck + depth_net (every key with
    the official torch shape, from official_state_dict_keys.txt) + the seg head: 40,653,794 parameters."""
    if not KEYS_FILE.is_file():
        (pytest.fail if in_ci() else pytest.skip)(f"{KEYS_FILE} not found")
    official = {
        k.removeprefix("model."): v
        for k, v in official_key_shapes(KEYS_FILE, "VoxDet camera").items()
        if k.split(".")[1] in FRONT_END
    }
    model = abstract_model(get_model_config("depth_pretrain"))
    assert count_params(model) == 40_653_794
    n_official = sum(int(np.prod(s)) for s, kind in official.values() if kind == "param")
    assert n_official + SEG_HEAD_PARAMS == 40_653_794
    table = torch_key_table(model)
    got = {
        k: tuple(leaf.to_torch(np.zeros(leaf.variable.get_value().shape, np.float32)).shape)
        for k, leaf in table.items()
    }
    front = {k: s for k, s in got.items() if not k.startswith("plugin_head.")}
    assert front == {k: s for k, (s, _) in official.items()}
    assert sorted(k for k in got if k.startswith("plugin_head.")) == sorted(
        [f"plugin_head.deconv_blocks.{i}.0.weight" for i in range(3)]
        + [f"plugin_head.deconv_blocks.{i}.1.{n}" for i in range(3) for n in
           ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]
        + ["plugin_head.pred.weight", "plugin_head.pred.bias"]
    )  # fmt: skip


def test_seg_head_matches_torch():
    """plugin_segmentation_head against the official module built from torch layers (deconv k2 s2 no bias, BN
    eps 1e-3 momentum 0.01, ReLU; 1x1 pred), train and eval mode, including the running statistics."""
    torch = torch_or_skip()
    tnn = torch.nn
    cin, outs, ncls = 6, (5, 4, 3), 7

    class TorchHead(tnn.Module):  # the official plugin_segmentation_head.forward, with plain torch layers
        def __init__(self):
            super().__init__()
            self.deconv_blocks, c = tnn.ModuleList(), cin
            for o in outs:
                self.deconv_blocks.append(
                    tnn.Sequential(
                        tnn.ConvTranspose2d(c, o, 2, stride=2, bias=False), tnn.BatchNorm2d(o, 1e-3, 0.01), tnn.ReLU()
                    )
                )
                c = o
            self.pred = tnn.Conv2d(c, ncls, 1)

        def forward(self, x):
            for block in self.deconv_blocks:
                x = block(x)
            return self.pred(x)

    torch.manual_seed(0)
    ref = TorchHead().double().float()
    for block in ref.deconv_blocks:  # non-trivial BN affine and statistics
        block[1].weight.data.uniform_(0.5, 1.5)
        block[1].bias.data.normal_()
        block[1].running_mean.normal_()
        block[1].running_var.uniform_(0.5, 1.5)
    head = plugin_segmentation_head(cin, outs, ncls, rngs=nnx.Rngs(0))
    load_torch_state_dict(head, {k: v.detach().numpy().copy() for k, v in ref.state_dict().items()})
    x = np.random.default_rng(0).normal(size=(2, 3, 4, cin)).astype(np.float32)
    for train in (False, True):
        ref.train(train)
        head.train() if train else head.eval()
        want = ref(torch.from_numpy(x).permute(0, 3, 1, 2)).detach().permute(0, 2, 3, 1).numpy()
        got = np.asarray(head(x))
        assert got.shape == (2, 24, 32, ncls)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    sd = export_torch_state_dict(head)
    for k, v in ref.state_dict().items():
        np.testing.assert_allclose(sd[k], v.numpy(), rtol=1e-6, atol=1e-6, err_msg=k)


def test_config_shares_the_camera_front_end():
    cam = get_model_config("tiny_camera_synthetic")
    pre = get_model_config("tiny_depth_pretrain_synthetic")
    assert isinstance(pre, DepthPretrainConfig) and type(pre).kind == "cgformer_seg_depth"
    assert {f: getattr(pre, f) for f in FRONT_END_FIELDS if f != "img_drop_path_rate"} == {
        f: getattr(cam, f) for f in FRONT_END_FIELDS if f != "img_drop_path_rate"
    }
    assert pre.img_drop_path_rate == 0.0 and cam.img_drop_path_rate == 0.5  # spec §7
    assert (pre.channels, pre.num_classes) == (cam.channels, cam.num_classes)
    assert (pre.label_shape, pre.point_cloud_range) == (cam.label_shape, cam.point_cloud_range)  # the data grid
    released = get_experiment("depth_pretrain")
    assert (released.train.steps, released.train.max_lr, released.data.batch_size) == (50_000, 3e-4, 8)
    assert (released.train.weight_decay, released.train.clip_norm, released.train.total_steps) == (0.01, None, 50_010)
    assert released.model.seg_channels == (128, 64, 32) and released.model.depth_target == "official"
    exp = get_experiment("tiny_depth_pretrain_synthetic")
    assert ExperimentConfig.from_dict(json.loads(exp.to_json())) == exp
    for bad, match in (
        (dict(seg_channels=(8, 8)), "seg_channels"),
        (dict(depth_target="exact"), "depth_target"),
        (dict(depth_loss_weight=-1.0), "depth_loss_weight"),
        (dict(depth_agg_channels=4), "depth_agg_channels"),
    ):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(pre, **bad)
    with pytest.raises(ValueError, match="DepthPretrainConfig"):
        CGFormerSegDepth(cam, rngs=nnx.Rngs(0))


@pytest.fixture(scope="module")
def mini_grad():
    """One jit of value_and_grad(loss(forward(...))) on the mini config, in training mode."""
    model = filled_model(MINI_PRETRAIN, seed=1)
    batch = camera_batch(MINI_PRETRAIN)
    gdef, params, rest = nnx.split(model, nnx.Param, ...)

    def objective(params, rest, batch):
        m = nnx.merge(gdef, params, jax.tree.map(lambda x: x, rest))
        outputs = seg_depth.forward(m, batch)
        total, terms = seg_depth.loss(outputs, batch, MINI_PRETRAIN)
        return total, (terms, outputs)

    (total, (terms, outputs)), grads = jax.jit(jax.value_and_grad(objective, has_aux=True))(params, rest, batch)
    return batch, total, terms, outputs, grads


def test_forward_shapes_and_gradient_of_the_loss(mini_grad):
    batch, total, terms, outputs, grads = mini_grad
    h, w = MINI_PRETRAIN.input_size
    assert outputs["depth"].shape == (2, h // 8, w // 8, 112) and outputs["seg_logits"].shape == (2, h, w, 5)
    np.testing.assert_allclose(np.sum(np.asarray(outputs["depth"]), -1), 1.0, rtol=1e-5)
    assert sorted(terms) == ["loss_depth", "loss_voxel_ce"]
    assert np.isfinite(float(total)) and float(total) == pytest.approx(float(sum(terms.values())), rel=1e-6)
    # the same loss on the same outputs outside the jit
    again, _ = seg_depth.loss({k: np.asarray(v) for k, v in outputs.items()}, batch, MINI_PRETRAIN)
    assert float(again) == pytest.approx(float(total), rel=1e-5)
    norms = {m: float(np.sqrt(sum(np.sum(np.square(np.asarray(g))) for g in jax.tree.leaves(grads[m])))) for m in
             ("img_backbone", "img_neck", "depth_net", "plugin_head")}  # fmt: skip
    assert all(np.isfinite(n) and n > 0 for n in norms.values()), norms


def test_build_model_dispatches_and_rejects_bad_batches():
    model = abstract_model(MINI_PRETRAIN)
    assert isinstance(model, CGFormerSegDepth) and isinstance(nnx.eval_shape(lambda: build_model(MINI_PRETRAIN)),
                                                              CGFormerSegDepth)  # fmt: skip
    batch = camera_batch(MINI_PRETRAIN)
    with pytest.raises(ValueError, match="gt_semantics"):
        seg_depth.loss({}, {k: v for k, v in batch.items() if k != "gt_semantics"}, MINI_PRETRAIN)
    with pytest.raises(ValueError, match="stereo_depth"):
        seg_depth.forward(model, {k: v for k, v in batch.items() if k != "stereo_depth"})
    with pytest.raises(ValueError, match="DepthPretrainConfig"):
        seg_depth.loss({}, batch, MINI_CAMERA)
    with pytest.raises(ValueError, match="img must be 64x64"):
        model(np.zeros((2, 32, 64, 3), np.float32), tuple(batch[k] for k in seg_depth.BATCH_KEYS[1:7]),
              batch["stereo_depth"])  # fmt: skip


def test_seg_confusion_counts_the_pixels_the_loss_counts(mini_grad):
    batch, _, _, outputs, _ = mini_grad
    cm = np.asarray(seg_depth.seg_confusion(outputs, batch, 5))
    pred = np.argmax(np.asarray(outputs["seg_logits"]), -1)
    valid = (batch["gt_depths"] > 0) & (batch["gt_semantics"] != 255)
    want = np.zeros((5, 5), np.int64)
    np.add.at(want, (batch["gt_semantics"][valid].astype(int), pred[valid]), 1)
    np.testing.assert_array_equal(cm, want)
