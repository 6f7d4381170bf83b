"""CustomResNet (timm resnet50d): key accounting, parameter counts, drop-path schedule, the ResNet-D pools against
torch, and parity with the official fixture ``torch_official_camera/img_backbone.npz`` (eval outputs, input and
parameter gradients, train-mode outputs with batch statistics, running statistics after that train pass)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close, to_channels_first, to_channels_last, torch_or_skip
from flax import nnx

from voxdet_jax.nn.image_backbone import (
    Bottleneck,
    CustomResNet,
    avg_pool2d_ceil,
    max_pool2d,
    resnet_drop_path_rates,
)
from voxdet_jax.nn.layers import count_params
from voxdet_jax.porting.torch_state import (
    export_torch_state_dict,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

# the camera fixtures sit next to the LiDAR ones; conftest's loader resolves this relative name the same way
CAMERA = "../torch_official_camera/"
FIXTURE_KW = dict(stem_width=8, channels=(4, 8, 16, 32))  # the fixture's reduced timm widths (meta / README)


@functools.cache
def _abstract_fixture_model() -> CustomResNet:
    """The fixture-size model, shapes only (shared read-only by the structural tests: building costs seconds)."""
    return nnx.eval_shape(lambda: CustomResNet(**FIXTURE_KW, rngs=nnx.Rngs(0)))


def _close(name, got, want, scaled_atol=1e-5):
    """rtol 1e-4 and atol ``scaled_atol`` times the array's largest magnitude: through 50 layers the maps reach
    |x| ~ 600, where float32 cancellation leaves ~1e-4 absolute error on small entries (~1e-6 of the scale)."""
    assert_close(name, got, want, 1e-4, scaled_atol * max(float(np.max(np.abs(want))), 1.0))


# train() normalises the last stages over 4x6 and 2x3 positions of one image, which amplifies float32 rounding:
# evaluated in float64 (same parameters and input), the torch float32 fixture is 6.4e-4 and this port in float32
# 1.1e-3 off at l3 (|l3| <= 5.8); the fixture and this port differ by 1.4e-3 (2.4e-4 of the scale) there.
TRAIN_SCALED_ATOL = 5e-4


def test_released_param_count_and_structure():
    """Spec §4.8: img_backbone 23,527,264 trainable parameters (timm resnet50d without fc)."""
    m = nnx.eval_shape(lambda: CustomResNet(rngs=nnx.Rngs(0)))
    assert count_params(m) == 23_527_264
    keys = torch_key_table(m)
    assert "conv1.6.weight" in keys and "norm1.running_var" in keys
    assert "res_layers.0.0.downsample.1.weight" in keys  # stage 0: Identity pool, 64 -> 256 channels
    assert "res_layers.3.2.bn3.weight" in keys and "res_layers.3.3.conv1.weight" not in keys
    assert tuple(keys["res_layers.3.0.downsample.1.weight"].variable.get_value().shape) == (1, 1, 1024, 2048)


def test_drop_path_schedule():
    rates = sum(resnet_drop_path_rates((3, 4, 6, 3), 0.5), [])
    np.testing.assert_allclose(rates, [0.5 * b / 15 for b in range(16)])
    m = _abstract_fixture_model()
    got = [blk.drop_path.rate for stage in m.res_layers for blk in (stage[i] for i in range(stage.num_layers))]
    np.testing.assert_allclose(got, rates)


def test_errors():
    m = _abstract_fixture_model()
    with pytest.raises(ValueError, match=r"input x must be a float image \(B, H, W, 3\)"):
        m(jnp.zeros((1, 3, 64, 96)))
    with pytest.raises(ValueError, match="input x"):
        m(jnp.zeros((1, 64, 96, 3), jnp.int32))
    with pytest.raises(ValueError, match="out_indices"):
        CustomResNet(**FIXTURE_KW, num_stages=2, out_indices=(0, 2), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="same length"):
        CustomResNet(channels=(4, 8), layers=(1, 1, 1), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="downsample"):
        Bottleneck(16, 8, rngs=nnx.Rngs(0))


@pytest.mark.parametrize("shape", [(2, 5, 7, 3), (1, 8, 6, 2), (1, 1, 3, 1)])
def test_pools_match_torch(shape):
    """The stem max-pool and the ResNet-D shortcut pool (ceil_mode, count_include_pad=False) on odd sizes."""
    torch = torch_or_skip()
    x = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    xt = torch.from_numpy(to_channels_first(x)).requires_grad_(True)
    want_max = torch.nn.MaxPool2d(3, 2, 1)(xt)
    want_avg = torch.nn.AvgPool2d(2, 2, ceil_mode=True, count_include_pad=False)(xt)
    assert_close("max", to_channels_first(max_pool2d(jnp.asarray(x))), want_max.detach().numpy(), 1e-6, 1e-6)
    got_avg, vjp = jax.vjp(lambda v: avg_pool2d_ceil(v, 2, 2), jnp.asarray(x))
    assert_close("avg", to_channels_first(got_avg), want_avg.detach().numpy(), 1e-6, 1e-6)
    w = np.random.default_rng(1).normal(size=got_avg.shape).astype(np.float32)
    (want_avg * torch.from_numpy(to_channels_first(w))).sum().backward()
    assert_close("d avg", to_channels_first(vjp(jnp.asarray(w))[0]), xt.grad.numpy(), 1e-6, 1e-6)


def test_parity_official(official):
    fx = official(CAMERA + "img_backbone")
    assert fx["meta"]["n_params"] == 96_856
    m = nnx.eval_shape(lambda: CustomResNet(**FIXTURE_KW, drop_path_rate=0.5, rngs=nnx.Rngs(0)))
    sd = state_dict_from_fixture(fx)
    assert set(torch_key_table(m)) == set(sd)  # every key maps onto exactly one variable, none missing
    load_torch_state_dict(m, sd)  # strict: also checks every shape
    assert count_params(m) == 96_856
    x = jnp.asarray(to_channels_last(fx["in/x"]))
    ws = [jnp.asarray(to_channels_last(fx[f"in/loss_w{i}"])) for i in range(4)]

    m.eval()
    graphdef, params, rest = nnx.split(m, nnx.Param, ...)

    def loss(p, x):
        outs = nnx.merge(graphdef, p, rest)(x)
        return sum(jnp.sum(o * w) for o, w in zip(outs, ws, strict=True)), outs

    with jax.default_matmul_precision("highest"):
        (_, outs), (gp, gx) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(params, x)
        for i, o in enumerate(outs):
            _close(f"l{i}", to_channels_first(o), fx[f"out_eval/l{i}"])
        _close("grad x", to_channels_first(gx), fx["grad_eval/x"])
        gsd = grads_to_torch(m, gp)
        want_keys = {k.removeprefix("gsd_eval/") for k in fx if k.startswith("gsd_eval/")}
        assert set(gsd) == want_keys
        for k in sorted(want_keys):
            _close(k, gsd[k], fx["gsd_eval/" + k])

        m.train()
        m.set_attributes(deterministic=True)  # the fixture's train pass has DropPath disabled
        graphdef, params, stats, rest = nnx.split(m, nnx.Param, nnx.BatchStat, ...)

        def train_forward(p, s, x):  # the (abstract, unused) DropPath RNG state stays outside the jit
            model = nnx.merge(graphdef, p, s, rest)
            return model(x), nnx.state(model, nnx.BatchStat)

        outs, new_stats = jax.jit(train_forward)(params, stats, x)
        nnx.update(m, new_stats)
    for i, o in enumerate(outs):
        _close(f"train l{i}", to_channels_first(o), fx[f"out_train/l{i}"], TRAIN_SCALED_ATOL)
    after = export_torch_state_dict(m)
    pref = "sd_after_train/"
    keys = [k for k in fx if k.startswith(pref)]
    assert len(keys) == 2 * sum(k.endswith(".running_mean") for k in sd)  # every BatchNorm's mean and var
    for k in keys:
        assert_close(k, after[k.removeprefix(pref)], fx[k], 1e-4, 1e-5)
