"""GeneralizedLSSFPN: parameter count and parity (outputs, input and parameter gradients) with the official
``generalized_fpn.npz`` fixture."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from voxdet_jax.nn.fpn import GeneralizedLSSFPN
from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.porting.torch_state import (
    grads_from_fixture,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
)

T2C = (0, 2, 3, 4, 1)


def _c2t(a):
    return np.transpose(np.asarray(a), (0, 4, 1, 2, 3))


def test_released_param_count():
    m = nnx.eval_shape(lambda: GeneralizedLSSFPN([128] * 3, 128, rngs=nnx.Rngs(0)))
    assert count_params(m) == 951_296


def test_errors():
    m = GeneralizedLSSFPN([8] * 3, 8, options=BuildOptions(num_groups=4), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="3 feature levels"):
        m([jnp.zeros((1, 8, 8, 4, 8))] * 2)
    with pytest.raises(ValueError, match=r"feats\[1\]"):
        m([jnp.zeros((1, 8, 8, 4, 8)), jnp.zeros((1, 4, 4, 2, 5)), jnp.zeros((1, 2, 2, 1, 8))])


def test_parity_official(official):
    fx = official("generalized_fpn")
    kw = fx["meta"]["kwargs"]
    m = GeneralizedLSSFPN(
        kw["in_channels"],
        kw["out_channels"],
        options=BuildOptions(num_groups=kw["norm_cfg"]["num_groups"]),
        rngs=nnx.Rngs(0),
    )
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    xs = [jnp.asarray(np.transpose(fx[f"in/x{i}"], T2C)) for i in range(3)]

    def loss(model, xs):
        outs = model(xs)
        return sum(jnp.sum(o) for o in outs), outs

    with jax.default_matmul_precision("highest"):
        (_, outs), (gm, gx) = nnx.jit(nnx.value_and_grad(loss, argnums=(0, 1), has_aux=True))(m, xs)
    for i in range(2):
        np.testing.assert_allclose(_c2t(outs[i]), fx[f"out/l{i}"], rtol=1e-4, atol=1e-4)
    for i in range(3):
        np.testing.assert_allclose(_c2t(gx[i]), fx[f"grad/x{i}"], rtol=1e-4, atol=1e-4)
    got = grads_to_torch(m, gm)
    want = grads_from_fixture(fx)
    assert set(got) == set(want)
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-3, atol=1e-3 * np.abs(v).max(), err_msg=k)
