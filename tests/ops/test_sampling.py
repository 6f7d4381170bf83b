"""grid_sample / resize: official fixtures, live torch parity, NumPy references, edge cases, errors."""

from __future__ import annotations

import functools
import itertools
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import torch_or_skip

from voxdet_jax.ops.sampling import gather_combine, grid_sample, resize

RTOL, ATOL, ATOL_GRID_GRAD = 1e-4, 1e-5, 1e-4


@pytest.fixture(autouse=True)
def _highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


def sample_and_grads(x, grid, w=None, **kw):
    """One jit-compiled call: (grid_sample(x, grid), d sum(w * y)/dx, d sum(w * y)/dgrid); compiled once per case."""

    def f(x, grid, w):
        y, vjp = jax.vjp(lambda a, b: grid_sample(a, b, **kw), x, grid)
        return (y, *vjp(jnp.ones_like(y) if w is None else w))

    return jax.jit(f)(x, grid, w)


def resize_and_grad(x, w=None, **kw):
    """One jit-compiled call: (resize(x), d sum(w * y)/dx)."""

    def f(x, w):
        y, vjp = jax.vjp(lambda a: resize(a, **kw), x)
        return y, vjp(jnp.ones_like(y) if w is None else w)[0]

    return jax.jit(f)(x, w)


def cl(a):
    """torch (N, C, *spatial) -> channel-last."""
    return np.moveaxis(np.asarray(a), 1, -1)


def cf(a):
    """channel-last -> torch (N, C, *spatial)."""
    return np.moveaxis(np.asarray(a), -1, 1)


# --------------------------------------------------------------------------------------------------------------
# NumPy references (slow, obviously correct)
# --------------------------------------------------------------------------------------------------------------


def np_unnormalize(g, size, align_corners):
    return (g + 1) / 2 * (size - 1) if align_corners else ((g + 1) * size - 1) / 2


def np_grid_sample(x, grid, mode="bilinear", align_corners=False):
    """Zeros padding, loops over every output point; x (B, *sp, C), grid (B, *out, nd)."""
    x = np.asarray(x, np.float64)
    grid = np.asarray(grid, np.float64)
    b, sp, c = x.shape[0], x.shape[1:-1], x.shape[-1]
    nd = len(sp)
    out = np.zeros(grid.shape[:-1] + (c,))
    for bi in range(b):
        for o in np.ndindex(*grid.shape[1:-1]):
            g = grid[(bi, *o)]
            pos = [np_unnormalize(g[nd - 1 - a], sp[a], align_corners) for a in range(nd)]
            if mode == "nearest":
                i = [int(np.rint(p)) for p in pos]
                if all(0 <= i[a] < sp[a] for a in range(nd)):
                    out[(bi, *o)] = x[(bi, *i)]
                continue
            for corner in itertools.product((0, 1), repeat=nd):
                w, idx = 1.0, []
                for a in range(nd):
                    i0 = int(np.floor(pos[a]))
                    f = pos[a] - i0
                    w *= f if corner[a] else 1 - f
                    idx.append(i0 + corner[a])
                if all(0 <= idx[a] < sp[a] for a in range(nd)):
                    out[(bi, *o)] += w * x[(bi, *idx)]
    return out


def np_avg_pool2(x):
    b, *sp, c = x.shape
    shape = [b]
    for s in sp:
        shape += [s // 2, 2]
    return x.reshape(*shape, c).mean(axis=tuple(range(2, 2 * len(sp) + 1, 2)))


# --------------------------------------------------------------------------------------------------------------
# official fixtures
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case,align_corners", [("ac0", False), ("ac1", True)])
def test_grid_sample_matches_official_fixture(official, case, align_corners):
    fx = official("grid_sample_3d")
    x, grid = cl(fx["in/input"]), fx["in/grid"]

    y, gx, gg = sample_and_grads(x, grid, mode="bilinear", padding_mode="zeros", align_corners=align_corners)
    np.testing.assert_allclose(cf(y), fx[f"{case}/out/y"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(gx), fx[f"{case}/grad/input"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(np.asarray(gg), fx[f"{case}/grad/grid"], rtol=RTOL, atol=ATOL_GRID_GRAD)


@pytest.mark.parametrize("case", ["down_sf0.5", "down_size332", "up_size2x", "up_sf2"])
def test_resize_trilinear_matches_official_fixture(official, case):
    fx = official("interpolate_trilinear")
    meta = fx["meta"][case]
    kw = {"size": meta.get("size"), "scale_factor": meta.get("scale_factor")}
    x = cl(fx["in/x"])

    y, gx = resize_and_grad(x, None, mode="trilinear", **kw)
    assert cf(y).shape == tuple(meta["out_shape"])
    np.testing.assert_allclose(cf(y), fx[f"out/{case}"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(gx), fx[f"grad/{case}"], rtol=RTOL, atol=ATOL)


def test_resize_given_scale_differs_from_size_as_in_torch(official):
    """7->3 and 5->2: scale_factor=0.5 maps src = 2 dst + .5, size=(3,3,2) uses in/out: both as the fixture."""
    fx = official("interpolate_trilinear")
    x = cl(fx["in/x"])
    a = np.asarray(resize(x, scale_factor=0.5))
    b = np.asarray(resize(x, size=(3, 3, 2)))
    assert np.abs(a - b).max() > 1e-3
    # scale_factor=0.5 is the exact pair mean of the first 2*out entries along every axis.
    np.testing.assert_allclose(a, np_avg_pool2(x[:, :6, :6, :4]), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("lab,case", [("label", "label_nearest0.25"), ("label_odd", "label_odd_nearest0.25")])
def test_resize_nearest_labels_match_official_fixture(official, lab, case):
    fx = official("interpolate_trilinear")
    y = resize(fx[f"in/{lab}"][..., None], scale_factor=0.25, mode="nearest")
    assert y.dtype == jnp.int32
    np.testing.assert_array_equal(cf(y), fx[f"out/{case}"])


def test_resize_nearest_offsets_match_official_fixture(official):
    fx = official("interpolate_trilinear")
    y = resize(cl(fx["out/gt_offset_norm"]), scale_factor=0.25, mode="nearest")
    np.testing.assert_array_equal(cf(y), fx["out/gt_offset_nearest0.25"])


# --------------------------------------------------------------------------------------------------------------
# live torch parity
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("nd", [2, 3])
@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
@pytest.mark.parametrize("padding_mode", ["zeros", "border", "reflection"])
@pytest.mark.parametrize("align_corners", [False, True])
def test_grid_sample_live_torch(nd, mode, padding_mode, align_corners):
    torch = torch_or_skip()
    seed = zlib.crc32(repr((nd, mode, padding_mode, align_corners)).encode())
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    sp = tuple(int(v) for v in rng.integers(1, 7, size=nd))
    osp = tuple(int(v) for v in rng.integers(1, 6, size=nd))
    xt = torch.randn(2, 3, *sp, generator=gen).requires_grad_(True)
    gt = (torch.rand(2, *osp, nd, generator=gen) * 3.0 - 1.5).requires_grad_(True)
    yt = torch.nn.functional.grid_sample(xt, gt, mode=mode, padding_mode=padding_mode, align_corners=align_corners)
    wt = torch.randn(yt.shape, generator=gen)
    (yt * wt).sum().backward()

    kw = {"mode": mode, "padding_mode": padding_mode, "align_corners": align_corners}
    x, g, w = cl(xt.detach().numpy()), gt.detach().numpy(), cl(wt.numpy())
    y, gx, gg = sample_and_grads(x, g, w, **kw)
    np.testing.assert_allclose(cf(y), yt.detach().numpy(), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(gx), xt.grad.numpy(), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(np.asarray(gg), gt.grad.numpy(), rtol=RTOL, atol=ATOL_GRID_GRAD)


def _resize_cases():
    rng = np.random.default_rng(7)
    cases = []
    factors = [0.5, 0.25, 1 / 3, 0.7, 1.0, 1.5, 2.0, 2.5, 3.0]
    while len(cases) < 24:
        nd = int(rng.integers(1, 4))
        sp = tuple(int(v) for v in rng.integers(1, 9, size=nd))
        mode = ("linear", "nearest")[len(cases) % 2]
        if len(cases) % 4 < 2:
            sf = tuple(float(v) for v in rng.choice(factors, size=nd))
            if any(int(np.floor(s * f)) < 1 for s, f in zip(sp, sf, strict=True)):
                continue
            kw = {"scale_factor": sf}
        else:
            kw = {"size": tuple(int(v) for v in rng.integers(1, 12, size=nd))}
        cases.append((sp, mode, kw))
    return cases


@pytest.mark.parametrize("sp,mode,kw", _resize_cases())
def test_resize_live_torch(sp, mode, kw):
    assert_resize_matches_torch(sp, mode, kw)


def assert_resize_matches_torch(sp, mode, kw):
    """``resize`` vs ``torch.nn.functional.interpolate`` on random (2, 3, *sp) input: values and gradients."""
    torch = torch_or_skip()
    gen = torch.Generator().manual_seed(len(sp) * 100 + sum(sp))
    nd = len(sp)
    tmode = {1: "linear", 2: "bilinear", 3: "trilinear"}[nd] if mode == "linear" else "nearest"
    xt = torch.randn(2, 3, *sp, generator=gen).requires_grad_(True)
    extra = {} if mode == "nearest" else {"align_corners": False}
    yt = torch.nn.functional.interpolate(xt, mode=tmode, **kw, **extra)
    wt = torch.randn(yt.shape, generator=gen)
    (yt * wt).sum().backward()
    x, w = cl(xt.detach().numpy()), cl(wt.numpy())
    y, gx = resize_and_grad(x, w, mode=mode, **kw)
    np.testing.assert_allclose(cf(y), yt.detach().numpy(), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(cf(gx), xt.grad.numpy(), rtol=RTOL, atol=ATOL)


def _edge_resize_cases():
    """Odd sizes x scale factors whose output size is the input size or twice it (torch's copy / shift rules)."""
    cases = []
    for nd in (1, 2, 3):
        for n, s in ((5, 1.1), (3, 1.3), (5, 2.1), (3, 2.2), (7, 0.99), (5, 1.0), (4, 2.0), (5, 1.9)):
            for mode in ("linear", "nearest"):
                sp = (n,) + (3,) * (nd - 1)
                cases.append((sp, mode, {"scale_factor": (s,) + (1.6,) * (nd - 1)}))
    return cases


@pytest.mark.parametrize("sp,mode,kw", _edge_resize_cases())
def test_resize_edge_scale_factors_live_torch(sp, mode, kw):
    """torch copies a linear axis whose size does not change, and its nearest kernels use different index rules
    in the 1-D/3-D forward than in the 2-D forward and the backward: values and gradients match it anyway."""
    assert_resize_matches_torch(sp, mode, kw)


def test_resize_head_shapes_live_torch():
    """The head's resizes: x0.5 (= avg pool) and the upsampling back, channel count > 1, batch 2."""
    torch = torch_or_skip()
    gen = torch.Generator().manual_seed(3)
    xt = torch.randn(2, 4, 8, 10, 6, generator=gen)
    x = cl(xt.numpy())
    down = torch.nn.functional.interpolate(xt, scale_factor=0.5, mode="trilinear", align_corners=False)
    np.testing.assert_allclose(cf(resize(x, scale_factor=0.5, mode="trilinear")), down.numpy(), atol=1e-6)
    np.testing.assert_allclose(cf(np_avg_pool2(x)), down.numpy(), atol=1e-6)
    up = torch.nn.functional.interpolate(down, size=(8, 10, 6), mode="trilinear", align_corners=False)
    np.testing.assert_allclose(cf(resize(cl(down.numpy()), size=(8, 10, 6))), up.numpy(), atol=1e-6)


# --------------------------------------------------------------------------------------------------------------
# NumPy references and edge cases
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("nd", [2, 3])
@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
@pytest.mark.parametrize("align_corners", [False, True])
def test_grid_sample_numpy_reference(nd, mode, align_corners):
    rng = np.random.default_rng(nd * 10 + align_corners)
    sp = (4, 3, 5)[:nd]
    x = rng.standard_normal((2, *sp, 3)).astype(np.float32)
    grid = rng.uniform(-1.3, 1.3, (2, *(3, 2, 4)[:nd], nd)).astype(np.float32)
    y = jax.jit(lambda a, b: grid_sample(a, b, mode=mode, align_corners=align_corners))(x, grid)
    np.testing.assert_allclose(np.asarray(y), np_grid_sample(x, grid, mode, align_corners), rtol=1e-5, atol=1e-6)


def test_grid_sample_all_outside_is_zero_with_zero_gradients():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 4, 5, 3, 2)).astype(np.float32)
    grid = rng.uniform(1.5, 3.0, (1, 2, 3, 4, 3)).astype(np.float32) * rng.choice([-1, 1], (1, 2, 3, 4, 3))
    for ac in (False, True):
        y, gx, gg = sample_and_grads(x, grid, align_corners=ac)
        np.testing.assert_array_equal(np.asarray(y), 0.0)
        np.testing.assert_array_equal(np.asarray(gx), 0.0)
        np.testing.assert_array_equal(np.asarray(gg), 0.0)
    # border padding instead clamps to the edge voxels: never zero for a non-zero input.
    yb = sample_and_grads(x, grid, padding_mode="border")[0]
    assert np.all(np.abs(np.asarray(yb)) > 0)


def test_grid_sample_integer_positions_are_exact_gathers():
    """align_corners=True grid at voxel centres -> the voxels themselves, for bilinear and nearest."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal((2, 4, 3, 5, 3)).astype(np.float32)
    ii = [rng.integers(0, n, size=(2, 6)) for n in (4, 3, 5)]
    g = np.stack([2 * ii[2] / 4 - 1, 2 * ii[1] / 2 - 1, 2 * ii[0] / 3 - 1], -1).astype(np.float32)
    g = g.reshape(2, 6, 1, 1, 3)
    want = np.stack([x[b, ii[0][b], ii[1][b], ii[2][b]] for b in range(2)]).reshape(2, 6, 1, 1, 3)
    for mode in ("bilinear", "nearest"):
        y = sample_and_grads(x, g, mode=mode, align_corners=True)[0]
        np.testing.assert_allclose(np.asarray(y), want, rtol=0, atol=1e-6)


def test_grid_sample_size_one_axes():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1, 1, 4, 1, 2)).astype(np.float32)
    grid = rng.uniform(-1.2, 1.2, (1, 2, 3, 2, 3)).astype(np.float32)
    for ac in (False, True):
        for mode in ("bilinear", "nearest"):
            y = jax.jit(functools.partial(grid_sample, mode=mode, align_corners=ac))(x, grid)
            np.testing.assert_allclose(np.asarray(y), np_grid_sample(x, grid, mode, ac), rtol=1e-5, atol=1e-6)


def test_grid_sample_nearest_rounds_half_to_even():
    x = np.arange(6, dtype=np.float32).reshape(1, 1, 6, 1)  # (B, H=1, W=6, C=1)
    # align_corners=True: pix = (g + 1) / 2 * 5; pix 0.5 -> 0, 1.5 -> 2, 2.5 -> 2, 3.5 -> 4
    pix = np.array([0.5, 1.5, 2.5, 3.5], np.float32)
    g = np.stack([pix / 5 * 2 - 1, np.zeros_like(pix)], -1).reshape(1, 1, 4, 2)
    y = grid_sample(x, g, mode="nearest", align_corners=True)
    np.testing.assert_array_equal(np.asarray(y).ravel(), [0, 2, 2, 4])


def test_grid_sample_jit_and_vmap():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((3, 1, 4, 5, 2)).astype(np.float32)
    g = rng.uniform(-1, 1, (3, 1, 2, 3, 2)).astype(np.float32)
    eager = np_grid_sample(x[:, 0], g[:, 0])
    jitted = jax.jit(grid_sample)(x[:, 0], g[:, 0])
    vmapped = jax.jit(jax.vmap(grid_sample))(x, g)[:, 0]
    np.testing.assert_allclose(np.asarray(vmapped), eager, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jitted), eager, atol=1e-6)


def test_gather_combine_gradients_match_autodiff():
    rng = np.random.default_rng(4)
    table = jnp.asarray(rng.standard_normal((7, 3)), jnp.float32)
    idx = jnp.asarray(rng.integers(0, 7, (5, 4)), jnp.int32)
    w = jnp.asarray(rng.standard_normal((5, 4)), jnp.float32)
    ct = jnp.asarray(rng.standard_normal((5, 3)), jnp.float32)

    def ref(t, w):
        return jnp.einsum("nk,nkc->nc", w, t[idx])

    np.testing.assert_allclose(np.asarray(gather_combine(table, idx, w)), np.asarray(ref(table, w)), atol=1e-6)
    g1 = jax.jit(jax.grad(lambda t, w: (gather_combine(t, idx, w) * ct).sum(), argnums=(0, 1)))(table, w)
    g2 = jax.jit(jax.grad(lambda t, w: (ref(t, w) * ct).sum(), argnums=(0, 1)))(table, w)
    for a, b in zip(g1, g2, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def np_resize_linear(x, out, scales):
    """torch's align_corners=False linear map, per axis, in float64 (scale = 1/s if given, else in/out)."""
    y = np.asarray(x, np.float64)
    for a, (n_out, s) in enumerate(zip(out, scales, strict=True)):
        n_in = y.shape[a + 1]
        scale = 1.0 / s if s else n_in / n_out
        m = np.zeros((n_out, n_in))
        for d in range(n_out):
            src = max(scale * (d + 0.5) - 0.5, 0.0)
            i0 = min(int(np.floor(src)), n_in - 1)
            i1 = min(i0 + 1, n_in - 1)
            lam = src - i0
            m[d, i0] += 1 - lam
            m[d, i1] += lam
        y = np.moveaxis(np.tensordot(m, y, axes=[[1], [a + 1]]), 0, a + 1)
    return y


@pytest.mark.parametrize(
    "shape,kw",
    [
        ((1, 4, 5, 3, 2), {"size": (8, 10, 6)}),  # x2 (shifted-slice path)
        ((2, 1, 3, 2), {"scale_factor": 2.0}),  # x2 with a size-1 axis (matrix path there)
        ((1, 6, 2), {"size": 4}),  # general banded matrix
        ((1, 5, 7, 2), {"scale_factor": (0.5, 1.5)}),
    ],
)
def test_resize_linear_numpy_reference(shape, kw):
    x = np.random.default_rng(8).standard_normal(shape).astype(np.float32)
    nd = x.ndim - 2
    if "size" in kw:
        out = (kw["size"],) * nd if isinstance(kw["size"], int) else kw["size"]
        scales = (None,) * nd
    else:
        sf = kw["scale_factor"]
        scales = (sf,) * nd if isinstance(sf, float) else sf
        out = tuple(int(np.floor(n * s)) for n, s in zip(x.shape[1:-1], scales, strict=True))
    y = jax.jit(lambda a: resize(a, **kw))(x)
    np.testing.assert_allclose(np.asarray(y), np_resize_linear(x, out, scales), rtol=1e-6, atol=1e-6)


def test_resize_identity_and_scale_one():
    x = np.random.default_rng(5).standard_normal((1, 3, 4, 5, 2)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(resize(x, size=(3, 4, 5))), x)
    np.testing.assert_array_equal(np.asarray(resize(x, scale_factor=1.0, mode="nearest")), x)


def test_resize_half_is_average_pool_and_jits():
    x = np.random.default_rng(6).standard_normal((2, 8, 6, 4, 3)).astype(np.float32)
    y, g = resize_and_grad(x, scale_factor=0.5, mode="trilinear")
    np.testing.assert_allclose(np.asarray(y), np_avg_pool2(x), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g), 0.125, rtol=1e-6)


def test_resize_nearest_keeps_integer_dtype_and_values():
    lab = np.random.default_rng(7).integers(0, 20, (1, 8, 8, 4)).astype(np.int32)
    lab[0, 0, 0, 0] = 255
    y = resize(lab[..., None], scale_factor=0.25, mode="nearest")
    assert y.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(y)[..., 0], lab[:, ::4, ::4, ::4])


# --------------------------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "x_shape,grid_shape,kw,match",
    [
        ((2, 4, 3), (2, 1, 1), {}, "rank 4 or 5"),
        ((2, 4, 3, 5, 6, 2), (2, 1, 1, 1, 1, 4), {}, "rank 4 or 5"),
        ((2, 4, 3, 2), (2, 1, 1, 1, 2), {}, "grid must have rank 4"),
        ((2, 4, 3, 5, 2), (2, 1, 1, 1, 2), {}, "last dim must be 3"),
        ((2, 4, 3, 5, 2), (3, 1, 1, 1, 3), {}, "batch"),
        ((2, 4, 3, 2), (2, 1, 1, 2), {"mode": "bicubic"}, "mode must be one of"),
        ((2, 4, 3, 2), (2, 1, 1, 2), {"padding_mode": "wrap"}, "padding_mode must be one of"),
        ((2, 0, 3, 2), (2, 1, 1, 2), {}, "empty spatial axis"),
    ],
)
def test_grid_sample_errors(x_shape, grid_shape, kw, match):
    with pytest.raises(ValueError, match=match):
        grid_sample(np.zeros(x_shape, np.float32), np.zeros(grid_shape, np.float32), **kw)


def test_grid_sample_rejects_integer_inputs():
    with pytest.raises(ValueError, match="x must be a floating"):
        grid_sample(np.zeros((1, 2, 2, 1), np.int32), np.zeros((1, 1, 1, 2), np.float32))
    with pytest.raises(ValueError, match="grid must be a floating"):
        grid_sample(np.zeros((1, 2, 2, 1), np.float32), np.zeros((1, 1, 1, 2), np.int32))


@pytest.mark.parametrize(
    "shape,kw,match",
    [
        ((2, 3), {"size": 2}, "rank 3-5"),
        ((1, 2, 2, 2, 2, 1), {"size": 2}, "rank 3-5"),
        ((1, 4, 1), {}, "exactly one of"),
        ((1, 4, 1), {"size": 2, "scale_factor": 0.5}, "exactly one of"),
        ((1, 4, 4, 1), {"size": (2, 2, 2)}, "size must have 2 entries"),
        ((1, 4, 4, 1), {"scale_factor": (0.5,)}, "scale_factor must have 2 entries"),
        ((1, 4, 1), {"scale_factor": -1.0}, "positive"),
        ((1, 4, 1), {"scale_factor": 0.1}, "must be positive"),
        ((1, 4, 1), {"size": 2, "mode": "cubic"}, "mode must be one of"),
        ((1, 4, 1), {"size": 2, "mode": "area"}, "mode must be one of"),
    ],
)
def test_resize_errors(shape, kw, match):
    with pytest.raises(ValueError, match=match):
        resize(np.zeros(shape, np.float32), **kw)


def test_resize_linear_rejects_integer_labels():
    with pytest.raises(ValueError, match="use mode='nearest'"):
        resize(np.zeros((1, 8, 8, 4, 1), np.int32), scale_factor=0.5, mode="trilinear")
