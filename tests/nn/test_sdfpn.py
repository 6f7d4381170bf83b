"""SpatiallyDecoupledFPN: parameter count, key sets of the variants, and parity with the official module
(``spatially_decoupled_fpn.npz``: 4 outputs, input gradients of the sum of all 4 outputs)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close as _assert_close
from conftest import to_channels_first as _c2t
from conftest import to_channels_last as _t2c
from flax import nnx

from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.sdfpn import SpatiallyDecoupledFPN
from voxdet_jax.porting.torch_state import load_torch_state_dict, state_dict_from_fixture, torch_key_table


def _shape(**kw):
    return nnx.eval_shape(lambda: SpatiallyDecoupledFPN(**kw, rngs=nnx.Rngs(0)))


def test_released_param_count_and_keys(official):
    """Spec §4.8: 4,190,424 at C = 128; key set equal to the fixture's (no TPV/lateral for the coarsest level)."""
    assert count_params(_shape()) == 4_190_424
    fx = official("spatially_decoupled_fpn")
    small = _shape(in_channels=(32, 32, 32), out_channels=32, options=BuildOptions(num_groups=8))
    assert set(torch_key_table(small)) == set(state_dict_from_fixture(fx))


def test_variant_keys():
    tpv = 571_958
    branch = 2 * (33_024 + 442_624)  # lateral + fpn convs of the 2 levels
    shared = _shape(share_fpn=True)
    assert count_params(shared) == branch + 2 * tpv
    keys = set(torch_key_table(shared))
    assert "lateral_convs.0.conv.weight" in keys and "sp_tpvs.1.fuse_gn.bias" in keys
    assert not any(k.endswith(("_cls", "_reg")) or "_cls." in k or "_reg." in k for k in keys)
    plain = _shape(share_fpn=True, tpv_cls=False, tpv_reg=False)  # row (a): an LSS-FPN without TPV
    assert count_params(plain) == branch
    cls_only = _shape(tpv_reg=False)
    assert count_params(cls_only) == 2 * branch + 2 * tpv
    assert not any(k.startswith("sp_tpvs_reg") for k in torch_key_table(cls_only))
    convs = _shape(share_fpn="convs")  # the official share_fpn=True: shared convs (``_cls`` names), two TPV sets
    assert count_params(convs) == branch + 4 * tpv
    assert not any(k.startswith(("lateral_convs_reg", "fpn_convs_reg")) for k in torch_key_table(convs))


def test_errors():
    with pytest.raises(ValueError, match="3 levels"):
        SpatiallyDecoupledFPN((8, 8), 8, options=BuildOptions(num_groups=2), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="tpv_cls"):
        SpatiallyDecoupledFPN(
            (8, 8, 8), 8, options=BuildOptions(num_groups=2), share_fpn=True, tpv_reg=False, rngs=nnx.Rngs(0)
        )
    with pytest.raises(ValueError, match="share_fpn"):
        SpatiallyDecoupledFPN((8, 8, 8), 8, options=BuildOptions(num_groups=2), share_fpn="yes", rngs=nnx.Rngs(0))
    m = _shape(in_channels=(8, 8, 8), out_channels=8, options=BuildOptions(num_groups=2))
    feats = [jnp.zeros((1, 8, 8, 4, 8)), jnp.zeros((1, 4, 4, 2, 8)), jnp.zeros((1, 2, 2, 1, 8))]
    with pytest.raises(ValueError, match=r"feats\[1\]"):
        m([feats[0], jnp.zeros((1, 4, 4, 2, 6)), feats[2]])
    with pytest.raises(ValueError, match="3 levels"):
        m(feats[:2])


def test_parity_official(official):
    fx = official("spatially_decoupled_fpn")
    kw = fx["meta"]["kwargs"]
    m = SpatiallyDecoupledFPN(
        tuple(kw["in_channels"]),
        kw["out_channels"],
        options=BuildOptions(num_groups=kw["num_groups"]),
        share_fpn=kw["share_fpn"],
        rngs=nnx.Rngs(0),
    )
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    xs = [jnp.asarray(_t2c(fx[f"in/x{i}"])) for i in range(3)]

    def total(mod, xs):
        cls, reg = mod(xs)
        return sum(jnp.sum(o) for o in cls + reg), (cls, reg)

    with jax.default_matmul_precision("highest"):
        gx, (cls, reg) = nnx.jit(nnx.grad(total, argnums=1, has_aux=True))(m, xs)
    for name, o in (("cls0", cls[0]), ("cls1", cls[1]), ("reg0", reg[0]), ("reg1", reg[1])):
        _assert_close(f"out/{name}", _c2t(o), fx[f"out/{name}"], 1e-4, 1e-4)
    for i in range(3):
        _assert_close(f"grad/x{i}", _c2t(gx[i]), fx[f"grad/x{i}"], 1e-4, 1e-4)


def test_shared_branch_is_one_output():
    m = SpatiallyDecoupledFPN(
        (8, 8, 8), 8, options=BuildOptions(num_groups=2), share_fpn=True, tpv_cls=False, tpv_reg=False, rngs=nnx.Rngs(0)
    )
    rng = np.random.default_rng(0)
    feats = [
        jnp.asarray(rng.standard_normal(s, dtype=np.float32))
        for s in [(1, 8, 8, 4, 8), (1, 4, 4, 2, 8), (1, 2, 2, 1, 8)]
    ]
    cls, reg = nnx.jit(m)(feats)
    assert cls is reg or all(np.array_equal(a, b) for a, b in zip(cls, reg, strict=True))
    assert [o.shape for o in cls] == [(1, 8, 8, 4, 8), (1, 4, 4, 2, 8)]


def test_remat_matches_plain():
    """remat=True gives the same gradients (plain-FPN variant: the TPV modules' remat wrapper is the same call and
    is left out to keep the test cheap -- compiling deform-conv gradients twice costs ~45 s of CPU here)."""
    kw = dict(share_fpn=True, tpv_cls=False, tpv_reg=False)
    a = SpatiallyDecoupledFPN((8, 8, 8), 8, **kw, options=BuildOptions(num_groups=2), rngs=nnx.Rngs(1))
    b = SpatiallyDecoupledFPN((8, 8, 8), 8, **kw, options=BuildOptions(num_groups=2, remat=True), rngs=nnx.Rngs(1))
    rng = np.random.default_rng(2)
    feats = [
        jnp.asarray(rng.standard_normal(s, dtype=np.float32))
        for s in [(1, 8, 6, 4, 8), (1, 4, 3, 2, 8), (1, 2, 2, 1, 8)]
    ]

    def loss(m, xs):
        cls, reg = m(xs)
        return sum(jnp.sum(o**2) for o in cls + reg)

    step = nnx.jit(nnx.grad(loss, argnums=(0, 1)))
    with jax.default_matmul_precision("highest"):
        ga, gb = step(a, feats), step(b, feats)
    for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4 * max(1.0, float(np.max(np.abs(u)))))
