"""The 3-D conv kernels of :mod:`voxdet_jax.ops.conv`: Winograd rounding, folded z chunks, the split GEMM.

Their outputs and gradients against torch, through the :class:`~voxdet_jax.nn.layers.Conv3d` module and each
``impl``, are in ``tests/nn/test_layers.py``.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxdet_jax.ops import conv as conv_ops
from voxdet_jax.ops.conv import conv3d_winograd_z, winograd_z_tile


@pytest.mark.parametrize("nz", [8, 6])  # F(4, 3) and F(2, 3)
def test_winograd_conv3d_float32_error(nz):
    # float32 Winograd against a float64 direct sum: the transforms' reassociation stays at a few 1e-6 relative
    assert winograd_z_tile(nz) == (4 if nz == 8 else 2)
    rng = np.random.default_rng(10)
    x = rng.standard_normal((1, 6, 5, nz, 48))
    w = rng.standard_normal((3, 3, 3, 48, 8)) * 0.05
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1), (0, 0)))
    want = sum(
        np.einsum("bxyzi,io->bxyzo", xp[:, i : i + 6, j : j + 5, k : k + nz], w[i, j, k])
        for i in range(3)
        for j in range(3)
        for k in range(3)
    )
    got = np.asarray(conv3d_winograd_z(jnp.asarray(x, jnp.float32), jnp.asarray(w, jnp.float32), (1, 1, 1)))
    assert np.abs(got - want).max() <= 5e-6 * np.abs(want).max()


@pytest.mark.parametrize("stride,padding", [((1, 1, 1), (1, 1, 1)), ((1, 1, 2), (1, 0, 1)), ((1, 1, 1), (0, 1, 0))])
@pytest.mark.parametrize("z_chunk", [1, 2, 3, 16])
def test_folded_conv_z_chunks(stride, padding, z_chunk):
    # the folded forward and the hand-written weight / input gradients, over z chunks of every size, equal the
    # one-call forward and its autodiff
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.standard_normal((1, 6, 5, 9, 4)).astype(np.float32))
    w = jnp.asarray(rng.standard_normal((3, 3, 3, 4, 3)).astype(np.float32))
    y, vjp = jax.vjp(lambda w_: conv_ops._conv3d_folded_forward(x, w_, stride, padding), w)
    dy = jnp.asarray(rng.standard_normal(y.shape).astype(np.float32))
    with jax.default_matmul_precision("highest"):
        (want,) = vjp(dy)
        got = conv_ops._conv3d_folded_weight_grad(x, dy, w.shape, stride, padding, z_chunk=z_chunk)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    with jax.default_matmul_precision("highest"):
        chunked = conv_ops._conv3d_folded_forward(x, w, stride, padding, z_chunk)
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(y), rtol=1e-5, atol=1e-5)
    if stride == (1, 1, 1):  # the hand-written input gradient (flipped-kernel chunked forward of dy)
        with jax.default_matmul_precision("highest"):
            (want_dx,) = jax.vjp(lambda x_: conv_ops._conv3d_folded_forward(x_, w, stride, padding), x)[1](dy)
            got_dx = conv_ops._conv3d_folded_input_grad(dy, w, padding, z_chunk)
        np.testing.assert_allclose(np.asarray(got_dx), np.asarray(want_dx), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [6, 4095, 5000, 5001])
def test_matmul_tn_row_halves(n):
    # a^T b as the batch of two row halves (even n >= 4096) or one GEMM, against float64
    rng = np.random.default_rng(6)
    a = rng.standard_normal((n, 12)).astype(np.float32)
    b = rng.standard_normal((n, 5)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        got = np.asarray(jax.jit(conv_ops._matmul_tn)(a, b))
    np.testing.assert_allclose(got, a.astype(np.float64).T @ b, rtol=1e-4, atol=1e-3)


def test_folded_conv_weight_grad_with_row_halves():
    # a chunk of >= 4096 padded-grid rows takes the two-halves GEMM in the weight gradient
    rng = np.random.default_rng(9)
    x = jnp.asarray(rng.standard_normal((1, 40, 40, 4, 3)).astype(np.float32))
    w = jnp.asarray(rng.standard_normal((3, 3, 3, 3, 2)).astype(np.float32))
    y, vjp = jax.vjp(lambda w_: conv_ops._conv3d_folded_forward(x, w_, (1, 1, 1), (1, 1, 1)), w)
    dy = jnp.asarray(rng.standard_normal(y.shape).astype(np.float32))
    with jax.default_matmul_precision("highest"):
        (want,) = vjp(dy)
        got = conv_ops._conv3d_folded_weight_grad(x, dy, w.shape, (1, 1, 1), (1, 1, 1), z_chunk=4)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize(
    "shape,k,stride,padding,output_padding,impls",
    [
        ((2, 3, 4, 2, 3), 3, 2, 1, 1, ("xla", "fold")),  # the U-Nets' 3x3x3 s2 p1 output_padding 1
        (
            (1, 2, 3, 2, 2),
            (4, 3, 1),
            (4, 2, 1),
            0,
            (1, 0, 0),
            ("xla",),
        ),  # k = s along x, mixed strides, output_padding past the taps
        ((1, 3, 3, 2, 2), 1, 2, 0, 1, ("xla",)),  # kernel smaller than the stride: phases without a tap
    ],
)
def test_conv_transpose_phases_equal_dilated(shape, k, stride, padding, output_padding, impls):
    # the strided 3-D transposed conv runs as one stride-1 conv per output phase: the same values and gradients
    # as the input-dilated conv (which tests/nn/test_layers.py checks against torch)
    rng = np.random.default_rng(6)
    x = jnp.asarray(rng.standard_normal(shape).astype(np.float32))
    w = jnp.asarray(rng.standard_normal((*conv_ops.ntuple(k, 3, "k"), shape[-1], 3)).astype(np.float32))
    st, pd, op = (conv_ops.ntuple(v, 3, "v") for v in (stride, padding, output_padding))
    fns = {"dilated": lambda a, b: conv_ops._conv_transpose_dilated(a, b, st, pd, op)}
    for impl in impls:
        fns[impl] = partial(conv_ops.conv_transpose, stride=st, padding=pd, output_padding=op, impl=impl)
    out_shape = jax.eval_shape(fns["dilated"], x, w).shape
    gy = jnp.asarray(rng.standard_normal(out_shape).astype(np.float32))

    @jax.jit
    def values_and_grads(x, w, gy):
        res = {}
        for name, fn in fns.items():
            y, vjp = jax.vjp(fn, x, w)
            res[name] = (y, *vjp(gy))
        return res

    with jax.default_matmul_precision("highest"):
        res = values_and_grads(x, w, gy)
    for impl in impls:
        for what, g, v in zip(("y", "dx", "dw"), res[impl], res["dilated"], strict=True):
            np.testing.assert_allclose(g, v, rtol=1e-5, atol=1e-5, err_msg=f"{impl} {what}")
