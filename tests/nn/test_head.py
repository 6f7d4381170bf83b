"""VoxelAttentionAggregation, VoxDetHead and OccHead: parameter counts, keys, ablation switches, the samplers, and
parity (outputs, intermediates, losses, input and parameter gradients) with the official modules
(``voxel_attention.npz``: grads of sum(y); ``voxdet_head.npz`` / ``voxdet_head_b2.npz`` / ``occ_head.npz``: grads
of the head's total loss, computed here with :mod:`voxdet_jax.losses`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close as _assert_close
from conftest import to_channels_first as _c2t
from conftest import to_channels_last as _t2c
from flax import nnx

from voxdet_jax import losses
from voxdet_jax.nn.head import OccHead, VoxDetHead, VoxelAttentionAggregation
from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.aggregation import official_sampling_grids
from voxdet_jax.ops.sampling import resize
from voxdet_jax.porting.torch_state import (
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)


def _check_param_grads(module, grads, fx, rtol=1e-4, rel_atol=1e-4):
    """``gsd/*`` against ``grads_to_torch``; atol ``rel_atol * max(max|g|, 1e-3 * largest max|g| of the fixture)``.

    The floor is for gradients that are zero in exact arithmetic, where torch stores roundoff: the ``key_norm.bias``
    gradients (a bias shared by all 6 keys shifts every attention logit equally, and the softmax ignores it).
    """
    gsd = grads_to_torch(module, grads)
    want = {k[4:]: v for k, v in fx.items() if k.startswith("gsd/")}
    assert want and set(gsd) == set(want)
    floor = 1e-3 * max(float(np.max(np.abs(v))) for v in want.values())
    for k, v in want.items():
        _assert_close(f"gsd/{k}", gsd[k], v, rtol, rel_atol * max(float(np.max(np.abs(v))), floor))
        if k.endswith("key_norm.bias"):
            assert float(np.max(np.abs(gsd[k]))) < 1e-5 * max(floor, 1.0), k


def _head_from_fixture(fx, conv_impl="xla"):
    kw = fx["meta"]["kwargs"]
    m = VoxDetHead(
        kw["in_channels"][0],
        kw["out_channel"],
        num_inst_layer=kw["num_inst_layer"],
        out_shape=kw["occ_size"],
        options=BuildOptions(num_groups=kw["num_groups"], conv_impl=conv_impl),
        rngs=nnx.Rngs(0),
    )
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    return m


def _head_loss(fx):
    """The fixture's loss_total as a function of the head outputs (ce 3, sem_scal 1, geo_scal 5, ctr 1)."""
    target = jnp.asarray(fx["in/target"])
    x, y, z = target.shape[1:]
    norm = np.array([x, x, y, y, z, z], np.float32)
    gt = jnp.asarray(np.moveaxis(fx["in/gt_offset"], 1, -1).astype(np.float32) / norm)
    cw = jnp.asarray(fx["in/class_weights"])
    weights = losses.LossWeights(ce=3.0, sem_scal=1.0, geo_scal=5.0, reg=1.0)

    def loss(out):
        return losses.voxdet_loss(out, target, gt, cw, weights, fidelity="official")

    return loss


# ---------------------------------------------------------------------------------------------------------------
# structure


def test_released_param_counts_and_keys(official):
    """Spec §4.8: VoxDetHead 710,528, OccHead 222,592 at C = 128; key sets equal to the fixtures'."""
    head = nnx.eval_shape(lambda: VoxDetHead(128, 20, rngs=nnx.Rngs(0)))
    assert count_params(head) == 710_528
    assert count_params(head.refine_conv[0]) == 4 * 16_384 + 4 * 256
    assert count_params(nnx.eval_shape(lambda: OccHead(128, 20, rngs=nnx.Rngs(0)))) == 222_592
    small = nnx.eval_shape(
        lambda: VoxDetHead(
            32, 20, num_inst_layer=2, options=BuildOptions(num_groups=8), out_shape=(32, 32, 8), rngs=nnx.Rngs(0)
        )
    )
    assert set(torch_key_table(small)) == set(state_dict_from_fixture(official("voxdet_head")))
    occ = nnx.eval_shape(
        lambda: OccHead(32, 20, options=BuildOptions(num_groups=8), out_shape=(32, 32, 8), rngs=nnx.Rngs(0))
    )
    assert set(torch_key_table(occ)) == set(state_dict_from_fixture(official("occ_head")))
    vaa = nnx.eval_shape(lambda: VoxelAttentionAggregation(32, options=BuildOptions(num_groups=8), rngs=nnx.Rngs(0)))
    assert set(torch_key_table(vaa)) == set(state_dict_from_fixture(official("voxel_attention")))


def test_ablation_switches():
    no_agg = nnx.eval_shape(lambda: VoxDetHead(128, 20, use_cls_aggregation=False, rngs=nnx.Rngs(0)))
    assert count_params(no_agg) == 710_528 - 266_240
    assert not any(k.startswith("refine_conv") for k in torch_key_table(no_agg))
    no_reg = nnx.eval_shape(
        lambda: VoxDetHead(128, 20, use_reg_branch=False, use_cls_aggregation=False, rngs=nnx.Rngs(0))
    )
    assert count_params(no_reg) == 222_592
    assert count_params(nnx.eval_shape(lambda: VoxDetHead(128, 20, num_inst_layer=2, rngs=nnx.Rngs(0)))) == (
        710_528 - 2 * 66_560
    )
    with pytest.raises(ValueError, match="use_reg_branch"):
        VoxDetHead(16, 4, options=BuildOptions(num_groups=4), use_reg_branch=False, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="sampler"):
        VoxDetHead(16, 4, options=BuildOptions(num_groups=4), sampler="nearest", rngs=nnx.Rngs(0))


def test_errors():
    head = nnx.eval_shape(
        lambda: VoxDetHead(16, 4, options=BuildOptions(num_groups=4), out_shape=(8, 8, 4), rngs=nnx.Rngs(0))
    )
    good = jnp.zeros((1, 4, 4, 2, 16))
    with pytest.raises(ValueError, match="cls_feat"):
        head(jnp.zeros((1, 4, 4, 2, 8)), good)
    with pytest.raises(ValueError, match="box_feat"):
        head(good, jnp.zeros((1, 4, 4, 2, 8)))
    with pytest.raises(ValueError, match="box_feat"):
        head(good, None)
    with pytest.raises(ValueError, match="even"):
        head(jnp.zeros((1, 4, 4, 3, 16)), jnp.zeros((1, 4, 4, 3, 16)))
    with pytest.raises(ValueError, match="sampler"):
        head(good, good, sampler="bilinear")
    vaa = nnx.eval_shape(lambda: VoxelAttentionAggregation(16, options=BuildOptions(num_groups=4), rngs=nnx.Rngs(0)))
    with pytest.raises(ValueError, match="offsets"):
        vaa(good, jnp.zeros((1, 4, 4, 2, 6)))
    occ = nnx.eval_shape(
        lambda: OccHead(16, 4, options=BuildOptions(num_groups=4), out_shape=(8, 8, 4), rngs=nnx.Rngs(0))
    )
    with pytest.raises(ValueError, match="OccHead input x"):
        occ(jnp.zeros((1, 4, 4, 2, 12)))
    with pytest.raises(ValueError, match="out_shape"):
        OccHead(16, 4, options=BuildOptions(num_groups=4), out_shape=(8, 8), rngs=nnx.Rngs(0))


# ---------------------------------------------------------------------------------------------------------------
# parity with the official modules


def _vaa_intermediates(m, x, offsets):
    """VoxelAttentionAggregation step by step, keyed like ``voxel_attention.npz: mid/*`` (torch layouts aside)."""
    from voxdet_jax.ops.aggregation import direction_attention, sample_directions

    b, c = x.shape[0], x.shape[-1]
    f = resize(x, scale_factor=0.5)
    s = sample_directions(f, offsets, sampler="official")
    s_flat = s.reshape(b * 6, *f.shape[1:])
    q = m.query_norm(m.query_conv(f))
    k = m.key_norm(m.key_conv(s_flat))
    v = m.value_norm(m.value_conv(s_flat))
    agg = direction_attention(q, k.reshape(b, 6, *f.shape[1:]), v.reshape(b, 6, *f.shape[1:]))
    out_in = resize(agg, size=x.shape[1:4]) + x
    del c
    return {
        "y": m(x, offsets),
        "key_conv:in": s_flat,
        "query_norm:out": q,
        "key_norm:out": k,
        "value_norm:out": v,
        "out_conv:in": out_in,
        "out_conv:out": m.out_conv(out_in),
    }


def test_vaa_parity_official(official):
    fx = official("voxel_attention")
    kw = fx["meta"]["kwargs"]
    m = VoxelAttentionAggregation(
        kw["in_channels"], options=BuildOptions(num_groups=kw["num_groups"]), rngs=nnx.Rngs(0)
    )
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    x = jnp.asarray(_t2c(fx["in/x"]))
    offsets = jnp.asarray(_t2c(fx["in/offsets"]))
    with jax.default_matmul_precision("highest"):
        mid = nnx.jit(_vaa_intermediates)(m, x, offsets)
        grads, gx, goff = nnx.jit(nnx.grad(lambda mod, x, o: jnp.sum(mod(x, o)), argnums=(0, 1, 2)))(m, x, offsets)
    _assert_close("out/y", _c2t(mid.pop("y")), fx["out/y"], 1e-4, 1e-4)
    for name, v in mid.items():
        _assert_close(name, _c2t(v), fx[f"mid/{name}"], 1e-4, 1e-4)
    _assert_close("mid/grids", official_sampling_grids(offsets), fx["mid/grids"], 1e-6, 1e-6)
    _assert_close(
        "mid/grids_zero_offsets",
        official_sampling_grids(jnp.zeros_like(offsets[:1])),
        fx["mid/grids_zero_offsets"],
        1e-6,
        1e-6,
    )
    _assert_close("grad/x", _c2t(gx), fx["grad/x"], 1e-4, 1e-4)
    # d/d(offsets) goes through grid_sample's coordinate derivative x x size/2 and reaches |g| ~ 122 here. The
    # torch float32 values themselves are off by up to 2.7e-3 from a float64 evaluation of the same formula (ours,
    # float32: 1e-4), so the tolerance is relative to the gradient's scale: 5e-5 * max|g|.
    goff_ref = fx["grad/offsets"]
    _assert_close("grad/offsets", _c2t(goff), goff_ref, 1e-4, 5e-5 * float(np.max(np.abs(goff_ref))))
    _check_param_grads(m, grads, fx)


@pytest.mark.parametrize("conv_impl", ["xla", "winograd"])
@pytest.mark.parametrize("name", ["voxdet_head", "voxdet_head_b2"])
def test_head_parity_official(official, name, conv_impl):
    """Batch 1 (all outputs, grads of every input and parameter) and batch 2 (offsets, losses, grad/reg_feat), with
    the plain 3-D convs and with the Winograd ones (the released-size benchmark's)."""
    fx = official(name)
    m = _head_from_fixture(fx, conv_impl)
    cls_feat = jnp.asarray(_t2c(fx["in/cls_feat"]))
    reg_feat = jnp.asarray(_t2c(fx["in/reg_feat"]))
    loss_fn = _head_loss(fx)

    def total(mod, c, r):
        out = mod(c, r)
        tot, terms = loss_fn(out)
        return tot, (out, terms)

    with jax.default_matmul_precision("highest"):
        (grads, gc, gr), (out, terms) = nnx.jit(nnx.grad(total, argnums=(0, 1, 2), has_aux=True))(m, cls_feat, reg_feat)
    _assert_close("out/output_bbox", _c2t(out["offsets"]), fx["out/output_bbox"], 1e-4, 1e-5)
    if "out/output_voxels" in fx:
        _assert_close("out/output_voxels", _c2t(out["logits"]), fx["out/output_voxels"], 1e-4, 1e-4)
    for k, v in terms.items():
        _assert_close(f"out/{k}", v, fx[f"out/{k}"], 1e-5, 1e-6)
    _assert_close("out/loss_total", sum(terms.values()), fx["out/loss_total"], 1e-5, 1e-6)
    # input gradients of a mean-type loss are small (max ~1e-2): atol relative to their scale
    _assert_close(
        "grad/reg_feat", _c2t(gr), fx["grad/reg_feat"], 1e-4, 1e-4 * float(np.max(np.abs(fx["grad/reg_feat"])))
    )
    if "grad/cls_feat" in fx:
        _assert_close(
            "grad/cls_feat", _c2t(gc), fx["grad/cls_feat"], 1e-4, 1e-4 * float(np.max(np.abs(fx["grad/cls_feat"])))
        )
        _check_param_grads(m, grads, fx)


@pytest.mark.parametrize("conv_impl", ["xla", "winograd"])
def test_occ_head_parity_official(official, conv_impl):
    fx = official("occ_head")
    kw = fx["meta"]["kwargs"]
    m = OccHead(
        kw["in_channels"][0],
        kw["out_channel"],
        out_shape=kw["occ_size"],
        options=BuildOptions(num_groups=8, conv_impl=conv_impl),
        rngs=nnx.Rngs(0),
    )
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    x = jnp.asarray(_t2c(fx["in/x"]))
    target = jnp.asarray(fx["in/target"])
    freq = np.asarray(kw["class_frequencies"], np.float64)
    cw = jnp.asarray((1.0 / np.log(freq + 0.001)).astype(np.float32))
    lw = kw["loss_weight_cfg"]

    def total(mod, x):
        logits = mod(x)
        terms = {
            "loss_voxel_ce": lw["loss_voxel_ce_weight"] * losses.weighted_cross_entropy(logits, target, cw),
            "loss_voxel_sem_scal": lw["loss_voxel_sem_scal_weight"] * losses.sem_scal_loss(logits, target),
            "loss_voxel_geo_scal": lw["loss_voxel_geo_scal_weight"] * losses.geo_scal_loss(logits, target),
        }
        return sum(terms.values()), (logits, terms)

    with jax.default_matmul_precision("highest"):
        (grads, gx), (logits, terms) = nnx.jit(nnx.grad(total, argnums=(0, 1), has_aux=True))(m, x)
    _assert_close("out/output_voxels", _c2t(logits), fx["out/output_voxels"], 1e-4, 1e-4)
    for k, v in terms.items():
        _assert_close(f"out/{k}", v, fx[f"out/{k}"], 1e-5, 1e-6)
    _assert_close("grad/x", _c2t(gx), fx["grad/x"], 1e-4, 1e-4 * float(np.max(np.abs(fx["grad/x"]))))
    _check_param_grads(m, grads, fx)


# ---------------------------------------------------------------------------------------------------------------
# behaviour beyond the fixtures


def _small_head(remat: bool = False, **kw):
    kw = {"num_inst_layer": 2, **kw}
    options = BuildOptions(num_groups=4, remat=remat)
    return VoxDetHead(16, 5, head_channels=8, out_shape=(16, 16, 8), **kw, options=options, rngs=nnx.Rngs(4))


def _feats():
    rng = np.random.default_rng(0)
    return tuple(jnp.asarray(rng.standard_normal((1, 8, 8, 4, 16), dtype=np.float32)) for _ in range(2))


def test_offset_scale_samplers_and_ablations():
    """Call-time offset_scale scales sampling only; the paper sampler differs; ablations skip their layers;
    the classification output depends on the regression branch (no stop_gradient through the grids)."""
    head = _small_head()
    c, r = _feats()
    fwd = nnx.jit(lambda m, c, r, s: m(c, r, offset_scale=s))
    with jax.default_matmul_precision("highest"):
        base = fwd(head, c, r, 1.0)
        half = fwd(head, c, r, 0.5)
        paper = nnx.jit(lambda m, c, r: m(c, r, sampler="paper"))(head, c, r)
        g = nnx.jit(nnx.grad(lambda m, c, r: jnp.sum(m(c, r)["logits"] ** 2), argnums=2))(head, c, r)
    assert base["logits"].shape == (1, 16, 16, 8, 5) and base["offsets"].shape == (1, 4, 4, 2, 6)
    np.testing.assert_array_equal(base["offsets"], half["offsets"])
    assert np.max(np.abs(base["logits"] - half["logits"])) > 1e-4
    np.testing.assert_array_equal(base["offsets"], paper["offsets"])
    assert np.max(np.abs(base["logits"] - paper["logits"])) > 1e-4
    assert np.max(np.abs(g)) > 0  # d(cls output)/d(box_feat) flows through the sampling positions

    no_agg = _small_head(use_cls_aggregation=False)
    out = nnx.jit(lambda m, c, r: m(c, r))(no_agg, c, r)
    want = resize(no_agg.cls_convs[0](c), size=(16, 16, 8))
    np.testing.assert_allclose(out["logits"], want, rtol=1e-5, atol=1e-5)
    assert "offsets" in out
    no_reg = _small_head(use_reg_branch=False, use_cls_aggregation=False)
    out = nnx.jit(lambda m, c: m(c))(no_reg, c)
    assert set(out) == {"logits"}


def test_remat_matches_plain():
    """remat=True changes neither the outputs nor the gradients."""
    c, r = _feats()
    a, b = _small_head(num_inst_layer=1), _small_head(num_inst_layer=1, remat=True)

    def loss(m, c, r):
        out = m(c, r)
        return jnp.sum(out["logits"] ** 2) + jnp.sum(out["offsets"]), out

    step = nnx.jit(nnx.grad(loss, argnums=(0, 1, 2), has_aux=True))
    with jax.default_matmul_precision("highest"):
        (ga, gca, gra), oa = step(a, c, r)
        (gb, gcb, grb), ob = step(b, c, r)
    for k in oa:
        np.testing.assert_allclose(oa[k], ob[k], rtol=1e-5, atol=1e-5)
    for u, v in zip(jax.tree.leaves((ga, gca, gra)), jax.tree.leaves((gb, gcb, grb)), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4 * max(1.0, float(np.max(np.abs(u)))))


# ---------------------------------------------------------------------------------------------------------------
# the paper sampler: a NumPy reference of the whole VoxelAttentionAggregation forward


def _np_gn(x, w, b, groups, eps=1e-5):
    sh = x.shape
    xg = x.reshape(sh[0], -1, groups, sh[-1] // groups).astype(np.float64)
    mean = xg.mean(axis=(1, 3), keepdims=True)
    var = ((xg - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    return ((xg - mean) / np.sqrt(var + eps)).reshape(sh) * w + b


def _np_up2(x, axis):
    """torch trilinear x2 upsampling along one axis (align_corners=False)."""
    n = x.shape[axis]
    src = np.maximum((np.arange(2 * n) + 0.5) / 2 - 0.5, 0.0)
    i0 = np.floor(src).astype(int)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (src - i0).reshape([-1 if a == axis else 1 for a in range(x.ndim)])
    return np.take(x, i0, axis=axis) * (1 - w) + np.take(x, i1, axis=axis) * w


def _np_paper_sample(f, offsets, d):
    """Direction ``d`` (axis d // 2, sign +/-): linear sample of ``f`` at ``idx_a +/- s_d (N_a - 1)``, zeros outside."""
    ax, sign = d // 2, 1.0 if d % 2 == 0 else -1.0
    b, *sizes, c = f.shape
    n = sizes[ax]
    out = np.zeros(f.shape, np.float64)
    for idx in np.ndindex(b, *sizes):
        p = idx[1 + ax] + sign * offsets[idx + (d,)] * (n - 1)
        i0 = int(np.floor(p))
        for i, wt in ((i0, 1.0 - (p - i0)), (i0 + 1, p - i0)):
            if 0 <= i <= n - 1:
                src = list(idx)
                src[1 + ax] = i
                out[idx] += wt * f[tuple(src)]
    return out


def _np_vaa(m, x, offsets, groups):
    p = {k: np.asarray(v[...], np.float64) for k, v in nnx.to_flat_state(nnx.state(m, nnx.Param))}
    w = {name: p[(name, "weight")][0, 0, 0] for name in ("query_conv", "key_conv", "value_conv", "out_conv")}
    gn = {
        name: (p[(name, "weight")], p[(name, "bias")]) for name in ("query_norm", "key_norm", "value_norm", "out_norm")
    }
    b, nx, ny, nz, c = x.shape
    f = x.reshape(b, nx // 2, 2, ny // 2, 2, nz // 2, 2, c).mean(axis=(2, 4, 6))
    q = _np_gn(f @ w["query_conv"], *gn["query_norm"], groups)
    ks, vs = [], []
    for d in range(6):
        s = _np_paper_sample(f, offsets, d)
        ks.append(_np_gn(s @ w["key_conv"], *gn["key_norm"], groups))  # statistics per (sample, direction)
        vs.append(_np_gn(s @ w["value_conv"], *gn["value_norm"], groups))
    k, v = np.stack(ks, 1), np.stack(vs, 1)
    logits = np.einsum("bxyzc,bdxyzc->bdxyz", q, k) / np.sqrt(c)
    a = np.exp(logits - logits.max(1, keepdims=True))
    a /= a.sum(1, keepdims=True)
    agg = np.einsum("bdxyz,bdxyzc->bxyzc", a, v)
    up = _np_up2(_np_up2(_np_up2(agg, 1), 2), 3)
    return _np_gn((up + x) @ w["out_conv"], *gn["out_norm"], groups)


def test_vaa_paper_sampler_numpy():
    """sampler='paper' (each direction along its own axis) matches a NumPy reference and differs from 'official'."""
    m = VoxelAttentionAggregation(8, options=BuildOptions(num_groups=2), rngs=nnx.Rngs(2))
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((2, 8, 6, 4, 8), dtype=np.float32))
    offsets = jnp.asarray(1.0 / (1.0 + np.exp(-1.5 * rng.standard_normal((2, 4, 3, 2, 6), dtype=np.float32))))
    with jax.default_matmul_precision("highest"):
        fwd = nnx.jit(lambda mod, x, o, sampler: mod(x, o, sampler=sampler), static_argnums=3)
        paper, official_out = fwd(m, x, offsets, "paper"), fwd(m, x, offsets, "official")
    want = _np_vaa(m, np.asarray(x, np.float64), np.asarray(offsets, np.float64), 2)
    _assert_close("paper VAA vs NumPy", paper, want, 1e-4, 1e-4)
    assert np.max(np.abs(np.asarray(paper) - np.asarray(official_out))) > 1e-2
