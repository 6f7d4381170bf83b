"""NeighborhoodCrossAttention2D and the official ``Attention`` wrapper vs ``natten_cross_attention.npz``: state-dict
key accounting, outputs, input gradients (grad/*) and parameter gradients (gsd/*) of sum(y * loss_w).

Sub-cases: ``cfg`` = ``Attention(112, kernel_size=5)`` exactly as DepthAggregation builds it (NCHW (1, 112, 6, 9)
in the fixture), ``h2`` = ``NeighborhoodCrossAttention2D(16, num_heads=2, kernel_size=5)`` on NHWC (1, 5, 7, 16)
(H == k)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture, to_channels_first, to_channels_last
from flax import nnx

from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.neighborhood_attention import Attention, NeighborhoodCrossAttention2D
from voxdet_jax.porting.torch_state import (
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

# cfg is NCHW in the fixture (the official Attention permutes inside), h2 is NHWC already
SUBCASES = {
    "cfg": (lambda: Attention(112, 5, rngs=nnx.Rngs(0)), True),
    "h2": (lambda: NeighborhoodCrossAttention2D(16, 2, 5, rngs=nnx.Rngs(0)), False),
}


@pytest.fixture(scope="module")
def fixture():
    """The camera fixture ``torch_official_camera/natten_cross_attention.npz`` (sibling of the LiDAR folder)."""
    return load_fixture("../torch_official_camera/natten_cross_attention")


@pytest.fixture(scope="module", params=sorted(SUBCASES))
def run(request, fixture):
    """(sub, module, inputs, loss weight, (y, (grad q, grad kv), parameter grads)) computed once per sub-case."""
    sub = request.param
    build, nchw = SUBCASES[sub]
    conv = to_channels_last if nchw else np.asarray
    module = build()
    load_torch_state_dict(module, state_dict_from_fixture(fixture, f"{sub}/sd/"))
    q, kv, w = conv(fixture[f"{sub}/in/q"]), conv(fixture[f"{sub}/in/kv"]), conv(fixture[f"in/{sub}/loss_w"])
    graphdef, params = nnx.split(module, nnx.Param)

    @jax.jit
    def value_and_grads(params, q, kv):
        def loss(params, q, kv):
            y = nnx.merge(graphdef, params)(q, kv)
            return jnp.sum(y * w), y

        (_, y), grads = jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True)(params, q, kv)
        return y, grads

    with jax.default_matmul_precision("highest"):
        y, (gparams, gq, gkv) = value_and_grads(params, q, kv)
    back = to_channels_first if nchw else np.asarray
    return sub, module, back, (y, gq, gkv, gparams), (value_and_grads, params, q, kv)


def test_state_dict_keys(fixture):
    """Every sd/ key maps onto exactly one parameter (no missing, no unused), names as the official tree."""
    for sub, (build, _) in SUBCASES.items():
        module = nnx.eval_shape(build)
        sd = state_dict_from_fixture(fixture, f"{sub}/sd/")
        assert set(torch_key_table(module)) == set(sd), sub
        assert count_params(module) == sum(v.size for v in sd.values()), sub
    assert "neighbor_atttention.rpb" in torch_key_table(nnx.eval_shape(SUBCASES["cfg"][0]))


def test_outputs_and_gradients(run, fixture):
    sub, module, back, (y, gq, gkv, gparams), (value_and_grads, params, q, kv) = run
    np.testing.assert_allclose(back(y), fixture[f"{sub}/out/y"], rtol=1e-4, atol=1e-5, err_msg=f"{sub} y")
    np.testing.assert_allclose(back(gq), fixture[f"{sub}/grad/q"], rtol=1e-4, atol=1e-5, err_msg=f"{sub} grad q")
    np.testing.assert_allclose(back(gkv), fixture[f"{sub}/grad/kv"], rtol=1e-4, atol=1e-5, err_msg=f"{sub} grad kv")
    got = grads_to_torch(module, gparams)
    want = state_dict_from_fixture(fixture, f"{sub}/gsd/")
    assert set(got) == set(want)
    for key, g in want.items():
        np.testing.assert_allclose(got[key], g, rtol=1e-4, atol=1e-5, err_msg=f"{sub} gsd/{key}")
    if sub == "cfg":  # gamma's official init is 0: the Attention block then returns kv exactly
        zero = nnx.State(dict(params.items()))
        zero["gamma"] = nnx.Param(jnp.zeros((1,), jnp.float32))
        np.testing.assert_array_equal(value_and_grads(zero, q, kv)[0], kv)


def test_bad_input():
    """Small maps (the official padding branch is broken) and mismatched inputs raise ValueError."""
    m = nnx.eval_shape(lambda: Attention(8, 3, rngs=nnx.Rngs(1)))
    kv = np.zeros((1, 4, 5, 8), np.float32)
    with pytest.raises(ValueError, match="H and W must be >= kernel_size"):
        m(kv[:, :2], kv[:, :2])
    with pytest.raises(ValueError, match="same shape"):
        m(kv[:, :, :4], kv)
    with pytest.raises(ValueError, match=r"kv must be \(B, H, W, 8\)"):
        m(kv, kv[..., :4])
    with pytest.raises(ValueError, match="multiple of num_heads"):
        NeighborhoodCrossAttention2D(10, 3, 5, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        NeighborhoodCrossAttention2D(8, 2, 4, rngs=nnx.Rngs(0))
