"""Offset-guided aggregation ops: official fixtures (grids, sampled keys, and a full VoxelAttentionAggregation
forward/backward rebuilt from the ops), the ``paper`` sampler vs a NumPy loop, gather vs matrix impls, errors."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import torch_or_skip

from voxdet_jax.ops.aggregation import (
    DIRECTIONS,
    OFFICIAL_IMPLS,
    direction_attention,
    official_sampling_grids,
    sample_directions,
)
from voxdet_jax.ops.sampling import resize

RTOL, ATOL = 1e-4, 1e-5
# jit-compiled entry points (eager dispatch of many small ops is slow on a loaded CPU)
sample_jit = jax.jit(sample_directions, static_argnames=("sampler", "impl"))
attention_jit = jax.jit(direction_attention)


@pytest.fixture(autouse=True)
def _highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


def cl(a):
    return np.moveaxis(np.asarray(a), 1, -1)


def cf(a):
    return np.moveaxis(np.asarray(a), -1, 1)


# --------------------------------------------------------------------------------------------------------------
# NumPy references
# --------------------------------------------------------------------------------------------------------------


def np_paper_sampler(features, offsets):
    """Loop over every voxel and direction: move along the direction's own axis by s * (N - 1) voxels."""
    f = np.asarray(features, np.float64)
    s = np.asarray(offsets, np.float64)
    b, nx, ny, nz, c = f.shape
    sizes = (nx, ny, nz)
    out = np.zeros((b, 6, nx, ny, nz, c))
    for bi, i, j, k in np.ndindex(b, nx, ny, nz):
        for d in range(6):
            ax, sign = d // 2, 1 if d % 2 == 0 else -1
            pos = [i, j, k][ax] + sign * s[bi, i, j, k, d] * (sizes[ax] - 1)
            p0 = math.floor(pos)
            frac = pos - p0
            for p, w in ((p0, 1 - frac), (p0 + 1, frac)):
                if 0 <= p < sizes[ax]:
                    idx = [i, j, k]
                    idx[ax] = p
                    out[bi, d, i, j, k] += w * f[(bi, *idx)]
    return out


def np_group_norm(x, weight, bias, groups, eps=1e-5):
    """Channel-last GroupNorm over (spatial, channels-in-group) per leading sample."""
    n, c = x.shape[0], x.shape[-1]
    xr = x.reshape(n, -1, groups, c // groups)
    mean = xr.mean(axis=(1, 3), keepdims=True)
    var = ((xr - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    return ((xr - mean) / jnp.sqrt(var + eps)).reshape(x.shape) * weight + bias


# --------------------------------------------------------------------------------------------------------------
# official fixtures
# --------------------------------------------------------------------------------------------------------------


def test_official_grids_match_generate_grid(official):
    fx = official("voxel_attention")
    grids = jax.jit(official_sampling_grids)(cl(fx["in/offsets"]))
    assert grids.shape == fx["mid/grids"].shape
    np.testing.assert_allclose(np.asarray(grids), fx["mid/grids"], rtol=1e-6, atol=1e-6)
    zero = jax.jit(official_sampling_grids)(np.zeros((1, 4, 4, 2, 6), np.float32))
    np.testing.assert_allclose(np.asarray(zero), fx["mid/grids_zero_offsets"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("impl", OFFICIAL_IMPLS)
def test_official_sampler_matches_key_conv_input(official, impl):
    fx = official("voxel_attention")
    x, off = cl(fx["in/x"]), cl(fx["in/offsets"])
    s = jax.jit(lambda x, o: sample_directions(resize(x, scale_factor=0.5), o, sampler="official", impl=impl))(x, off)
    b = x.shape[0]
    ref = fx["mid/key_conv:in"].reshape(b, 6, *fx["mid/key_conv:in"].shape[1:])  # index b * 6 + d
    np.testing.assert_allclose(np.moveaxis(np.asarray(s), -1, 2), ref, rtol=RTOL, atol=ATOL)


def _vaa_forward(params, x, offsets, groups):
    """VoxelAttentionAggregation (spec §1.6) assembled from the ops, params in torch layout."""

    def conv1(name, a):
        return jnp.einsum("...i,oi->...o", a, params[f"sd/{name}.weight"][:, :, 0, 0, 0])

    def gn(name, a):
        return np_group_norm(a, params[f"sd/{name}.weight"], params[f"sd/{name}.bias"], groups)

    b = x.shape[0]
    f = resize(x, scale_factor=0.5, mode="trilinear")
    q = gn("query_norm", conv1("query_conv", f))
    s = sample_directions(f, offsets, sampler="official")  # (B, 6, ...)
    flat = s.reshape(b * 6, *s.shape[2:])
    k = gn("key_norm", conv1("key_conv", flat)).reshape(s.shape)
    v = gn("value_norm", conv1("value_conv", flat)).reshape(s.shape)
    agg = direction_attention(q, k, v)
    mid = resize(agg, size=x.shape[1:4], mode="trilinear") + x
    return gn("out_norm", conv1("out_conv", mid)), (q, k, mid)


def _vaa_fwd_bwd(fx, dtype):
    groups = fx["meta"]["kwargs"]["num_groups"]
    params = {k: jnp.asarray(v.astype(dtype)) for k, v in fx.items() if k.startswith("sd/")}
    x, off = cl(fx["in/x"]).astype(dtype), cl(fx["in/offsets"]).astype(dtype)

    @jax.jit
    def fwd_bwd(x, off):
        (y, aux), vjp = jax.vjp(lambda a, o: _vaa_forward(params, a, o, groups), x, off)
        gx, goff = vjp((jnp.ones_like(y), jax.tree.map(jnp.zeros_like, aux)))  # d sum(y)
        return y, aux, gx, goff

    return fwd_bwd(x, off)


def test_full_voxel_attention_forward_and_gradients_match_official(official):
    """The whole released module rebuilt from these ops: output, intermediates, d/dx and d/doffsets.

    d sum(y)/d offsets is cancellation-dominated (the sum of a GroupNorm output) and large (max |g| ~ 122): torch's
    own float32 value is ~2e-4 from the float64 truth, so the float32 comparison uses atol = 5e-5 * max |g|; the
    float64 test below pins it down further.
    """
    fx = official("voxel_attention")
    y, (q, k, mid), gx, goff = _vaa_fwd_bwd(fx, np.float32)
    b = fx["in/x"].shape[0]
    np.testing.assert_allclose(cf(q), fx["mid/query_norm:out"], rtol=RTOL, atol=ATOL)
    k_torch = np.moveaxis(np.asarray(k), -1, 2).reshape(b * 6, k.shape[-1], *k.shape[2:5])
    np.testing.assert_allclose(k_torch, fx["mid/key_norm:out"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(mid), fx["mid/out_conv:in"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(y), fx["out/y"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(gx), fx["grad/x"], rtol=RTOL, atol=1e-4)
    ref = fx["grad/offsets"]
    np.testing.assert_allclose(cf(goff), ref, rtol=0, atol=5e-5 * np.abs(ref).max())


def test_full_voxel_attention_offset_gradient_float64(official):
    """In float64 the offsets gradient sits within torch's float32 noise (observed 1.9e-4 at max |g| ~ 122)."""
    fx = official("voxel_attention")
    with jax.enable_x64(True):
        _, _, gx, goff = _vaa_fwd_bwd(fx, np.float64)
        assert goff.dtype == jnp.float64
    ref = fx["grad/offsets"]
    np.testing.assert_allclose(cf(goff), ref, rtol=0, atol=5e-6 * np.abs(ref).max())
    np.testing.assert_allclose(cf(gx), fx["grad/x"], rtol=0, atol=1e-5)


# --------------------------------------------------------------------------------------------------------------
# official grid semantics (spec §11.1)
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("impl", OFFICIAL_IMPLS)
def test_official_sampler_axis_swap_quirk(impl):
    """Zero offsets: voxel (i, j, k) samples (X, Y, Z) = (X*k/(Z-1) - .5, Y*j/(Y-1) - .5, Z*i/(X-1) - .5)."""
    rng = np.random.default_rng(0)
    nx, ny, nz = 5, 4, 3
    f = rng.standard_normal((1, nx, ny, nz, 2)).astype(np.float32)
    s = np.asarray(sample_jit(f, np.zeros((1, nx, ny, nz, 6), np.float32), impl=impl))
    # zero offsets: every direction samples the same place (bit-identical for the one 8-tap gather; the separable
    # impl factors each axis group in its own order, so only up to float32 rounding)
    tol = dict(atol=0) if impl == "grid_sample" else dict(rtol=1e-5, atol=1e-7)
    for d in range(6):
        np.testing.assert_allclose(s[:, d], s[:, 0], **tol)
    # (i, j, k) = (4, 3, 2) samples X = 5*2/2 - .5 = 4.5 (half outside), Y = 4*3/3 - .5 = 3.5, Z = 3*4/4 - .5 = 2.5
    want = 0.5 * 0.5 * 0.5 * f[0, 4, 3, 2]
    np.testing.assert_allclose(s[0, 0, 4, 3, 2], want, rtol=1e-5, atol=1e-6)
    # (0, 0, 0) samples (-.5, -.5, -.5): only the corner (0, 0, 0) is inside, weight 1/8
    np.testing.assert_allclose(s[0, 0, 0, 0, 0], f[0, 0, 0, 0] / 8, rtol=1e-5, atol=1e-6)


def test_official_grids_clamp_and_order():
    off = np.zeros((1, 3, 4, 5, 6), np.float32)
    off[..., 0] = 1.0  # x+ by the full axis: clamped to X - 1
    off[..., 3] = 0.5  # y- by half the axis
    g = np.asarray(jax.jit(official_sampling_grids)(off))
    np.testing.assert_allclose(g[0, ..., 0], 1.0)  # x+ grid, x component all at the last voxel
    jj = np.arange(4)[None, None, :, None]
    want_y = np.clip(jj - 0.5 * 3, 0, 3) * 2 / 3 - 1
    np.testing.assert_allclose(g[3, ..., 1], np.broadcast_to(want_y, (1, 3, 4, 5)), atol=1e-6)
    kk = np.arange(5)[None, None, None, :]
    np.testing.assert_allclose(g[3, ..., 2], np.broadcast_to(2 * kk / 4 - 1, (1, 3, 4, 5)), atol=1e-6)


@pytest.mark.parametrize(
    "shape,lo,hi",
    [
        ((1, 6, 5, 4, 3), 0.0, 1.0),
        ((2, 4, 7, 2, 5), -0.3, 1.3),
        ((1, 8, 8, 4, 16), 0.0, 1.0),
        ((3, 2, 3, 5, 2), 0.0, 1.0),
    ],
)
def test_official_separable_matches_grid_sample_with_gradients(shape, lo, hi):
    """The factorised official sampler is grid_sample on the released grids: values, d/dfeatures, d/doffsets
    (batch > 1, odd and unequal axes, offsets beyond [0, 1] that the grids clamp)."""
    rng = np.random.default_rng(7)
    f = rng.standard_normal(shape).astype(np.float32)
    off = rng.uniform(lo, hi, shape[:4] + (6,)).astype(np.float32)
    ct = rng.standard_normal((shape[0], 6) + shape[1:]).astype(np.float32)

    def run(impl):
        def loss(f, o):
            return (sample_directions(f, o, sampler="official", impl=impl) * ct).sum()

        out = jax.jit(lambda f, o: sample_directions(f, o, sampler="official", impl=impl))(f, off)
        return out, jax.jit(jax.grad(loss, argnums=(0, 1)))(f, off)

    (sa, (gfa, goa)), (sb, (gfb, gob)) = run("grid_sample"), run("separable")
    # atol: each float32 implementation is up to 1.8e-6 off a float64 evaluation of these cases (either LLVM
    # optimisation level), so 1e-6 between the two held by the luck of the rounding
    np.testing.assert_allclose(np.asarray(sb), np.asarray(sa), rtol=1e-5, atol=4e-6)
    np.testing.assert_allclose(np.asarray(gfb), np.asarray(gfa), rtol=1e-5, atol=1e-5)
    scale = float(np.abs(np.asarray(goa)).max())
    np.testing.assert_allclose(np.asarray(gob), np.asarray(goa), rtol=1e-4, atol=1e-5 * scale)
    assert np.abs(np.asarray(goa)).max() > 0  # the offsets gradient is exercised, not all clamped away


# --------------------------------------------------------------------------------------------------------------
# paper sampler
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("impl", ["gather", "matrix"])
def test_paper_sampler_matches_numpy_loop(impl):
    rng = np.random.default_rng(1)
    f = rng.standard_normal((2, 5, 4, 3, 3)).astype(np.float32)
    off = rng.uniform(0, 1, (2, 5, 4, 3, 6)).astype(np.float32)
    s = jax.jit(lambda f, o: sample_directions(f, o, sampler="paper", impl=impl))(f, off)
    np.testing.assert_allclose(np.asarray(s), np_paper_sampler(f, off), rtol=1e-5, atol=1e-6)


def test_paper_impls_agree_with_gradients():
    rng = np.random.default_rng(2)
    f = rng.standard_normal((1, 6, 5, 4, 3)).astype(np.float32)
    off = rng.uniform(0, 1, (1, 6, 5, 4, 6)).astype(np.float32)
    ct = rng.standard_normal((1, 6, 6, 5, 4, 3)).astype(np.float32)

    def run(impl):
        def loss(f, o):
            return (sample_directions(f, o, sampler="paper", impl=impl) * ct).sum()

        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(f, off)

    (va, (gfa, goa)), (vb, (gfb, gob)) = run("gather"), run("matrix")
    np.testing.assert_allclose(va, vb, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(gfa), np.asarray(gfb), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(goa), np.asarray(gob), rtol=1e-5, atol=1e-5)
    # and the offsets gradient is the finite difference of the NumPy loop (away from integer positions)
    eps = 1e-3
    d = np.zeros_like(off)
    d[0, 2, 1, 1, 1] = eps  # direction x-
    fd = ((np_paper_sampler(f, off + d) - np_paper_sampler(f, off - d)) * ct).sum() / (2 * eps)
    np.testing.assert_allclose(goa[0, 2, 1, 1, 1], fd, rtol=1e-2, atol=1e-3)


def test_paper_sampler_edge_cases():
    rng = np.random.default_rng(3)
    nx, ny, nz = 4, 3, 5
    f = rng.standard_normal((1, nx, ny, nz, 2)).astype(np.float32)
    for impl in ("gather", "matrix"):
        # zero offsets: every direction returns the voxel itself
        s0 = np.asarray(sample_jit(f, np.zeros((1, nx, ny, nz, 6), np.float32), sampler="paper", impl=impl))
        for d in range(6):
            np.testing.assert_allclose(s0[:, d], f, rtol=0, atol=1e-6)
        # full offsets: x+ lands at i + X - 1, inside only for i = 0 (-> the last voxel), zeros elsewhere
        s1 = np.asarray(sample_jit(f, np.ones((1, nx, ny, nz, 6), np.float32), sampler="paper", impl=impl))
        np.testing.assert_allclose(s1[0, 0, 0], f[0, nx - 1], atol=1e-6)
        np.testing.assert_array_equal(s1[0, 0, 1:], 0.0)
        np.testing.assert_allclose(s1[0, 5, :, :, nz - 1], f[0, :, :, 0], atol=1e-6)  # z- from the top
        np.testing.assert_array_equal(s1[0, 5, :, :, : nz - 1], 0.0)
        # integer distances: exact shifts along the axis (y+ by 1 voxel: s = 1 / (Y - 1))
        off = np.zeros((1, nx, ny, nz, 6), np.float32)
        off[..., 2] = 1.0 / (ny - 1)
        s2 = np.asarray(sample_jit(f, off, sampler="paper", impl=impl))
        np.testing.assert_allclose(s2[0, 2, :, : ny - 1], f[0, :, 1:], atol=1e-6)
        np.testing.assert_array_equal(s2[0, 2, :, ny - 1], 0.0)


def test_paper_sampler_size_one_axis():
    rng = np.random.default_rng(4)
    f = rng.standard_normal((1, 3, 1, 2, 2)).astype(np.float32)
    off = rng.uniform(0, 1, (1, 3, 1, 2, 6)).astype(np.float32)
    for impl in ("gather", "matrix"):
        s = sample_jit(f, off, sampler="paper", impl=impl)
        np.testing.assert_allclose(np.asarray(s), np_paper_sampler(f, off), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "sampler,impl", [("official", "separable"), ("official", "grid_sample"), ("paper", "gather"), ("paper", "matrix")]
)
def test_bfloat16_features_keep_float32_positions(sampler, impl):
    rng = np.random.default_rng(6)
    f = rng.standard_normal((1, 6, 5, 4, 8)).astype(np.float32)
    off = rng.uniform(0, 1, (1, 6, 5, 4, 6)).astype(np.float32)
    s32 = sample_jit(f, off, sampler=sampler, impl=impl)
    s16 = sample_jit(jnp.asarray(f, jnp.bfloat16), off, sampler=sampler, impl=impl)
    assert s16.dtype == jnp.bfloat16
    # only the bfloat16 rounding of features/weights, not a quarter-voxel position error
    np.testing.assert_allclose(np.asarray(s16, np.float32), np.asarray(s32), rtol=0.05, atol=0.05)


# --------------------------------------------------------------------------------------------------------------
# direction attention
# --------------------------------------------------------------------------------------------------------------


def test_direction_attention_numpy_and_torch():
    rng = np.random.default_rng(5)
    q = rng.standard_normal((2, 3, 2, 2, 8)).astype(np.float32)
    k = rng.standard_normal((2, 6, 3, 2, 2, 8)).astype(np.float32)
    v = rng.standard_normal((2, 6, 3, 2, 2, 5)).astype(np.float32)
    out = np.asarray(attention_jit(q, k, v))
    logits = np.einsum("bxyzc,bdxyzc->bdxyz", q.astype(np.float64), k) / np.sqrt(8)
    a = np.exp(logits - logits.max(1, keepdims=True))
    a /= a.sum(1, keepdims=True)
    np.testing.assert_allclose(out, np.einsum("bdxyz,bdxyzc->bxyzc", a, v), rtol=1e-5, atol=1e-6)
    torch = torch_or_skip()
    qt, kt, vt = (torch.from_numpy(np.moveaxis(t, -1, 1 if t.ndim == 5 else 2).copy()) for t in (q, k, v))
    at = torch.softmax((qt.unsqueeze(1) * kt).sum(2) / math.sqrt(8), dim=1)
    yt = (at.unsqueeze(2) * vt).sum(1)
    np.testing.assert_allclose(cf(out), yt.numpy(), rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------------------------


def test_errors():
    f = np.zeros((1, 4, 4, 2, 3), np.float32)
    o = np.zeros((1, 4, 4, 2, 6), np.float32)
    assert len(DIRECTIONS) == 6
    with pytest.raises(ValueError, match="offsets must be"):
        official_sampling_grids(np.zeros((1, 4, 4, 2, 3), np.float32))
    with pytest.raises(ValueError, match="offsets must be"):
        official_sampling_grids(np.zeros((4, 4, 2, 6), np.float32))
    with pytest.raises(ValueError, match="floating"):
        official_sampling_grids(np.zeros((1, 4, 4, 2, 6), np.int32))
    with pytest.raises(ValueError, match=">= 2"):
        official_sampling_grids(np.zeros((1, 4, 1, 2, 6), np.float32))
    with pytest.raises(ValueError, match="features must be"):
        sample_directions(f[0], o)
    with pytest.raises(ValueError, match="must match features"):
        sample_directions(f, np.zeros((2, 4, 4, 2, 6), np.float32))
    with pytest.raises(ValueError, match="must match features"):
        sample_directions(f, np.zeros((1, 4, 4, 3, 6), np.float32))
    with pytest.raises(ValueError, match="sampler must be"):
        sample_directions(f, o, sampler="nearest")
    with pytest.raises(ValueError, match="impl must be"):
        sample_directions(f, o, sampler="paper", impl="scatter")
    with pytest.raises(ValueError, match="impl must be one of .* for sampler='official'"):
        sample_directions(f, o, impl="gather")
    with pytest.raises(ValueError, match="impl must be one of .* for sampler='paper'"):
        sample_directions(f, o, sampler="paper", impl="separable")
    with pytest.raises(ValueError, match=">= 2"):
        sample_directions(np.zeros((1, 4, 1, 2, 3), np.float32), np.zeros((1, 4, 1, 2, 6), np.float32))
    with pytest.raises(ValueError, match="features must be floating"):
        sample_directions(f.astype(np.int32), o)
    q = np.zeros((1, 4, 4, 2, 3), np.float32)
    with pytest.raises(ValueError, match="keys must be"):
        direction_attention(q, np.zeros((1, 6, 4, 4, 2, 4), np.float32), np.zeros((1, 6, 4, 4, 2, 3), np.float32))
    with pytest.raises(ValueError, match="values must be"):
        direction_attention(q, np.zeros((1, 6, 4, 4, 2, 3), np.float32), np.zeros((1, 5, 4, 4, 2, 3), np.float32))
    with pytest.raises(ValueError, match="query must be"):
        direction_attention(q[0], np.zeros((1, 6, 4, 4, 2, 3), np.float32), np.zeros((1, 6, 4, 4, 2, 3)))
