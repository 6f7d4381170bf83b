"""DepthNet (camera-aware mono depth net of GeometryDepth_Net): parameter count and torch-key accounting, parity
with the official module (``depth_net.npz`` sub-case ``mono/``: eval output, hooked intermediates, input and
parameter gradients of ``sum(y * loss_w)``; train-mode output and BatchNorm running statistics), the ASPP dropout
and bad inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close, to_channels_first, to_channels_last
from flax import nnx

from voxdet_jax.nn.depth_net import ASPP, DepthNet
from voxdet_jax.nn.layers import count_params
from voxdet_jax.porting.torch_state import (
    check_torch_state_dict,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

CAMERA = "../torch_official_camera/"  # next to the LiDAR fixtures; conftest's loader (skip / CI-fail rule)


@pytest.fixture(scope="module")
def fx():
    from conftest import load_fixture

    return load_fixture(CAMERA + "depth_net")


def _module(fx):
    """``DepthNet(32, 32, 16, 24, cam_channels=33)`` (meta) with the fixture's state dict."""
    assert fx["meta"]["mono"]["module"] == "DepthNet(32, 32, 16, 24, cam_channels=33)"
    m = DepthNet(32, 32, 16, 24, 33, rngs=nnx.Rngs(0))
    load_torch_state_dict(m, state_dict_from_fixture(fx, "mono/sd/"))
    return m


def _inputs(fx):
    return jnp.asarray(to_channels_last(fx["mono/in/x"])), jnp.asarray(fx["mono/in/mlp_input"])


def _mids(m, x, mlp_input):
    """The forward step by step, keyed like the fixture's ``mono/mid_eval/*``."""
    out = {"bn:out": m.bn(mlp_input.reshape(x.shape[0], -1))}
    r = out["reduce_conv:out"] = m.reduce_conv(x)
    out["context_conv:out"] = m.context_conv(m.context_se(r, m.context_mlp(out["bn:out"])[:, None, None]))
    d = m.depth_se(r, m.depth_mlp(out["bn:out"])[:, None, None])
    dc = m.depth_conv
    d = out["depth_conv.0:out"] = dc[0](d)
    d = out["depth_conv.2:out"] = dc[2](dc[1](d))
    out["depth_conv.3.global_avg_pool:out"] = dc[3].global_avg_pool(d)
    d = out["depth_conv.3:out"] = dc[3](d)
    out["depth_conv.4.conv_offset:out"] = dc[4].conv_offset(d)
    out["depth_conv.4:out"] = dc[4](d)
    return out


def test_param_count_and_keys(fx):
    """Spec §4.8: DepthNet(512, 512, 128, 112) has 6,122,324 parameters; every ``mono/sd/`` key maps onto exactly one
    NNX variable and back (no missing, no unexpected, shapes as torch's)."""
    big = nnx.eval_shape(lambda: DepthNet(512, 512, 128, 112, 33, rngs=nnx.Rngs(0)))
    assert count_params(big) == 6_122_324
    assert big.depth_conv[4].weight.shape == (3, 3, 28, 112)  # groups=4: torch (112, 28, 3, 3)
    sd = state_dict_from_fixture(fx, "mono/sd/")
    m = nnx.eval_shape(lambda: DepthNet(32, 32, 16, 24, 33, rngs=nnx.Rngs(0)))
    assert set(torch_key_table(m)) == set(sd)
    report, updates = check_torch_state_dict(m, sd)
    assert report.ok, report.message()
    assert len(updates) == len(sd) == 109
    # every parameter is a key (and the buffers are the BN running stats / counters)
    n_param_leaves = len(jax.tree.leaves(nnx.state(m, nnx.Param)))
    assert n_param_leaves == sum(1 for k in sd if not k.endswith(("running_mean", "running_var", "tracked")))


def test_parity_eval(fx):
    """out_eval/y, the hooked mids, grad_eval/x and every gsd_eval/* gradient of sum(y * loss_w)."""
    m = _module(fx)
    m.eval()
    x, mlp_input = _inputs(fx)
    w = jnp.asarray(to_channels_last(fx["in/mono/loss_w"]))

    def run(mod, x, mlp_input):
        def loss(mod, x):
            y = mod(x, mlp_input)
            return jnp.sum(y * w), y

        (g_mod, g_x), y = nnx.grad(loss, argnums=(0, 1), has_aux=True)(mod, x)
        return y, g_mod, g_x, _mids(mod, x, mlp_input)

    with jax.default_matmul_precision("highest"):
        y, g_mod, g_x, mids = nnx.jit(run)(m, x, mlp_input)
    assert_close("out_eval/y", to_channels_first(y), fx["mono/out_eval/y"], 1e-4, 1e-5)
    for name, v in mids.items():
        want = fx[f"mono/mid_eval/{name}"]
        assert_close(name, v if v.ndim == 2 else to_channels_first(v), want, 1e-4, 1e-5)
    assert_close("grad_eval/x", to_channels_first(g_x), fx["mono/grad_eval/x"], 1e-4, 1e-5)
    gsd = grads_to_torch(m, g_mod)
    want = {k[len("mono/gsd_eval/") :]: v for k, v in fx.items() if k.startswith("mono/gsd_eval/")}
    assert set(gsd) == set(want)
    for k, v in want.items():  # sums over B*H*W positions: tolerance relative to each gradient's scale
        assert_close(f"gsd/{k}", gsd[k], v, 1e-4, 1e-5 * max(1.0, float(np.max(np.abs(v)))))


def test_train_mode_and_running_stats(fx):
    """train(): BN1d normalises the camera vector over the batch and every BN2d over (B, H, W); the fixture ran with
    its 5 dropouts at p = 0, so the ASPP dropout is made deterministic here. Running stats after one step."""
    m = _module(fx)
    m.train()
    m.depth_conv[3].dropout.deterministic = True
    x, mlp_input = _inputs(fx)
    with jax.default_matmul_precision("highest"):
        y = nnx.jit(lambda mod, x, c: mod(x, c))(m, x, mlp_input)
    # atol 3e-5, not 1e-5: in train mode BN1d normalises channels whose two camera values agree to ~1e-7 (rot[0, 2]
    # = 1.0000 for both), so float32 rounding of their mean is amplified by 1/sqrt(var + eps): torch and this port
    # are each ~1.5e-5 from the float64 answer in the normalised vector already (eval-mode parity is 5e-7)
    assert_close("out_train/y", to_channels_first(y), fx["mono/out_train/y"], 1e-4, 3e-5)
    table = torch_key_table(m)
    after = state_dict_from_fixture(fx, "mono/sd_after_train/")
    assert len(after) == 28  # 14 BatchNorms
    for k, v in after.items():
        assert_close(k, table[k].variable.get_value(), v, 1e-5, 1e-6)
    assert int(m.bn.num_batches_tracked.get_value()) == int(fx["mono/sd/bn.num_batches_tracked"]) + 1


def test_aspp_dropout_only_in_train():
    """ASPP's Dropout(0.5): identity in eval, in train it zeroes about half the activations and scales the rest by
    2 (exactly the deterministic output elsewhere)."""
    aspp = ASPP(4, 4, rngs=nnx.Rngs(params=0, dropout=1))
    x = jax.random.normal(jax.random.key(0), (2, 6, 7, 4)) + 1.0
    call = nnx.jit(lambda mod, x: mod(x))
    aspp.eval()
    ref = np.asarray(call(aspp, x))
    aspp.train()
    for bn in (aspp.aspp1.bn, aspp.aspp2.bn, aspp.aspp3.bn, aspp.aspp4.bn, aspp.global_avg_pool[2], aspp.bn1):
        bn.use_running_average = True  # same BN statistics as eval, so only the dropout differs
    y = np.asarray(call(aspp, x))
    kept = y != 0
    assert 0.3 < kept[ref != 0].mean() < 0.7 and not kept[ref == 0].any()
    np.testing.assert_allclose(y[kept], 2 * ref[kept], rtol=1e-6)


def test_bad_inputs():
    m = nnx.eval_shape(lambda: DepthNet(8, 8, 4, 8, 33, rngs=nnx.Rngs(0)))  # checks run before any compute
    m.train()
    x = jnp.zeros((2, 5, 6, 8))
    with pytest.raises(ValueError, match="DepthNet input x"):
        m(jnp.zeros((2, 5, 6, 7)), jnp.zeros((2, 33)))
    with pytest.raises(ValueError, match="mlp_input must be"):
        m(x, jnp.zeros((2, 27)))
    with pytest.raises(ValueError, match="mlp_input must be"):
        m(x, jnp.zeros((3, 33)))
    with pytest.raises(ValueError, match="Expected more than 1 value per channel"):
        m(x[:1], jnp.zeros((1, 1, 33)))
