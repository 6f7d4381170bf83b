"""tpv_project / tpv_broadcast_sum: official DensePooling fixture (outputs + gradients), live torch DensePooling port,
NumPy reference, the released channel assignment, hand-written VJP vs autodiff, and the ValueError boundary."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import torch_or_skip

from voxdet_jax.ops.tpv import tpv_broadcast_sum, tpv_project


def _softmax(a, axis):
    e = np.exp(a - a.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def np_tpv(x, w):
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    xy = (_softmax(w[..., 0], 3)[..., None] * x).sum(3)
    yz = (_softmax(w[..., 1], 1)[..., None] * x).sum(1)
    zx = (_softmax(w[..., 2], 2)[..., None] * x).sum(2)
    return xy, yz, zx


def _naive_jax(x, w):
    pz, px, py = jax.nn.softmax(w[..., 0], 3), jax.nn.softmax(w[..., 1], 1), jax.nn.softmax(w[..., 2], 2)
    return (pz[..., None] * x).sum(3), (px[..., None] * x).sum(1), (py[..., None] * x).sum(2)


def test_fixture_parity(official):
    fx = official("dense_pooling")
    x = jnp.asarray(np.transpose(fx["in/x"], (0, 2, 3, 4, 1)))  # (B, C, X, Y, Z) -> (B, X, Y, Z, C)
    w = jnp.asarray(np.transpose(fx["in/weights"], (0, 2, 3, 4, 1)))
    xy, yz, zx = tpv_project(x, w)
    np.testing.assert_allclose(np.asarray(xy), np.transpose(fx["out/xy"], (0, 2, 3, 1)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(yz), np.transpose(fx["out/yz"], (0, 2, 3, 1)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(zx), np.transpose(fx["out/zx"], (0, 2, 3, 1)), rtol=1e-5, atol=1e-5)
    gx, gw = jax.jit(jax.grad(lambda x, w: sum(jnp.sum(p) for p in tpv_project(x, w)), argnums=(0, 1)))(x, w)
    np.testing.assert_allclose(np.asarray(gx), np.transpose(fx["grad/x"], (0, 2, 3, 4, 1)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(gw), np.transpose(fx["grad/weights"], (0, 2, 3, 4, 1)), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 5, 4, 3, 6), (1, 1, 3, 2, 2), (1, 3, 1, 4, 1), (2, 2, 3, 1, 3)])
def test_numpy_reference(shape):
    rng = np.random.default_rng(0)
    x = rng.standard_normal(shape).astype(np.float32)
    w = (2 * rng.standard_normal(shape[:4] + (3,))).astype(np.float32)
    for got, ref in zip(tpv_project(x, w), np_tpv(x, w)):
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-6)


def test_released_channel_assignment():
    """Channel 0 pools Z into xy, channel 1 pools X into yz, channel 2 pools Y into zx (not the paper's order)."""
    rng = np.random.default_rng(1)
    B, X, Y, Z, C = 1, 4, 5, 3, 2
    x = rng.standard_normal((B, X, Y, Z, C)).astype(np.float32)
    w = np.zeros((B, X, Y, Z, 3), np.float32)
    w[:, :, :, 2, 0] = 100.0  # xy picks z = 2
    w[:, 1, :, :, 1] = 100.0  # yz picks x = 1
    w[:, :, 3, :, 2] = 100.0  # zx picks y = 3
    xy, yz, zx = tpv_project(x, w)
    np.testing.assert_allclose(np.asarray(xy), x[:, :, :, 2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(yz), x[:, 1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(zx), x[:, :, 3], atol=1e-6)
    # size-1 pooled axis: softmax over one element is 1
    xy1, _, _ = tpv_project(x[:, :, :, :1], w[:, :, :, :1])
    np.testing.assert_allclose(np.asarray(xy1), x[:, :, :, 0], atol=1e-7)


def test_live_torch_dense_pooling():
    torch = torch_or_skip()
    import torch.nn.functional as F

    rng = np.random.default_rng(2)
    x = rng.standard_normal((2, 6, 5, 4, 3)).astype(np.float32)
    w = rng.standard_normal((2, 6, 5, 4, 3)).astype(np.float32)
    r = [rng.standard_normal(s).astype(np.float32) for s in ((2, 6, 5, 3), (2, 5, 4, 3), (2, 6, 4, 3))]
    xt = torch.from_numpy(np.transpose(x, (0, 4, 1, 2, 3)).copy()).requires_grad_(True)
    wt = torch.from_numpy(np.transpose(w, (0, 4, 1, 2, 3)).copy()).requires_grad_(True)
    # the official DensePooling.forward on (N, C, X, Y, Z)
    t_xy = (F.softmax(wt[:, 0:1], dim=4) * xt).sum(dim=4)
    t_yz = (F.softmax(wt[:, 1:2], dim=2) * xt).sum(dim=2)
    t_zx = (F.softmax(wt[:, 2:3], dim=3) * xt).sum(dim=3)
    rt = [torch.from_numpy(np.transpose(a, (0, 3, 1, 2)).copy()) for a in r]
    sum((p * q).sum() for p, q in zip((t_xy, t_yz, t_zx), rt)).backward()

    def loss(x, w):
        return sum(jnp.sum(p * q) for p, q in zip(tpv_project(x, w), r))

    outs = tpv_project(x, w)
    for got, ref in zip(outs, (t_xy, t_yz, t_zx)):
        np.testing.assert_allclose(np.asarray(got), np.transpose(ref.detach().numpy(), (0, 2, 3, 1)), atol=1e-5)
    gx, gw = jax.jit(jax.grad(loss, argnums=(0, 1)))(x, w)
    np.testing.assert_allclose(np.asarray(gx), np.transpose(xt.grad.numpy(), (0, 2, 3, 4, 1)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(gw), np.transpose(wt.grad.numpy(), (0, 2, 3, 4, 1)), atol=1e-5)


def test_vjp_matches_autodiff_and_jit_vmap():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((2, 4, 5, 3, 6)).astype(np.float32)
    w = rng.standard_normal((2, 4, 5, 3, 3)).astype(np.float32)
    r = [rng.standard_normal(s).astype(np.float32) for s in ((2, 4, 5, 6), (2, 5, 3, 6), (2, 4, 3, 6))]

    def loss(fn):
        return lambda x, w: sum(jnp.sum(p * q) for p, q in zip(fn(x, w), r))

    got = jax.jit(jax.value_and_grad(loss(tpv_project), argnums=(0, 1)))(x, w)
    ref = jax.jit(jax.value_and_grad(loss(_naive_jax), argnums=(0, 1)))(x, w)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    vm = jax.vmap(tpv_project)(x[:, None], w[:, None])
    for i in range(2):
        for a, b in zip(vm, tpv_project(x[i : i + 1], w[i : i + 1])):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(b), atol=1e-6)


def test_broadcast_sum():
    rng = np.random.default_rng(4)
    B, X, Y, Z, C = 2, 3, 4, 2, 5
    xy = rng.standard_normal((B, X, Y, C)).astype(np.float32)
    yz = rng.standard_normal((B, Y, Z, C)).astype(np.float32)
    zx = rng.standard_normal((B, X, Z, C)).astype(np.float32)
    out = np.asarray(tpv_broadcast_sum(xy, yz, zx))
    assert out.shape == (B, X, Y, Z, C)
    for b, i, j, k in [(0, 0, 0, 0), (1, 2, 3, 1), (0, 1, 2, 1), (1, 0, 3, 0)]:
        np.testing.assert_allclose(out[b, i, j, k], xy[b, i, j] + yz[b, j, k] + zx[b, i, k], rtol=1e-6)
    # the transpose of the broadcast is the sum over the broadcast axis
    g = jax.grad(lambda a, b_, c: jnp.sum(tpv_broadcast_sum(a, b_, c) ** 2), argnums=0)(xy, yz, zx)
    np.testing.assert_allclose(np.asarray(g), 2 * out.sum(3), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "x_shape,w_shape,dtype,match",
    [
        ((2, 3, 4, 5), (2, 3, 4, 5, 3), np.float32, "x must have shape"),
        ((2, 3, 4, 5, 6), (2, 3, 4, 5, 2), np.float32, "weight_logits must have shape"),
        ((2, 3, 4, 5, 6), (1, 3, 4, 5, 3), np.float32, "weight_logits must have shape"),
        ((2, 3, 4, 5, 6), (2, 3, 4, 5, 3), np.int32, "floating point"),
    ],
)
def test_project_value_errors(x_shape, w_shape, dtype, match):
    with pytest.raises(ValueError, match=match):
        tpv_project(np.zeros(x_shape, dtype), np.zeros(w_shape, np.float32))


@pytest.mark.parametrize(
    "shapes,match",
    [
        (((2, 3, 4, 5), (2, 4, 6, 5), (2, 3, 7, 5)), "zx must have shape"),
        (((2, 3, 4, 5), (2, 9, 6, 5), (2, 3, 6, 5)), "yz must have shape"),
        (((2, 3, 4, 5), (1, 4, 6, 5), (2, 3, 6, 5)), "yz must have shape"),
        (((2, 3, 4), (2, 4, 6, 5), (2, 3, 6, 5)), "xy must have rank 4"),
    ],
)
def test_broadcast_sum_value_errors(shapes, match):
    with pytest.raises(ValueError, match=match):
        tpv_broadcast_sum(*(np.zeros(s, np.float32) for s in shapes))
