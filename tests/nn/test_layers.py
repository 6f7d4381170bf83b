"""Basic layers against live torch (conv per impl, GN, BN incl. running stats, Linear, DropPath), remat_call.

The kernels themselves (folded / Winograd internals, GroupNorm's VJP) are tested in ``tests/ops/``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import torch_or_skip
from flax import nnx

from voxdet_jax.nn.layers import (
    BatchNorm,
    Conv2d,
    Conv3d,
    ConvModule,
    ConvTranspose2d,
    ConvTranspose3d,
    DropPath,
    GroupNorm,
    LayerNorm,
    Linear,
    count_params,
    remat_call,
)
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.conv import winograd_z_applies
from voxdet_jax.porting.torch_state import export_torch_state_dict, load_torch_state_dict


def _to_t(torch, x):  # channel-last numpy -> NC... torch
    return torch.from_numpy(np.moveaxis(x, -1, 1).copy())


def _from_t(t):
    return np.moveaxis(t.detach().numpy(), 1, -1)


@pytest.mark.parametrize("impl", ["xla", "fold"])
@pytest.mark.parametrize("stride,padding,k", [(1, 1, 3), (2, 1, 3), ((1, 2, 2), 0, 1), (2, 0, 2)])
def test_conv3d_matches_torch(impl, stride, padding, k):
    torch = torch_or_skip()
    tc = torch.nn.Conv3d(5, 7, k, stride=stride, padding=padding)
    conv = Conv3d(5, 7, k, stride=stride, padding=padding, impl=impl, rngs=nnx.Rngs(0))
    load_torch_state_dict(conv, tc.state_dict())
    x = np.random.default_rng(0).standard_normal((2, 9, 6, 5, 5)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        y = np.asarray(conv(jnp.asarray(x)))
    np.testing.assert_allclose(y, _from_t(tc(_to_t(torch, x))), rtol=1e-5, atol=1e-5)


def _conv3d_and_torch_grads(impl, shape, k, stride, padding, seed):
    """A 5 -> 7 Conv3d with torch's weights: ``(conv, (y, dL/dx, dL/dparams), (torch y, torch x, torch conv))`` for
    ``L = sum(y * g)`` with the same random ``g`` on both sides (torch's ``.grad`` filled)."""
    torch = torch_or_skip()
    tc = torch.nn.Conv3d(5, 7, k, stride=stride, padding=padding)
    conv = Conv3d(5, 7, k, stride=stride, padding=padding, impl=impl, rngs=nnx.Rngs(0))
    load_torch_state_dict(conv, tc.state_dict())
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(shape).astype(np.float32)
    xt = _to_t(torch, x).requires_grad_(True)
    yt = tc(xt)
    gt = rng.standard_normal(yt.shape).astype(np.float32)
    (yt * torch.from_numpy(gt)).sum().backward()
    graphdef, params = nnx.split(conv)

    def loss(p, x):
        y = nnx.merge(graphdef, p)(x)
        return jnp.sum(y * jnp.asarray(np.moveaxis(gt, 1, -1))), y

    with jax.default_matmul_precision("highest"):
        (gp, gx), y = jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True))(params, jnp.asarray(x))
    return conv, (y, gx, gp), (yt, xt, tc)


@pytest.mark.parametrize("impl", ["xla", "fold"])
@pytest.mark.parametrize(
    "stride,padding,k",
    [
        (1, 1, 3),
        (1, 0, 3),
        (1, (1, 0, 2), 3),
        (1, 1, 2),
        (2, 1, 3),
        ((1, 1, 2), 1, 3),
        (1, 0, 1),
        ((2, 1, 1), (1, 0, 1), 3),
    ],
)
def test_conv3d_gradients_match_torch(impl, stride, padding, k):
    """Input and weight gradients (``fold`` has a hand-written VJP for stride 1: per-z-tap input gradient, matmul
    weight gradient; the latter also for x/y stride 1)."""
    conv, (y, gx, gp), (yt, xt, tc) = _conv3d_and_torch_grads(impl, (2, 9, 6, 5, 5), k, stride, padding, seed=4)
    np.testing.assert_allclose(np.asarray(gx), _from_t(xt.grad), rtol=1e-4, atol=1e-4)
    w_t = np.transpose(np.asarray(gp["weight"][...]), (4, 3, 0, 1, 2))  # (kx,ky,kz,I,O) -> torch (O,I,kx,ky,kz)
    np.testing.assert_allclose(w_t, tc.weight.grad.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(gp["bias"][...]), tc.bias.grad.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "shape,k,stride,padding,applies",
    [
        ((2, 7, 6, 8, 5), 3, 1, 1, True),
        ((1, 5, 6, 4, 5), (1, 3, 3), 1, (0, 1, 1), True),
        ((1, 6, 5, 6, 5), (3, 1, 3), 1, (1, 0, 1), True),
        ((1, 6, 6, 2, 5), 3, 1, (2, 0, 1), True),  # x/y padding 0 .. k - 1
        ((2, 7, 6, 5, 5), 3, 1, 1, False),  # odd Z: folded conv
        ((1, 6, 6, 8, 5), 3, 2, 1, False),  # strided
        ((1, 6, 6, 8, 5), 3, 1, (1, 1, 0), False),  # z padding 0
    ],
)
def test_winograd_conv3d_matches_torch(shape, k, stride, padding, applies):
    """``impl="winograd"``: output, input and weight gradients against torch; the shapes it does not cover fall
    back to the folded conv."""
    conv, (y, gx, gp), (yt, xt, tc) = _conv3d_and_torch_grads("winograd", shape, k, stride, padding, seed=7)
    assert winograd_z_applies(shape, conv.kernel_size, conv.stride, conv.padding) is applies
    np.testing.assert_allclose(np.asarray(y), _from_t(yt), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(gx), _from_t(xt.grad), rtol=1e-4, atol=1e-4)
    w_t = np.transpose(np.asarray(gp["weight"][...]), (4, 3, 0, 1, 2))
    np.testing.assert_allclose(w_t, tc.weight.grad.numpy(), rtol=1e-4, atol=1e-4)


def test_winograd_conv3d_bfloat16_and_errors():
    # bfloat16 in, bfloat16 out, close to the float32 result at bfloat16 precision; an unknown impl is refused
    rng = np.random.default_rng(8)
    x = jnp.asarray(rng.standard_normal((1, 6, 6, 8, 16)).astype(np.float32))
    conv = Conv3d(16, 8, 3, padding=1, impl="winograd", rngs=nnx.Rngs(0))
    want = np.asarray(Conv3d(16, 8, 3, padding=1, impl="xla", rngs=nnx.Rngs(0))(x))
    got = conv(x.astype(jnp.bfloat16))
    assert got.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(got.astype(jnp.float32)), want, rtol=0, atol=0.05 * np.abs(want).max())
    with pytest.raises(ValueError, match="impl must be one of"):
        Conv3d(4, 4, 3, impl="winograd_xy", rngs=nnx.Rngs(0))


def test_conv2d_groups_dilation_matches_torch():
    torch = torch_or_skip()
    tc = torch.nn.Conv2d(8, 4, 3, stride=2, padding=2, dilation=2, groups=4)
    conv = Conv2d(8, 4, 3, stride=2, padding=2, dilation=2, groups=4, rngs=nnx.Rngs(0))
    load_torch_state_dict(conv, tc.state_dict())
    x = np.random.default_rng(1).standard_normal((2, 11, 9, 8)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        y = np.asarray(conv(jnp.asarray(x)))
    np.testing.assert_allclose(y, _from_t(tc(_to_t(torch, x))), rtol=1e-5, atol=1e-5)


def test_linear_and_roundtrip():
    torch = torch_or_skip()
    tl = torch.nn.Linear(6, 3)
    lin = Linear(6, 3, rngs=nnx.Rngs(0))
    sd = {k: v.detach().numpy() for k, v in tl.state_dict().items()}
    load_torch_state_dict(lin, sd)
    x = np.random.default_rng(2).standard_normal((4, 6)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        np.testing.assert_allclose(
            np.asarray(lin(jnp.asarray(x))), tl(torch.from_numpy(x)).detach().numpy(), 1e-5, 1e-6
        )
    back = export_torch_state_dict(lin)
    assert set(back) == set(sd) and all(np.array_equal(back[k], sd[k]) for k in sd)


@pytest.mark.parametrize(
    "ndim,k,stride,padding,output_padding,bias",
    [
        (2, 2, 2, 0, 0, False),
        (2, 4, 4, 0, 0, False),
        (2, 1, 1, 0, 0, True),
        (2, 3, 2, 1, 1, False),
        (3, 3, 2, 1, 1, True),
    ],
)
def test_conv_transpose_matches_torch(ndim, k, stride, padding, output_padding, bias):
    """SECONDFPN's k=s deconvs and the U-Nets' 3x3 s2 p1 output_padding=1 ones: values, input and weight grads,
    and the state-dict round trip (torch weight ``(I, O, k...)``)."""
    torch = torch_or_skip()
    cls_t = torch.nn.ConvTranspose2d if ndim == 2 else torch.nn.ConvTranspose3d
    cls_j = ConvTranspose2d if ndim == 2 else ConvTranspose3d
    kw = dict(stride=stride, padding=padding, output_padding=output_padding)
    tc = cls_t(5, 3, k, bias=bias, **kw)
    layer = cls_j(5, 3, k, use_bias=bias, rngs=nnx.Rngs(0), **kw)
    sd = {n: v.detach().numpy() for n, v in tc.state_dict().items()}
    load_torch_state_dict(layer, sd)
    shape = (2, 4, 5) if ndim == 2 else (2, 3, 4, 2)
    x = np.random.default_rng(4).standard_normal((*shape, 5)).astype(np.float32)
    xt = _to_t(torch, x).requires_grad_(True)
    yt = tc(xt)
    w = np.random.default_rng(5).standard_normal(_from_t(yt).shape).astype(np.float32)
    (yt * _to_t(torch, w)).sum().backward()

    def loss(m, x):
        return jnp.sum(m(x) * w)

    with jax.default_matmul_precision("highest"):
        y = layer(jnp.asarray(x))
        g_layer, gx = nnx.grad(loss, argnums=(0, 1))(layer, jnp.asarray(x))
    gw = g_layer["weight"][...]
    np.testing.assert_allclose(np.asarray(y), _from_t(yt), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(gx), _from_t(xt.grad), rtol=1e-5, atol=1e-4)
    gw_t = np.moveaxis(tc.weight.grad.numpy(), (0, 1), (-2, -1))
    np.testing.assert_allclose(np.asarray(gw), gw_t, rtol=1e-5, atol=1e-4)
    back = export_torch_state_dict(layer)
    assert set(back) == set(sd) and all(np.array_equal(back[n], sd[n]) for n in sd)


def test_layer_norm_matches_torch():
    torch = torch_or_skip()
    tl = torch.nn.LayerNorm(6)
    with torch.no_grad():
        tl.weight.normal_()
        tl.bias.normal_()
    ln = LayerNorm(6)
    load_torch_state_dict(ln, tl.state_dict())
    x = (np.random.default_rng(6).standard_normal((3, 4, 6)) * 2 + 5).astype(np.float32)
    np.testing.assert_allclose(np.asarray(ln(jnp.asarray(x))), tl(torch.from_numpy(x)).detach().numpy(), 1e-5, 1e-5)
    with pytest.raises(ValueError, match="last axis 6"):
        ln(jnp.zeros((2, 5)))


def test_group_norm_two_pass_matches_torch():
    torch = torch_or_skip()
    tg = torch.nn.GroupNorm(4, 8)
    with torch.no_grad():
        tg.weight.normal_()
        tg.bias.normal_()
    gn = GroupNorm(4, 8)
    load_torch_state_dict(gn, tg.state_dict())
    # large offset: a one-pass E[x^2]-E[x]^2 variance would lose precision here
    x = (np.random.default_rng(3).standard_normal((2, 5, 4, 3, 8)) * 0.1 + 300).astype(np.float32)
    np.testing.assert_allclose(np.asarray(gn(jnp.asarray(x))), _from_t(tg(_to_t(torch, x))), rtol=1e-4, atol=2e-3)


def test_remat_call_same_values_and_gradients():
    conv = ConvModule(
        4,
        6,
        3,
        padding=1,
        norm="gn",
        ndim=3,
        options=BuildOptions(num_groups=2, conv_impl="fold"),
        rngs=nnx.Rngs(0),
    )
    x = jax.random.normal(jax.random.key(0), (2, 5, 4, 3, 4))
    graphdef, params = nnx.split(conv)

    def loss(p, x, remat):
        m = nnx.merge(graphdef, p)
        y = remat_call(m, x) if remat else m(x)
        return jnp.sum(jnp.sin(y))

    plain = jax.jit(jax.value_and_grad(lambda p, x: loss(p, x, False), argnums=(0, 1)))(params, x)
    remat = jax.jit(jax.value_and_grad(lambda p, x: loss(p, x, True), argnums=(0, 1)))(params, x)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(remat), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_remat_call_updates_batch_statistics_like_the_plain_call():
    """A BatchNorm block in training: same output, same gradients, same running-statistics update."""
    block = ConvModule(3, 4, 3, padding=1, norm="bn", ndim=3, options=BuildOptions(conv_impl="fold"), rngs=nnx.Rngs(0))
    block.train()
    x = jax.random.normal(jax.random.key(1), (2, 4, 5, 3, 3)) * 2 + 1
    graphdef, params, stats = nnx.split(block, nnx.Param, ...)

    def loss(p, st, x, remat):
        m = nnx.merge(graphdef, p, jax.tree.map(lambda v: v, st))  # fresh Variables at this trace level
        y = remat_call(m, x) if remat else m(x)
        return jnp.sum(jnp.sin(y)), nnx.split(m, nnx.Param, ...)[2]

    def run(remat):
        f = jax.value_and_grad(lambda p, st, x: loss(p, st, x, remat), has_aux=True)
        return jax.jit(f)(params, stats, x)

    (lp, sp), gp = run(False)
    (lr, sr), gr = run(True)
    np.testing.assert_allclose(float(lp), float(lr), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(gp) + jax.tree.leaves(sp), jax.tree.leaves(gr) + jax.tree.leaves(sr), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(jax.tree.leaves(stats), jax.tree.leaves(sr))]
    assert max(moved) > 0  # the running statistics were updated, through the remat path too


def test_batch_norm_train_eval_and_running_stats():
    torch = torch_or_skip()
    tb = torch.nn.BatchNorm3d(6)
    bn = BatchNorm(6)
    rng = np.random.default_rng(4)
    for _ in range(3):
        x = (rng.standard_normal((2, 4, 3, 5, 6)) * 2 + 1).astype(np.float32)
        np.testing.assert_allclose(np.asarray(bn(jnp.asarray(x))), _from_t(tb(_to_t(torch, x))), 1e-5, 1e-5)
    np.testing.assert_allclose(np.asarray(bn.running_mean[...]), tb.running_mean.numpy(), 1e-6, 1e-6)
    np.testing.assert_allclose(np.asarray(bn.running_var[...]), tb.running_var.numpy(), 1e-5, 1e-6)
    assert int(bn.num_batches_tracked[...]) == int(tb.num_batches_tracked)
    tb.eval()
    bn.use_running_average = True
    np.testing.assert_allclose(np.asarray(bn(jnp.asarray(x))), _from_t(tb(_to_t(torch, x))), 1e-5, 1e-5)


def test_batch_norm_mask_ignores_padding():
    x = np.random.default_rng(5).standard_normal((1, 10, 3)).astype(np.float32)
    padded = np.concatenate([x, np.full((1, 6, 3), 1e3, np.float32)], axis=1)
    mask = np.arange(16)[None] < 10
    a, b = BatchNorm(3), BatchNorm(3)
    np.testing.assert_allclose(
        np.asarray(a(jnp.asarray(padded), jnp.asarray(mask)))[:, :10],
        np.asarray(b(jnp.asarray(x))),
        1e-5,
        1e-5,
    )
    np.testing.assert_allclose(np.asarray(a.running_var[...]), np.asarray(b.running_var[...]), 1e-6)


def test_drop_path_statistics_and_eval_identity():
    dp = DropPath(0.25, rngs=nnx.Rngs(dropout=0))
    x = jnp.ones((4000, 3))
    y = np.asarray(dp(x))
    kept = (y[:, 0] > 0).mean()
    assert abs(kept - 0.75) < 0.03
    np.testing.assert_allclose(y[y[:, 0] > 0], 1 / 0.75, rtol=1e-6)
    assert (y == y[:, :1]).all(), "drop path must drop whole samples"
    dp.deterministic = True
    assert np.array_equal(np.asarray(dp(x)), np.asarray(x))


def test_conv_module_keys_and_count():
    m = ConvModule(4, 8, 3, padding=1, norm="gn", options=BuildOptions(num_groups=2), rngs=nnx.Rngs(0))
    assert sorted(export_torch_state_dict(m)) == ["conv.weight", "gn.bias", "gn.weight"]
    assert count_params(m) == 8 * 4 * 27 + 16


def test_bad_input_raises():
    conv = Conv3d(4, 4, 3, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="expects x of shape"):
        conv(jnp.zeros((1, 4, 4, 4, 5)))
    with pytest.raises(ValueError, match="divisible"):
        GroupNorm(3, 8)
