"""deform_conv2d: official fixture parity (outputs + gradients), live torchvision parity where importable, a slow
NumPy reference, edge cases (all samples outside, integer offsets, zero offsets, size-1 axes, groups, DCNv2 mask),
custom-VJP vs autodiff, and the ValueError boundary."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import optional_import
from jax import lax

from voxdet_jax.ops.deform import deform_conv2d, deform_conv2d_output_size

HI = lax.Precision.HIGHEST


# --------------------------------------------------------------------------------------------------------------------
# slow, obviously-correct NumPy reference (torchvision's rule written out sample by sample)


def _bilinear(img, h, w):
    """img (H, W, C); torchvision bilinear_interpolate: 0 outside, out-of-range corners contribute 0."""
    H, W, _ = img.shape
    if h <= -1 or h >= H or w <= -1 or w >= W:
        return np.zeros(img.shape[-1])
    h0, w0 = math.floor(h), math.floor(w)
    lh, lw = h - h0, w - w0
    out = np.zeros(img.shape[-1])
    for yy, wy in ((h0, 1 - lh), (h0 + 1, lh)):
        for xx, wx in ((w0, 1 - lw), (w0 + 1, lw)):
            if 0 <= yy < H and 0 <= xx < W:
                out += wy * wx * img[yy, xx]
    return out


def np_deform(x, off, w, b=None, mask=None, stride=(1, 1), pad=(0, 0), dil=(1, 1), G=1):
    x, off, w = (np.asarray(a, np.float64) for a in (x, off, w))
    B, H, W, Cin = x.shape
    kh, kw, cin_g, Cout = w.shape
    groups = Cin // cin_g
    cout_g = Cout // groups
    _, Ho, Wo, _ = off.shape
    K = kh * kw
    cg = Cin // G
    out = np.zeros((B, Ho, Wo, Cout))
    for bi in range(B):
        for ho in range(Ho):
            for wo in range(Wo):
                cols = np.zeros((kh, kw, Cin))
                for i in range(kh):
                    for j in range(kw):
                        k = i * kw + j
                        for g in range(G):
                            dy = off[bi, ho, wo, g * 2 * K + 2 * k]
                            dx = off[bi, ho, wo, g * 2 * K + 2 * k + 1]
                            h = ho * stride[0] - pad[0] + i * dil[0] + dy
                            ww = wo * stride[1] - pad[1] + j * dil[1] + dx
                            v = _bilinear(x[bi, :, :, g * cg : (g + 1) * cg], h, ww)
                            m = 1.0 if mask is None else mask[bi, ho, wo, g * K + k]
                            cols[i, j, g * cg : (g + 1) * cg] = m * v
                for gi in range(groups):
                    out[bi, ho, wo, gi * cout_g : (gi + 1) * cout_g] = np.einsum(
                        "ijc,ijco->o",
                        cols[:, :, gi * cin_g : (gi + 1) * cin_g],
                        w[..., gi * cout_g : (gi + 1) * cout_g],
                    )
    if b is not None:
        out += np.asarray(b)
    return out


def _rand(rng, shape, scale=1.0):
    return (scale * rng.standard_normal(shape)).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------------
# official fixture parity


def _nhwc(a):
    return None if a is None else jnp.asarray(np.transpose(a, (0, 2, 3, 1)))


@pytest.mark.parametrize("impl", ["vjp", "autodiff"])
@pytest.mark.parametrize("case", ["a", "b", "c", "d"])
def test_fixture_parity(official, case, impl):
    fx = official("deform_conv2d")
    meta = fx["meta"][case]

    def get(k):
        return fx.get(f"{case}/{k}")

    x = _nhwc(get("in/input"))
    off = _nhwc(get("in/offset"))
    mask = _nhwc(get("in/mask"))
    w = jnp.asarray(np.transpose(get("in/weight"), (2, 3, 1, 0)))  # OIHW -> HWIO
    b = None if get("in/bias") is None else jnp.asarray(get("in/bias"))
    G = off.shape[-1] // (2 * 9)
    kwargs = dict(
        stride=meta["stride"],
        padding=meta["padding"],
        dilation=meta["dilation"],
        offset_groups=G,
        impl=impl,
        precision=HI,
    )

    def f(x, off, w, b, mask):
        return deform_conv2d(x, off, w, b, mask, **kwargs)

    argnums = [0, 1, 2] + ([3] if b is not None else []) + ([4] if mask is not None else [])
    (_, y), grads = jax.value_and_grad(lambda *a: (jnp.sum(f(*a)), f(*a)), argnums=tuple(argnums), has_aux=True)(
        x, off, w, b, mask
    )
    ref = np.transpose(get("out/y"), (0, 2, 3, 1))
    assert y.shape == ref.shape == tuple(np.array(meta["out_shape"])[[0, 2, 3, 1]])
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-4, atol=1e-5)
    names = {0: "input", 1: "offset", 2: "weight", 3: "bias", 4: "mask"}
    for n, g in zip(argnums, grads):
        r = get(f"grad/{names[n]}")
        if names[n] == "weight":
            r = np.transpose(r, (2, 3, 1, 0))
        elif r.ndim == 4:
            r = np.transpose(r, (0, 2, 3, 1))
        np.testing.assert_allclose(np.asarray(g), r, rtol=1e-4, atol=1e-4, err_msg=names[n])


def test_optional_import_skips_on_any_import_error(tmp_path, monkeypatch):
    """A torchvision that does not match torch raises RuntimeError at import: the live check skips, with the reason."""
    (tmp_path / "broken_tv.py").write_text("raise RuntimeError('operator torchvision::nms does not exist')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(pytest.skip.Exception, match="RuntimeError: operator torchvision::nms does not exist"):
        optional_import("broken_tv", "torchvision is not importable")


def test_live_torchvision_parity():
    tv = optional_import("torchvision.ops", "torchvision is not importable (optional live check)")
    import torch

    rng = np.random.default_rng(5)
    x = _rand(rng, (2, 9, 7, 8))
    off = _rand(rng, (2, 9, 7, 2 * 2 * 9), 2.0)
    mask = rng.uniform(size=(2, 9, 7, 2 * 9)).astype(np.float32)
    w = _rand(rng, (3, 3, 4, 6), 0.3)  # groups = 2
    b = _rand(rng, (6,))
    y = deform_conv2d(x, off, w, b, mask, padding=(1, 2), dilation=(1, 2), offset_groups=2, precision=HI)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(np.transpose(a, (0, 3, 1, 2))))  # noqa: E731
    ref = tv.deform_conv2d(
        t(x),
        t(off),
        torch.from_numpy(np.transpose(w, (3, 2, 0, 1)).copy()),
        torch.from_numpy(b),
        padding=(1, 2),
        dilation=(1, 2),
        mask=t(mask),
    )
    np.testing.assert_allclose(np.asarray(y), np.transpose(ref.numpy(), (0, 2, 3, 1)), rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------------------------------------------------
# NumPy reference


@pytest.mark.parametrize(
    "cfg",
    [
        dict(B=2, H=6, W=5, Cin=4, Cout=3, k=(3, 3), stride=(1, 1), pad=(1, 1), dil=(1, 1), G=1, groups=1),
        dict(B=1, H=7, W=9, Cin=4, Cout=4, k=(3, 2), stride=(2, 1), pad=(1, 0), dil=(2, 1), G=2, groups=2),
        dict(B=1, H=5, W=6, Cin=8, Cout=8, k=(3, 3), stride=(1, 2), pad=(2, 1), dil=(1, 2), G=1, groups=4),
    ],
)
@pytest.mark.parametrize("with_mask", [False, True])
def test_numpy_reference(cfg, with_mask):
    rng = np.random.default_rng(0)
    kh, kw = cfg["k"]
    Ho, Wo = deform_conv2d_output_size((cfg["H"], cfg["W"]), (kh, kw), cfg["stride"], cfg["pad"], cfg["dil"])
    K = kh * kw
    x = _rand(rng, (cfg["B"], cfg["H"], cfg["W"], cfg["Cin"]))
    off = _rand(rng, (cfg["B"], Ho, Wo, 2 * cfg["G"] * K), 2.5)
    w = _rand(rng, (kh, kw, cfg["Cin"] // cfg["groups"], cfg["Cout"]), 0.4)
    b = _rand(rng, (cfg["Cout"],))
    mask = rng.uniform(size=(cfg["B"], Ho, Wo, cfg["G"] * K)).astype(np.float32) if with_mask else None
    y = deform_conv2d(
        x,
        off,
        w,
        b,
        mask,
        stride=cfg["stride"],
        padding=cfg["pad"],
        dilation=cfg["dil"],
        offset_groups=cfg["G"],
        precision=HI,
        block_pixels=7,
    )
    ref = np_deform(x, off, w, b, mask, cfg["stride"], cfg["pad"], cfg["dil"], cfg["G"])
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-4, atol=1e-5)


def test_all_samples_outside_gives_bias_only():
    rng = np.random.default_rng(1)
    x = _rand(rng, (2, 5, 6, 3))
    w = _rand(rng, (3, 3, 3, 4))
    b = _rand(rng, (4,))
    off = np.full((2, 5, 6, 18), 50.0, np.float32)
    off[..., 1::2] = -40.0  # dx far outside as well
    y = deform_conv2d(x, off, w, b, padding=1)
    np.testing.assert_array_equal(np.asarray(y), np.broadcast_to(b, (2, 5, 6, 4)))
    gx, goff = jax.grad(lambda x, o: jnp.sum(deform_conv2d(x, o, w, b, padding=1) ** 2), argnums=(0, 1))(x, off)
    assert np.all(np.asarray(gx) == 0) and np.all(np.asarray(goff) == 0)
    # just outside the border on the low side (h <= -1) is exactly zero too
    off2 = np.zeros((2, 5, 6, 18), np.float32)
    off2[..., 0::2] = -10.0
    np.testing.assert_array_equal(np.asarray(deform_conv2d(x, off2, w, None, padding=1)), 0.0)


def _plain_conv(x, w, stride, pad, dil, groups):
    return lax.conv_general_dilated(
        x,
        w,
        window_strides=stride,
        padding=[(pad[0], pad[0]), (pad[1], pad[1])],
        rhs_dilation=dil,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=groups,
        precision=HI,
    )


@pytest.mark.parametrize(
    "stride,pad,dil,groups", [((1, 1), (1, 1), (1, 1), 1), ((2, 1), (0, 2), (1, 2), 2), ((1, 2), (2, 2), (2, 1), 4)]
)
def test_zero_offsets_equal_plain_conv(stride, pad, dil, groups):
    rng = np.random.default_rng(2)
    x = _rand(rng, (2, 9, 8, 8))
    w = _rand(rng, (3, 3, 8 // groups, 8), 0.3)
    Ho, Wo = deform_conv2d_output_size((9, 8), (3, 3), stride, pad, dil)
    off = np.zeros((2, Ho, Wo, 18), np.float32)
    for impl in ("vjp", "autodiff"):
        y = deform_conv2d(x, off, w, stride=stride, padding=pad, dilation=dil, precision=HI, impl=impl)
        np.testing.assert_allclose(
            np.asarray(y), np.asarray(_plain_conv(x, w, stride, pad, dil, groups)), rtol=1e-5, atol=1e-5
        )


@pytest.mark.parametrize("dy,dx", [(1, -2), (-3, 0), (2, 2)])
def test_integer_offsets_equal_shifted_conv(dy, dx):
    """A uniform integer offset (dy, dx) shifts every sampling window: a plain conv whose zero padding is moved by
    (dy, dx) (negative padding crops), i.e. out[ho, wo] = sum_ij w[i, j] x[ho - 1 + i + dy, wo - 1 + j + dx]."""
    rng = np.random.default_rng(3)
    H, W = 8, 7
    x = _rand(rng, (1, H, W, 4))
    w = _rand(rng, (3, 3, 4, 5), 0.3)
    off = np.zeros((1, H, W, 18), np.float32)
    off[..., 0::2] = dy
    off[..., 1::2] = dx
    y = deform_conv2d(x, off, w, padding=1, precision=HI)
    ref = lax.conv_general_dilated(
        x,
        w,
        (1, 1),
        padding=[(1 - dy, 1 + dy), (1 - dx, 1 + dx)],
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=HI,
    )
    assert ref.shape == y.shape
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("H,W,k,pad", [(1, 6, (1, 3), (0, 1)), (5, 1, (3, 1), (1, 0)), (1, 1, (3, 3), (1, 1))])
def test_size_one_axes(H, W, k, pad):
    rng = np.random.default_rng(4)
    x = _rand(rng, (2, H, W, 1))
    w = _rand(rng, (k[0], k[1], 1, 2))
    Ho, Wo = deform_conv2d_output_size((H, W), k, 1, pad, 1)
    off = _rand(rng, (2, Ho, Wo, 2 * k[0] * k[1]), 0.7)
    y = deform_conv2d(x, off, w, padding=pad, precision=HI)
    np.testing.assert_allclose(np.asarray(y), np_deform(x, off, w, pad=pad), rtol=1e-4, atol=1e-5)


def test_mask_scales_and_zero_mask_gives_bias():
    rng = np.random.default_rng(6)
    x = _rand(rng, (1, 6, 6, 4))
    off = _rand(rng, (1, 6, 6, 18), 1.5)
    w = _rand(rng, (3, 3, 4, 3))
    b = _rand(rng, (3,))
    y0 = np.asarray(deform_conv2d(x, off, w, b, padding=1, precision=HI))
    yh = np.asarray(deform_conv2d(x, off, w, b, np.full((1, 6, 6, 9), 0.5, np.float32), padding=1, precision=HI))
    np.testing.assert_allclose(yh - b, 0.5 * (y0 - b), rtol=1e-5, atol=1e-6)
    yz = deform_conv2d(x, off, w, b, np.zeros((1, 6, 6, 9), np.float32), padding=1)
    np.testing.assert_allclose(np.asarray(yz), np.broadcast_to(b, yz.shape), atol=1e-7)


# --------------------------------------------------------------------------------------------------------------------
# gradients: hand-written VJP == autodiff; blocking; jit / vmap


def test_vjp_equals_autodiff_and_blocking_invariant():
    rng = np.random.default_rng(7)
    x = _rand(rng, (2, 7, 6, 8))
    off = _rand(rng, (2, 4, 6, 2 * 2 * 9), 2.0)
    mask = rng.uniform(size=(2, 4, 6, 2 * 9)).astype(np.float32)
    w = _rand(rng, (3, 3, 2, 4), 0.3)  # groups = 4
    b = _rand(rng, (4,))
    ct = _rand(rng, (2, 4, 6, 4))
    kw = dict(stride=(2, 1), padding=(1, 1), dilation=(1, 1), offset_groups=2, precision=HI)

    def loss(impl, block):
        return lambda *a: jnp.sum(deform_conv2d(*a, impl=impl, block_pixels=block, **kw) * ct)

    ref = jax.jit(jax.value_and_grad(loss("autodiff", 1024), argnums=(0, 1, 2, 3, 4)))(x, off, w, b, mask)
    for block in (5, 4096):
        got = jax.jit(jax.value_and_grad(loss("vjp", block), argnums=(0, 1, 2, 3, 4)))(x, off, w, b, mask)
        for a, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(r), rtol=1e-5, atol=1e-5)


def test_vmap_matches_loop():
    rng = np.random.default_rng(8)
    x = _rand(rng, (3, 1, 5, 5, 2))
    off = _rand(rng, (3, 1, 5, 5, 18))
    w = _rand(rng, (3, 3, 2, 2))
    f = jax.jit(jax.vmap(lambda x, o: deform_conv2d(x, o, w, padding=1, precision=HI)))
    y = f(x, off)
    gfn = jax.grad(lambda x, o: jnp.sum(deform_conv2d(x, o, w, padding=1, precision=HI) ** 2), argnums=(0, 1))
    gx, go = jax.jit(jax.vmap(gfn))(x, off)
    for i in range(3):
        np.testing.assert_allclose(
            np.asarray(y[i]), np.asarray(deform_conv2d(x[i], off[i], w, padding=1, precision=HI)), atol=1e-6
        )
        rx, ro = gfn(x[i], off[i])
        np.testing.assert_allclose(np.asarray(gx[i]), np.asarray(rx), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(go[i]), np.asarray(ro), rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------------------------------------
# ValueError boundary


def _ok():
    return (np.zeros((2, 6, 5, 4), np.float32), np.zeros((2, 6, 5, 18), np.float32), np.zeros((3, 3, 4, 8), np.float32))


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda a: a.update(x=np.zeros((6, 5, 4), np.float32)), "x must have rank 4"),
        (lambda a: a.update(offset=np.zeros((2, 6, 5), np.float32)), "offset must have rank 4"),
        (lambda a: a.update(weight=np.zeros((3, 4, 8), np.float32)), "weight must have rank 4"),
        (lambda a: a.update(x=np.zeros((2, 6, 5, 4), np.int32)), "floating point"),
        (lambda a: a.update(weight=np.zeros((3, 3, 3, 8), np.float32)), r"weight.shape\[2\]"),
        (lambda a: a.update(weight=np.zeros((3, 3, 2, 7), np.float32)), "divisible by groups"),
        (lambda a: a.update(offset=np.zeros((2, 6, 5, 9), np.float32)), "offset must have shape"),
        (lambda a: a.update(offset=np.zeros((2, 6, 4, 18), np.float32)), "offset must have shape"),
        (lambda a: a.update(offset=np.zeros((1, 6, 5, 18), np.float32)), "offset must have shape"),
        (lambda a: a.update(mask=np.zeros((2, 6, 5, 18), np.float32)), "mask must have shape"),
        (lambda a: a.update(mask=np.zeros((1, 6, 5, 9), np.float32)), "mask must have shape"),
        (lambda a: a.update(bias=np.zeros((4,), np.float32)), "bias must have shape"),
        (lambda a: a.update(offset_groups=3), "offset_groups"),
        (lambda a: a.update(stride=0), "stride"),
        (lambda a: a.update(padding=(1, 2, 3)), "padding"),
        (lambda a: a.update(impl="cuda"), "impl"),
        (lambda a: a.update(x=np.zeros((2, 1, 1, 4), np.float32), padding=0), "empty output|offset must have shape"),
    ],
)
def test_value_errors(mutate, match):
    x, off, w = _ok()
    args = dict(x=x, offset=off, weight=w, bias=None, mask=None, padding=1)
    mutate(args)
    with pytest.raises(ValueError, match=match):
        deform_conv2d(args.pop("x"), args.pop("offset"), args.pop("weight"), args.pop("bias"), args.pop("mask"), **args)


def test_bfloat16_features_keep_float32_geometry():
    """bf16 features/weights: the sampling coordinates stay float32 (a bf16 coordinate near 100 px would be off by
    up to 0.25 px); the result matches the float32 op to bf16 accuracy and gradients keep the primal dtypes."""
    rng = np.random.default_rng(9)
    x = _rand(rng, (1, 12, 140, 4))
    off = _rand(rng, (1, 12, 140, 18), 1.3)
    w = _rand(rng, (3, 3, 4, 4), 0.3)
    y32 = deform_conv2d(x, off, w, padding=1, precision=HI)
    xb, wb = jnp.asarray(x, jnp.bfloat16), jnp.asarray(w, jnp.bfloat16)
    yb = deform_conv2d(xb, off, wb, padding=1)
    assert yb.dtype == jnp.bfloat16
    ref = deform_conv2d(xb.astype(jnp.float32), off, wb.astype(jnp.float32), padding=1, precision=HI)
    np.testing.assert_allclose(np.asarray(yb, np.float32), np.asarray(ref), rtol=0.05, atol=0.05)
    assert float(jnp.abs(ref - y32).max()) < 0.1
    gx, go, gw = jax.grad(
        lambda x, o, w: jnp.sum(deform_conv2d(x, o, w, padding=1).astype(jnp.float32)), argnums=(0, 1, 2)
    )(xb, off, wb)
    assert (gx.dtype, go.dtype, gw.dtype) == (jnp.bfloat16, jnp.float32, jnp.bfloat16)
    assert np.all(np.isfinite(np.asarray(go)))
