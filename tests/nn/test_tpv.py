"""TPVDecoupleModule: parameter count, torch keys, and parity (outputs, intermediates, input and parameter
gradients) with the official module (``tpv_decouple.npz``: y = x + fuse(...), grads of sum(y))."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.tpv import DeformConv2d, TPVDecoupleModule
from voxdet_jax.porting.torch_state import (
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)


def _t2c(a):
    """torch (N, C, *spatial) -> channel-last."""
    a = np.asarray(a)
    return np.moveaxis(a, 1, -1)


def _c2t(a):
    a = np.asarray(a)
    return np.moveaxis(a, -1, 1)


def _close(name, got, want, rtol, atol):
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, f"{name}: shape {got.shape} != {want.shape}"
    err = float(np.max(np.abs(got - want)))
    scale = float(np.max(np.abs(want)))
    np.testing.assert_allclose(
        got, want, rtol=rtol, atol=atol, err_msg=f"{name}: max|err| {err:.3g}, max|ref| {scale:.3g}"
    )
    return err


def _fixture_module(fx):
    kw = fx["meta"]["kwargs"]
    m = TPVDecoupleModule(
        kw["in_channels"],
        mid_channels=kw["mid_channels"],
        kernel_size=kw["kernel_size"],
        options=BuildOptions(num_groups=kw["gn_groups"]),
        rngs=nnx.Rngs(0),
    )
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    return m


def _intermediates(m, x):
    """The module's forward, step by step, keyed like the fixture's ``mid/*`` (plus ``y``)."""
    out = {"y": m(x), "weights_conv:out": m.weights_conv(x)}
    fused = 0
    for p, plane in zip(("xy", "yz", "zx"), m.project(x), strict=True):
        out[f"conv1x1_{p}:in"] = plane
        c1 = out[f"conv1x1_{p}:out"] = getattr(m, f"conv1x1_{p}")(plane)
        f = jax.nn.relu(c1)
        off = out[f"offset_{p}:out"] = getattr(m, f"offset_{p}")(f)
        g = out[f"defconv_{p}:out"] = getattr(m, f"defconv_{p}")(f, off)
        gn = out[f"gn_{p}:out"] = getattr(m, f"gn_{p}")(g)
        d = jax.nn.relu(gn)
        fused = fused + {"xy": d[:, :, :, None], "yz": d[:, None], "zx": d[:, :, None]}[p]
    out["fuse_conv:in"] = fused
    return out


def test_param_count_and_keys():
    """Spec §4.8: 571,958 parameters at C = 128; §4.4 key names (bias only on conv1x1_* and offset_*)."""
    m = nnx.eval_shape(lambda: TPVDecoupleModule(128, rngs=nnx.Rngs(0)))
    assert count_params(m) == 571_958
    keys = set(torch_key_table(m))
    assert "conv1x1_xy.bias" in keys and "offset_zx.bias" in keys
    assert not {"weights_conv.bias", "defconv_xy.bias", "fuse_conv.bias"} & keys
    assert len(keys) == 25
    half = nnx.eval_shape(
        lambda: TPVDecoupleModule(64, mid_channels=32, options=BuildOptions(num_groups=8), rngs=nnx.Rngs(0))
    )
    assert half.conv1x1_yz.weight.shape == (1, 1, 64, 32) and half.fuse_conv.weight.shape == (1, 1, 1, 32, 64)


def test_errors():
    with pytest.raises(ValueError, match="divisible by num_groups"):
        TPVDecoupleModule(30, options=BuildOptions(num_groups=8), rngs=nnx.Rngs(0))
    m = nnx.eval_shape(
        lambda: TPVDecoupleModule(16, options=BuildOptions(num_groups=4), rngs=nnx.Rngs(0))
    )  # checks run before compute
    with pytest.raises(ValueError, match="TPVDecoupleModule input x"):
        m(jnp.zeros((1, 4, 4, 2, 8)))
    with pytest.raises(ValueError, match="TPVDecoupleModule input x"):
        m(jnp.zeros((4, 4, 2, 16)))
    d = nnx.eval_shape(lambda: DeformConv2d(4, 4, 3, padding=1, rngs=nnx.Rngs(0)))
    with pytest.raises(ValueError, match="offset"):
        d(jnp.zeros((1, 5, 5, 4)), jnp.zeros((1, 5, 5, 9)))


def test_parity_official(official):
    fx = official("tpv_decouple")
    m = _fixture_module(fx)
    x = jnp.asarray(_t2c(fx["in/x"]))
    with jax.default_matmul_precision("highest"):
        mid = nnx.jit(_intermediates)(m, x)
        # d(sum y)/d(params, x)
        grads, gx = nnx.jit(nnx.grad(lambda mod, x: jnp.sum(mod(x)), argnums=(0, 1)))(m, x)
    _close("out/y", _c2t(mid.pop("y")), fx["out/y"], 1e-4, 1e-5)
    for name, v in mid.items():  # hooked intermediates (torch's are taken before the in-place ReLUs)
        _close(name, _c2t(v), fx[f"mid/{name}"], 1e-4, 1e-4)
    _close("grad/x", _c2t(gx), fx["grad/x"], 1e-4, 1e-4)
    gsd = grads_to_torch(m, grads)
    want = {k[4:]: v for k, v in fx.items() if k.startswith("gsd/")}
    assert set(gsd) == set(want)
    for k, v in want.items():
        # parameter gradients are sums over all B*X*Y*Z positions: compare relative to their scale
        _close(f"gsd/{k}", gsd[k], v, 1e-4, 1e-4 * max(1.0, float(np.max(np.abs(v)))))


def test_mean_pooling_variant():
    """adaptive_pooling=False uses plain means (no weights_conv)."""
    a = TPVDecoupleModule(8, options=BuildOptions(num_groups=2), adaptive_pooling=False, rngs=nnx.Rngs(3))
    assert "weights_conv.weight" not in torch_key_table(a)
    x = jnp.asarray(np.random.default_rng(1).standard_normal((1, 6, 4, 3, 8), dtype=np.float32))
    xy, yz, zx = a.project(x)
    np.testing.assert_allclose(xy, np.mean(np.asarray(x), axis=3), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(yz, np.mean(np.asarray(x), axis=1), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(zx, np.mean(np.asarray(x), axis=2), rtol=1e-6, atol=1e-6)
