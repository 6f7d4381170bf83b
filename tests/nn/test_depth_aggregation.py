"""The stereo half of the depth branch against the official fixture ``torch_official_camera/depth_net.npz``:

* ``stereo/``: ``StereoVolumeEncoder(8, 8)`` (stem, ``SimpleUnet``, conv_out) -- eval logits, softmax, mids, the
  input gradient, every parameter gradient, train-mode logits and BatchNorm running statistics;
* ``agg/``: ``DepthAggregation(8, 1)`` at the hard-coded D = 112 (both NA cross-attentions, ``SimpleUnet3D``,
  ``ChannelAttention3D``) -- eval logits and depth softmax, mids, input gradients, parameter gradients (the
  fixture stores all but ``UNet_3D.*``), train-mode logits and running statistics;
* strict state-dict accounting (every ``sd/`` key maps onto exactly one parameter or buffer) and bad input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close, load_fixture, to_channels_first, to_channels_last
from flax import nnx

from voxdet_jax.nn.depth_aggregation import ChannelAttention3D, DepthAggregation, StereoVolumeEncoder
from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.unet import SimpleUnet, SimpleUnet3D
from voxdet_jax.porting.torch_state import (
    check_torch_state_dict,
    export_torch_state_dict,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

# README suggests rtol 1e-4 / atol 1e-4 through the 3-D U-Nets; measured max |err| <= 2.3e-6 (outputs, mids, grads)
T_OUT, A_OUT, A_GRAD = 1e-4, 2e-5, 2e-5


def _depth_net_fixture() -> dict[str, np.ndarray]:
    """conftest's ``load_fixture`` (skip / CI-fail rule) for ``torch_official_camera/`` next to the LiDAR fixtures."""
    return load_fixture("../torch_official_camera/depth_net")


@pytest.fixture(scope="module")
def fx():
    return _depth_net_fixture()


def _loaded(make, fx, prefix):
    """``make()`` built abstractly (no init compute) and filled by the strict load of the fixture's ``sd/``."""
    module = nnx.eval_shape(make)
    sd = state_dict_from_fixture(fx, f"{prefix}/sd/")
    report, _ = check_torch_state_dict(module, sd)
    assert report.ok, report.message()  # every sd/ key consumed once, every parameter / buffer filled
    load_torch_state_dict(module, sd)
    return module


def _agg_volume(a):
    """torch ``(B, D, H, W)`` -> channel-last ``(B, H, W, D)``."""
    return to_channels_last(a)


def test_stereo_volume_encoder_parity(fx):
    m = _loaded(lambda: StereoVolumeEncoder(8, 8, rngs=nnx.Rngs(0)), fx, "stereo")
    x = jnp.asarray(to_channels_last(fx["stereo/in/volume_D8"]))
    w = jnp.asarray(to_channels_last(fx["in/stereo/loss_w"]))
    m.eval()

    def loss(mod, x):  # the fixture's loss weights the softmax (the encoder's output as GeometryDepth_Net uses it)
        logits = mod(x)
        stem = mod.stem(x)
        unet = mod.Unet[0]
        conv2 = unet.conv2(unet.conv1(stem))
        mids = (stem, unet(stem), conv2, unet.conv4(unet.conv3(conv2)))
        return jnp.sum(jax.nn.softmax(logits, axis=-1) * w), (logits, mids)

    with jax.default_matmul_precision("highest"):
        (gm, gx), (logits, (stem, unet, conv2, conv4)) = nnx.jit(nnx.grad(loss, argnums=(0, 1), has_aux=True))(m, x)
    assert_close("logits", to_channels_first(logits), fx["stereo/out_eval/logits"], T_OUT, A_OUT)
    soft = jax.nn.softmax(logits, axis=-1)
    assert_close("softmax", to_channels_first(soft), fx["stereo/out_eval/softmax"], T_OUT, 1e-5)
    for name, got in (("stem", stem), ("Unet.0", unet), ("Unet.0.conv2", conv2), ("Unet.0.conv4", conv4)):
        assert_close(name, to_channels_first(got), fx[f"stereo/mid_eval/{name}:out"], T_OUT, A_OUT)
    assert_close("grad x", to_channels_first(gx), fx["stereo/grad_eval/volume_D8"], T_OUT, A_GRAD)
    grads = grads_to_torch(m, gm)
    want = {k[len("stereo/gsd_eval/") :]: v for k, v in fx.items() if k.startswith("stereo/gsd_eval/")}
    assert set(grads) == set(want)
    for k, v in want.items():
        assert_close(f"gsd {k}", grads[k], v, T_OUT, A_GRAD)

    m.train()
    with jax.default_matmul_precision("highest"):
        logits = nnx.jit(lambda mod, x: mod(x))(m, x)
    assert_close("train logits", to_channels_first(logits), fx["stereo/out_train/logits"], T_OUT, A_OUT)
    after = export_torch_state_dict(m)
    for k in [k for k in fx if k.startswith("stereo/sd_after_train/")]:
        assert_close(k, after[k[len("stereo/sd_after_train/") :]], fx[k], T_OUT, 1e-5)


def test_depth_aggregation_parity(fx):
    m = _loaded(lambda: DepthAggregation(8, 1, rngs=nnx.Rngs(0)), fx, "agg")
    mono = jnp.asarray(_agg_volume(fx["agg/in/depth_mono"]))
    stereo = jnp.asarray(_agg_volume(fx["agg/in/depth_stereo"]))
    w = jnp.asarray(_agg_volume(fx["in/agg/loss_w"]))
    m.eval()

    def loss(mod, mono, stereo):  # the fixture's loss weights the depth softmax (out_eval/depth)
        logits = mod(mono, stereo)
        ms, sm = mod.mono_stereo_attention(mono, stereo), mod.stereo_mono_attention(stereo, mono)
        feat = jnp.transpose(jnp.stack([ms, sm], -1), (0, 3, 1, 2, 4))  # (B, D, H, W, 2)
        unet = mod.UNet_3D(jax.nn.relu(mod.stem(feat)))
        return jnp.sum(jax.nn.softmax(logits, axis=-1) * w), (logits, (ms, sm, unet))

    with jax.default_matmul_precision("highest"):
        grad = nnx.jit(nnx.grad(loss, argnums=(0, 1, 2), has_aux=True))
        (gm, gmono, gstereo), (logits, (ms, sm, unet)) = grad(m, mono, stereo)
    assert_close("logits", to_channels_first(logits), fx["agg/out_eval/depth_logits"], T_OUT, A_OUT)
    depth = jax.nn.softmax(logits, axis=-1)
    assert_close("depth", to_channels_first(depth), fx["agg/out_eval/depth"], T_OUT, 1e-5)
    assert_close("ms", to_channels_first(ms), fx["agg/mid_eval/mono_stereo_attention:out"], T_OUT, 1e-5)
    assert_close("sm", to_channels_first(sm), fx["agg/mid_eval/stereo_mono_attention:out"], T_OUT, 1e-5)
    unet_want = np.moveaxis(fx["agg/mid_eval/UNet_3D:out"], 1, -1)  # (B, E, D, H, W) -> (B, D, H, W, E)
    assert_close("UNet_3D", unet, unet_want, T_OUT, A_OUT)
    assert_close("grad mono", to_channels_first(gmono), fx["agg/grad_eval/depth_mono"], T_OUT, A_GRAD)
    assert_close("grad stereo", to_channels_first(gstereo), fx["agg/grad_eval/depth_stereo"], T_OUT, A_GRAD)
    grads = grads_to_torch(m, gm)
    want = {k[len("agg/gsd_eval/") :]: v for k, v in fx.items() if k.startswith("agg/gsd_eval/")}
    assert set(want) == {k for k in grads if not k.startswith("UNet_3D.")}  # the fixture omits UNet_3D.* (size)
    for k, v in want.items():
        assert_close(f"gsd {k}", grads[k], v, T_OUT, A_GRAD)

    m.train()
    with jax.default_matmul_precision("highest"):
        logits = nnx.jit(lambda mod, a, b: mod(a, b))(m, mono, stereo)
    assert_close("train logits", to_channels_first(logits), fx["agg/out_train/depth_logits"], T_OUT, A_OUT)
    after = export_torch_state_dict(m)
    for k in [k for k in fx if k.startswith("agg/sd_after_train/")]:
        assert_close(k, after[k[len("agg/sd_after_train/") :]], fx[k], T_OUT, 1e-5)


def test_structure_and_param_counts():
    """Released widths: StereoVolumeEncoder(112) ~4.7 M (README), DepthAggregation(32); ranks and key names."""
    enc = nnx.eval_shape(lambda: StereoVolumeEncoder(112, 112, rngs=nnx.Rngs(0)))
    c = 112
    unet2 = (
        9 * (c * 2 * c + 2 * c * 2 * c + 2 * c * 4 * c + 4 * c * 4 * c + 4 * c * 2 * c + 2 * c * c)
        + c * c
        + 2 * c * 2 * c
        + 2 * (2 * c + 2 * c + 4 * c + 4 * c + c + 2 * c)  # GN affine
        + 2 * (2 * c + c)  # BN affine
    )
    assert count_params(enc) == 9 * c * c + 2 * c + unet2 + c * c + c
    agg = nnx.eval_shape(lambda: DepthAggregation(32, 1, rngs=nnx.Rngs(0)))
    keys = set(torch_key_table(agg))
    assert "UNet_3D.conv1.0.0.weight" in keys and "mono_stereo_attention.neighbor_atttention.rpb" in keys
    assert "channel_attention.layer_scale" in keys and "UNet_3D.conv5.1.num_batches_tracked" in keys
    assert nnx.eval_shape(lambda: SimpleUnet3D(4, rngs=nnx.Rngs(0))).conv1[0][0].weight.shape == (3, 3, 3, 4, 8)
    assert nnx.eval_shape(lambda: SimpleUnet(4, rngs=nnx.Rngs(0))).conv5[0].weight.shape == (3, 3, 16, 8)


def test_bad_input():  # abstract modules: the checks run before any compute
    unet = nnx.eval_shape(lambda: SimpleUnet(4, rngs=nnx.Rngs(0)))
    with pytest.raises(ValueError, match="multiple of 4"):
        unet(jnp.zeros((1, 8, 10, 4)))
    with pytest.raises(ValueError, match=r"\(B, H, W, C\) with C = 4"):
        unet(jnp.zeros((1, 8, 8, 3)))
    with pytest.raises(ValueError, match="multiple of 4"):
        nnx.eval_shape(lambda: SimpleUnet3D(4, rngs=nnx.Rngs(0)))(jnp.zeros((1, 8, 8, 6, 4)))
    with pytest.raises(ValueError, match="ndim"):
        SimpleUnet(4, ndim=1, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="StereoVolumeEncoder expects x"):
        nnx.eval_shape(lambda: StereoVolumeEncoder(8, 8, rngs=nnx.Rngs(0)))(jnp.zeros((1, 8, 8, 7)))
    with pytest.raises(ValueError, match="embed_dims"):
        ChannelAttention3D(4, rngs=nnx.Rngs(0))
    agg = nnx.eval_shape(lambda: DepthAggregation(8, 1, rngs=nnx.Rngs(0)))
    with pytest.raises(ValueError, match=r"depth_mono must have shape \(B, H, W, 112\)"):
        agg(jnp.zeros((1, 8, 8, 24)), jnp.zeros((1, 8, 8, 112)))
    with pytest.raises(ValueError, match="same shape"):
        agg(jnp.zeros((1, 8, 8, 112)), jnp.zeros((1, 8, 12, 112)))
