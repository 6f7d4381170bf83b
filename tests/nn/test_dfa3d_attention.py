"""MSDeformableAttention3D_DFA3D / DeformCrossAttention_DFA3D vs the official modules (dfa3d_attention.npz)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from tests.conftest import assert_close
from tests.ops.test_dfa3d import load_camera_fixture
from voxdet_jax.nn.dfa3d_attention import DeformCrossAttention_DFA3D, MSDeformableAttention3D_DFA3D
from voxdet_jax.nn.layers import count_params
from voxdet_jax.porting.torch_state import (
    check_torch_state_dict,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

OUT_TOL = dict(rtol=1e-4, atol=1e-5)
GRAD_TOL = dict(rtol=1e-4, atol=1e-4)
LOC_GRAD_TOL = dict(rtol=1e-3, atol=1e-3)  # README: gradients w.r.t. reference points atol 1e-3


@pytest.fixture(scope="module")
def fx():
    return load_camera_fixture("dfa3d_attention")


def _meta(fx):
    return fx["meta"]


def _sub(fx, case):
    return {k[len(case) + 1 :]: v for k, v in fx.items() if k.startswith(case + "/")}


def _load(module, sd):
    report, _ = check_torch_state_dict(module, sd)
    assert report.ok, report.message()  # every sd/ key maps onto exactly one parameter, none missing
    assert set(torch_key_table(module)) == set(sd)
    load_torch_state_dict(module, sd)
    return module


def _value_and_grads(module, loss_w, *inputs, call, extra=None):
    """``sum(call(module, *inputs) * loss_w)``: output, d/d(inputs), d/d(params) (torch keys) and
    ``extra(module, *inputs)``, all in one jitted function (one compile per case)."""

    @nnx.jit
    def run(module, *xs):
        def loss(module, *xs):
            out = call(module, *xs)
            return jnp.sum(out * loss_w), out

        argnums = tuple(range(len(xs) + 1))
        (_, out), grads = nnx.value_and_grad(loss, argnums=argnums, has_aux=True)(module, *xs)
        return out, grads, (extra(module, *xs) if extra else None)

    with jax.default_matmul_precision("highest"):
        out, grads, aux = run(module, *(jnp.asarray(x) for x in inputs))
    return out, grads[1:], grads_to_torch(module, grads[0]), aux


@pytest.mark.parametrize("case", ["cfg", "l2"])
def test_msda3d_dfa3d_parity(fx, case):
    meta = _meta(fx)[case]
    sub = _sub(fx, case)
    shapes = tuple(map(tuple, sub["in/spatial_shapes"].tolist()))
    m = nnx.eval_shape(  # abstract: the strict load below makes every parameter concrete, no init compute
        lambda: MSDeformableAttention3D_DFA3D(
            meta["embed_dims"], meta["num_heads"], meta["num_levels"], meta["num_points"], rngs=nnx.Rngs(0)
        )
    )
    _load(m, state_dict_from_fixture(sub))
    names = ("query", "value", "value_dpt_dist", "reference_points")

    def mids(mod, q, v, d, r):
        loc, attn = mod.sampling(q, r, shapes, d.shape[-1])
        return loc, attn, mod(q, v, d, r, shapes, return_weight_update=True)[1]

    out, grads, gsd, (loc, attn, update) = _value_and_grads(
        m,
        fx[f"in/{case}/loss_w"],
        *(sub[f"in/{n}"] for n in names),
        call=lambda mod, q, v, d, r: mod(q, v, d, r, shapes),
        extra=mids,
    )
    assert_close(f"{case} output", out, sub["out/output"], **OUT_TOL)
    for n, g in zip(names, grads, strict=True):
        tol = LOC_GRAD_TOL if n == "reference_points" else GRAD_TOL
        assert_close(f"{case} grad/{n}", g, sub[f"grad/{n}"], **tol)
    want_gsd = {k[len("gsd/") :]: v for k, v in sub.items() if k.startswith("gsd/")}
    assert set(gsd) == set(want_gsd)
    for k, g in gsd.items():
        tol = LOC_GRAD_TOL if k.startswith("sampling_offsets") else GRAD_TOL
        assert_close(f"{case} gsd/{k}", g, want_gsd[k], **tol)
    # the intermediates and the (unused) weight_update
    assert_close(f"{case} sampling_locations", loc, sub["mid/sampling_locations"], rtol=1e-5, atol=1e-6)
    assert_close(f"{case} attention_weights", attn, sub["mid/attention_weights"], rtol=1e-5, atol=1e-7)
    assert_close(f"{case} weight_update", update, sub["out/weight_update"], rtol=1e-4, atol=1e-6)


def test_deform_cross_attention_parity(fx):
    sub = _sub(fx, "dca")
    assert _meta(fx)["dca"]["num_invisible"] == int((~sub["in/bev_mask"]).sum())
    m = DeformCrossAttention_DFA3D(  # concrete: its dropout holds an RNG stream that no state dict fills
        32, 1, MSDeformableAttention3D_DFA3D(32, num_levels=1, num_points=4, rngs=nnx.Rngs(0)), rngs=nnx.Rngs(1)
    )
    _load(m, state_dict_from_fixture(sub))
    m.eval()
    shapes = tuple(map(tuple, sub["in/spatial_shapes"].tolist()))
    # official layouts -> the batched contract: value (num_cams, S, bs, E) -> (bs, S, E); others drop num_cams
    value = sub["in/value"][0].transpose(1, 0, 2)
    dist = sub["in/value_dpt_dist"][0]
    ref = sub["in/reference_points_cam"][0]
    mask = sub["in/bev_mask"][0]
    out, grads, gsd, _ = _value_and_grads(
        m,
        fx["in/dca/loss_w"],
        sub["in/query"],
        value,
        dist,
        call=lambda mod, q, v, d: mod(q, v, d, ref, mask, shapes),
    )
    assert_close("dca y", out, sub["out/y"], **OUT_TOL)
    invisible = ~mask[0, :, 0]
    bias = np.asarray(m.output_proj.bias[...])
    assert_close("invisible = bias + query", out[0, invisible], bias + sub["in/query"][0, invisible], 1e-6, 1e-6)
    assert_close("dca grad/query", grads[0], sub["grad/query"], **GRAD_TOL)
    assert_close("dca grad/value", grads[1], sub["grad/value"][0].transpose(1, 0, 2), **GRAD_TOL)
    assert_close("dca grad/value_dpt_dist", grads[2], sub["grad/value_dpt_dist"][0], **GRAD_TOL)
    want_gsd = {k[len("gsd/") :]: v for k, v in sub.items() if k.startswith("gsd/")}
    assert set(gsd) == set(want_gsd)
    for k, g in gsd.items():
        tol = LOC_GRAD_TOL if "sampling_offsets" in k else GRAD_TOL
        assert_close(f"dca gsd/{k}", g, want_gsd[k], **tol)


def test_official_init_and_param_count(fx):
    """Official init: zero offset/attention weights, the direction-grid biases (fixture sd/ = bf16-rounded grid)."""
    m = MSDeformableAttention3D_DFA3D(128, 8, 1, 8, rngs=nnx.Rngs(0))
    assert count_params(m) == 16_512 + 8_256 + 16_512 + 8_256  # spec §4.8: one layer's DFA3D attention
    for name in ("sampling_offsets", "sampling_offsets_depth", "attention_weights"):
        assert not np.any(np.asarray(getattr(m, name).weight[...]))
    for name in ("sampling_offsets", "sampling_offsets_depth"):
        got = np.asarray(getattr(m, name).bias[...])
        want = fx[f"cfg/sd/{name}.bias"]
        big = np.abs(want) > 0.05  # the perturbation replaced the all-zero grid entries; bf16 rounding elsewhere
        np.testing.assert_allclose(got[big], want[big], rtol=1e-2)
    assert not np.any(np.asarray(m.attention_weights.bias[...]))
    assert not np.any(np.asarray(m.value_proj.bias[...]))
    w = np.asarray(m.value_proj.weight[...])
    assert np.abs(w).max() <= np.sqrt(6 / 256) and w.std() > 0.05  # xavier uniform
    d = DeformCrossAttention_DFA3D(128, 1, m, rngs=nnx.Rngs(0))
    assert count_params(d) == count_params(m) + 128 * 128 + 128
    assert len(torch_key_table(d)) == 10


def test_bad_inputs():
    m = MSDeformableAttention3D_DFA3D(16, 2, 1, 2, rngs=nnx.Rngs(0))
    q, v, dist, ref = jnp.zeros((1, 3, 16)), jnp.zeros((1, 6, 16)), jnp.zeros((1, 6, 4)), jnp.zeros((1, 3, 3))
    assert jax.eval_shape(lambda *a: m(*a, ((2, 3),)), q, v, dist, ref).shape == (1, 3, 16)
    with pytest.raises(ValueError, match="query must be"):
        m(q[..., :8], v, dist, ref, ((2, 3),))
    with pytest.raises(ValueError, match="value must be"):
        m(q, v[0], dist, ref, ((2, 3),))
    with pytest.raises(ValueError, match="value_dpt_dist must be"):
        m(q, v, dist[:, :5], ref, ((2, 3),))
    with pytest.raises(ValueError, match="reference_points must be"):
        m(q, v, dist, ref[..., :2], ((2, 3),))
    with pytest.raises(ValueError, match="spatial_shapes"):
        m(q, v, dist, ref, ((2, 3), (1, 1)))
    with pytest.raises(ValueError, match="S = 6"):
        m(q, v, dist, ref, ((2, 2),))
    with pytest.raises(ValueError, match="divisible"):
        MSDeformableAttention3D_DFA3D(10, 4, 1, 2, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="num_cams"):
        DeformCrossAttention_DFA3D(16, 2, m, rngs=nnx.Rngs(0))
    d = DeformCrossAttention_DFA3D(16, 1, m, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="bev_mask must be a bool"):
        d(q, v, dist, ref, jnp.ones((1, 3)), ((2, 3),))
    with pytest.raises(ValueError, match="bev_mask must be"):
        d(q, v, dist, ref, jnp.ones((1, 4), bool), ((2, 3),))


def test_dropout_only_in_train_mode():
    """Train mode drops the projected slots (p = 0.1, scaled by 1 / 0.9); the residual query is never dropped."""
    m = DeformCrossAttention_DFA3D(
        16, 1, MSDeformableAttention3D_DFA3D(16, 2, 1, 2, rngs=nnx.Rngs(0)), rngs=nnx.Rngs(dropout=3, params=0)
    )
    rng = np.random.default_rng(0)
    q, v = jnp.asarray(rng.normal(size=(2, 64, 16)), jnp.float32), jnp.asarray(rng.normal(size=(2, 6, 16)), jnp.float32)
    dist, ref = jnp.full((2, 6, 4), 0.25), jnp.asarray(rng.uniform(size=(2, 64, 3)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(2, 64)) > 0.3)
    run = nnx.jit(lambda mod, *a: mod(*a, ((2, 3),)))
    m.eval()
    y_eval = np.asarray(run(m, q, v, dist, ref, mask))
    m.train()
    y_train = np.asarray(run(m, q, v, dist, ref, mask))
    upd_eval, upd_train = y_eval - np.asarray(q), y_train - np.asarray(q)
    vis = np.asarray(mask)
    assert not np.any(upd_eval[~vis])  # invisible: output_proj(0) = its bias, 0 at the official init
    upd_eval, upd_train = upd_eval[vis], upd_train[vis]
    dropped = np.isclose(upd_train, 0.0, atol=1e-7)
    assert 0.03 < dropped.mean() < 0.2
    np.testing.assert_allclose(upd_train[~dropped], upd_eval[~dropped] / 0.9, rtol=1e-4, atol=1e-5)
