"""Basic layers with torch semantics and torch parameter names, channel-last.

Every layer here names its parameters like its torch counterpart (``weight``, ``bias``, ``running_mean``,
``running_var``, ``num_batches_tracked``) and declares, in ``TORCH_LAYOUT``, how each one maps to the torch
state_dict (layout transform included). :mod:`voxdet_jax.porting.torch_state` walks a module tree and uses these
declarations, so converting a checkpoint is a table of renames and transposes, not a second model.

Weights are stored in the channel-last layout JAX wants: conv ``(k..., I // groups, O)`` (torch
``(O, I // groups, k...)``), linear ``(I, O)`` (torch ``(O, I)``).

Hand-written rather than ``nnx.Conv`` / ``nnx.GroupNorm`` / ``nnx.BatchNorm`` for fidelity: torch's parameter
names and init, GroupNorm's two-pass variance, BatchNorm's unbiased running variance with momentum 0.1, masked
BatchNorm statistics over padded points, and faster 3-D convolutions on CPU (``impl="fold"``, ``impl="winograd"``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.ops.schedule import after, materialized

# ----------------------------------------------------------------------------------------------------------
# layout transforms between torch and channel-last (used by porting)


def conv_weight_from_torch(w: np.ndarray) -> np.ndarray:
    """torch conv weight ``(O, I, k1..kn)`` -> ``(k1..kn, I, O)``."""
    nd = w.ndim - 2
    return np.transpose(w, tuple(range(2, 2 + nd)) + (1, 0))


def conv_weight_to_torch(w: np.ndarray) -> np.ndarray:
    """``(k1..kn, I, O)`` -> torch ``(O, I, k1..kn)``."""
    nd = w.ndim - 2
    return np.transpose(w, (nd + 1, nd) + tuple(range(nd)))


def linear_weight_from_torch(w: np.ndarray) -> np.ndarray:
    """torch Linear weight ``(O, I)`` -> ``(I, O)``."""
    return np.transpose(w)


linear_weight_to_torch = linear_weight_from_torch


def _identity(w: np.ndarray) -> np.ndarray:
    return w


# ----------------------------------------------------------------------------------------------------------
# initialisers (torch defaults)


def _torch_default_uniform(key, shape, fan_in, dtype=jnp.float32):
    """torch's default ``kaiming_uniform_(a=sqrt(5))`` == U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def _kaiming_normal_fan_out(key, shape, fan_out, dtype=jnp.float32):
    """mmcv ConvModule's init: ``kaiming_normal_(mode='fan_out', nonlinearity='relu')``."""
    std = math.sqrt(2.0 / fan_out)
    return std * jax.random.normal(key, shape, dtype)


def _tuple(v, n: int, name: str) -> tuple[int, ...]:
    if isinstance(v, int):
        return (v,) * n
    v = tuple(int(i) for i in v)
    if len(v) != n:
        raise ValueError(f"{name} must be an int or a sequence of {n} ints, got {v}")
    return v


# ----------------------------------------------------------------------------------------------------------
# convolutions


CONV_IMPLS = ("xla", "fold", "winograd")


class Conv(nnx.Module):
    """N-d convolution, channel-last, torch ``nn.ConvNd`` semantics (zero padding, groups, dilation).

    Args:
      in_channels, out_channels: channel counts.
      kernel_size, stride, padding, dilation: ints or per-axis tuples (torch's integer padding).
      groups: grouped convolution (``in_channels`` and ``out_channels`` divisible by it).
      use_bias: torch ``bias=``.
      init: ``"torch"`` (nn.ConvNd default, weight and bias U(+-1/sqrt(fan_in))) or ``"kaiming_fan_out"``
        (mmcv ConvModule: normal with std sqrt(2/fan_out), bias 0).
      impl: 3-D only. ``"xla"`` = ``lax.conv_general_dilated`` on the 5-D input; ``"fold"`` = the kz taps
        stacked into channels and Z folded into the batch, one 2-D convolution (same numbers; on XLA:CPU its
        backward pass is much faster than the 3-D one); ``"winograd"`` = Winograd along z for the convs with a z
        kernel of 3 (stride 1, z padding 1, even Z; :func:`_conv3d_winograd_z`: F(4, 3) with 1/2 of the
        multiply-adds where 4 divides Z, else F(2, 3) with 2/3; the same numbers up to float32 reassociation),
        ``"fold"`` for the others. Groups and dilation run as
        ``"xla"`` whatever the impl.

    Input ``(B, *spatial, in_channels)`` -> ``(B, *spatial_out, out_channels)``.
    torch counterpart: ``nn.Conv2d`` / ``nn.Conv3d`` (weight ``(O, I/groups, k...)`` there).
    """

    TORCH_LAYOUT = {
        "weight": ("weight", conv_weight_from_torch, conv_weight_to_torch),
        "bias": ("bias", _identity, _identity),
    }

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        *,
        ndim: int,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        groups: int = 1,
        use_bias: bool = True,
        init: str = "torch",
        impl: str = "xla",
        rngs: nnx.Rngs,
    ):
        if in_channels % groups or out_channels % groups:
            raise ValueError(
                f"in_channels ({in_channels}) and out_channels ({out_channels}) must be divisible by groups ({groups})"
            )
        if impl not in CONV_IMPLS:
            raise ValueError(f"impl must be one of {CONV_IMPLS}, got {impl!r}")
        self.ndim = ndim
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _tuple(kernel_size, ndim, "kernel_size")
        self.stride = _tuple(stride, ndim, "stride")
        self.padding = _tuple(padding, ndim, "padding")
        self.dilation = _tuple(dilation, ndim, "dilation")
        self.groups = groups
        self.impl = impl
        shape = (*self.kernel_size, in_channels // groups, out_channels)
        receptive = int(np.prod(self.kernel_size))
        fan_in = in_channels // groups * receptive
        key_w = rngs.params()
        if init == "torch":
            self.weight = nnx.Param(_torch_default_uniform(key_w, shape, fan_in))
            bias = _torch_default_uniform(rngs.params(), (out_channels,), fan_in) if use_bias else None
        elif init == "kaiming_fan_out":
            self.weight = nnx.Param(_kaiming_normal_fan_out(key_w, shape, out_channels * receptive))
            bias = jnp.zeros((out_channels,), jnp.float32) if use_bias else None
        else:
            raise ValueError(f"init must be 'torch' or 'kaiming_fan_out', got {init!r}")
        self.bias = nnx.Param(bias) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != self.ndim + 2 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__} expects x of shape (B, {self.ndim} spatial dims, {self.in_channels}), "
                f"got {x.shape}"
            )
        w = self.weight[...].astype(x.dtype)
        if self._is_pointwise():
            # A 1x1(x1) conv is a matmul over channels: one (N, I) @ (I, O) on the flattened input, whose backward
            # is two plain matmuls (measured at (1,128,128,16,128) -> 128: fwd+bwd 0.22 s vs 1.0 s for the
            # folded conv, 0.30 s for the 3-D conv; same sums, different order).
            y = (x.reshape(-1, self.in_channels) @ w.reshape(self.in_channels, self.out_channels)).reshape(
                x.shape[:-1] + (self.out_channels,)
            )
        elif (
            self.impl == "winograd"
            and self.ndim == 3
            and winograd_z_applies(x.shape, self.kernel_size, self.stride, self.padding, self.groups, self.dilation)
        ):
            y = _conv3d_winograd_z(x, w, self.padding)
        elif self.impl in ("fold", "winograd") and self.ndim == 3 and self.groups == 1 and self.dilation == (1, 1, 1):
            y = _conv3d_folded(x, w, self.stride, self.padding)
        else:
            spec = {2: ("NHWC", "HWIO", "NHWC"), 3: ("NDHWC", "DHWIO", "NDHWC"), 1: ("NWC", "WIO", "NWC")}
            y = jax.lax.conv_general_dilated(
                x,
                w,
                window_strides=self.stride,
                padding=[(p, p) for p in self.padding],
                rhs_dilation=self.dilation,
                dimension_numbers=spec[self.ndim],
                feature_group_count=self.groups,
            )
        if self.bias is not None:
            y = y + self.bias[...].astype(y.dtype)
        return y

    def _is_pointwise(self) -> bool:
        ones = (1,) * self.ndim
        return (
            self.kernel_size == ones and self.stride == ones and self.padding == (0,) * self.ndim and self.groups == 1
        )


def _z_stacked(x: jax.Array, kz: int, sz: int, pz: int) -> jax.Array:
    """``(B, X, Y, Z, I)`` -> ``(B, X, Y, Zo, kz*I)``: for every output z the kz input slices it reads (z padded by
    ``pz``, stride ``sz``), stacked channel-major in ``(dz, I)`` order to match ``w.reshape(kx, ky, kz*I, O)``."""
    nz = x.shape[3]
    zo = (nz + 2 * pz - kz) // sz + 1
    xp = jnp.pad(x, ((0, 0), (0, 0), (0, 0), (pz, pz), (0, 0))) if pz else x
    taps = [jax.lax.slice_in_dim(xp, dz, dz + sz * (zo - 1) + 1, stride=sz, axis=3) for dz in range(kz)]
    return jnp.concatenate(taps, axis=-1) if kz > 1 else taps[0]


FOLD_CHUNK_BYTES = 32 << 20
"""Target size of one chunk's z-stacked copy in :func:`_conv3d_folded`'s forward and input gradient (the weight
gradient takes 4x that); the number of chunks is capped at :data:`FOLD_MAX_CHUNKS`. Small volumes run in one
chunk (one 2-D conv), the released head's 3x3x3 128 -> 64 conv at 128x128x16 in 16. The cost is compile time:
the whole VoxDet-L train step at the released size compiles in ~110 s instead of ~58 s with one chunk per conv
(``FOLD_MAX_CHUNKS = 1``), for no measured gain in its step time or peak RSS; the head's peak RSS falls 3.9 -> 3.3
GB with the chunks (together with the chunked losses)."""
FOLD_MAX_CHUNKS = 16


def _fold_z_chunk(x_shape, kz: int, itemsize: int, zo: int, budget: int = FOLD_CHUNK_BYTES, pad_xy=(0, 0)) -> int:
    """Output z-slices per chunk: as many as fit ``budget`` bytes of z-stacked input, at most ``FOLD_MAX_CHUNKS``
    chunks."""
    b, nx, ny, _, ci = x_shape
    per_slice = b * (nx + 2 * pad_xy[0]) * (ny + 2 * pad_xy[1]) * kz * ci * itemsize
    return max(1, budget // max(per_slice, 1), -(-zo // FOLD_MAX_CHUNKS))


def _z_chunk_input(x: jax.Array, z0: int, z1: int, kz: int, sz: int, pz: int) -> jax.Array:
    """The input z-slices that output slices ``z0 .. z1 - 1`` read (stride ``sz``, padding ``pz``), zero-padded
    where they fall outside ``x``: ``(B, X, Y, (z1 - 1 - z0) * sz + kz, I)``."""
    nz = x.shape[3]
    lo, hi = z0 * sz - pz, (z1 - 1) * sz - pz + kz  # unpadded coordinates
    xs = jax.lax.slice_in_dim(x, max(lo, 0), min(hi, nz), axis=3)
    if lo < 0 or hi > nz:
        xs = jnp.pad(xs, ((0, 0), (0, 0), (0, 0), (max(-lo, 0), max(hi - nz, 0)), (0, 0)))
    return xs


def _conv3d_folded_forward(x: jax.Array, w: jax.Array, stride, padding, z_chunk: int | str | None = None) -> jax.Array:
    """The folded 3-D conv, optionally ``z_chunk`` output z-slices at a time (one after the other).

    Per chunk, the kz input slices of each output z are stacked into channels (``(B, X, Y, cz, kz*I)``), the
    chunk's z folded into the batch, and one 2-D conv runs. Chunks bound the stacked copy and the padded copy
    the 2-D conv makes of its input internally to ``cz`` slices: at (1,128,128,16,128) -> 64, 3x3x3, ``z_chunk=2``
    measured 0.85 s and 0.18 GB of peak RSS vs 1.2 s and 1.2 GB for the whole volume in one call. ``"auto"``:
    from :data:`FOLD_CHUNK_BYTES`; ``None``: one call (the form autodiff differentiates for strided convs).
    """
    b, nx, ny, nz, ci = x.shape
    kx, ky, kz, _, co = w.shape
    sz, pz = stride[2], padding[2]
    zo = (nz + 2 * pz - kz) // sz + 1
    if z_chunk == "auto":
        z_chunk = _fold_z_chunk(x.shape, kz, x.dtype.itemsize, zo)
    step = zo if z_chunk is None else max(1, int(z_chunk))
    w2 = w.reshape(kx, ky, kz * ci, co)
    outs = []
    for z0 in range(0, zo, step):
        z1 = min(z0 + step, zo)
        src = x if not outs else after(x, outs[-1])  # one chunk's copies alive at a time
        stacked = _z_stacked(_z_chunk_input(src, z0, z1, kz, sz, pz), kz, sz, 0)  # (B, X, Y, z1 - z0, kz*I)
        folded = jnp.transpose(stacked, (0, 3, 1, 2, 4)).reshape(b * (z1 - z0), nx, ny, kz * ci)
        y = jax.lax.conv_general_dilated(
            folded,
            w2,
            window_strides=stride[:2],
            padding=[(padding[0], padding[0]), (padding[1], padding[1])],
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        outs.append(y.reshape(b, z1 - z0, *y.shape[1:]))
    y = jnp.concatenate(outs, axis=1) if len(outs) > 1 else outs[0]
    return jnp.transpose(y, (0, 2, 3, 1, 4))


def _matmul_tn(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a^T @ b`` for tall ``a (N, K)``, ``b (N, M)``: with an even ``N``, as a batch of the two row halves, summed.

    Hand-written for speed: XLA:CPU runs the single GEMM with its small ``(K, M)`` output on few tiles and keeps
    one of the 2 cores mostly idle; as a batch of 2, each core takes one half (the folded conv's weight gradient,
    ``(84500, 384)^T @ (84500, 192)``: 68 ms vs 97 ms here). Same sums in two partial sums.
    """
    n = a.shape[0]
    if n % 2 or n < 4096:
        return jax.lax.dot_general(a, b, (((0,), (0,)), ((), ())))
    halves = jax.lax.dot_general(
        a.reshape(2, n // 2, a.shape[1]), b.reshape(2, n // 2, b.shape[1]), (((1,), (1,)), ((0,), (0,)))
    )
    return halves[0] + halves[1]


def _conv3d_folded_weight_grad(
    x: jax.Array, dy: jax.Array, w_shape, stride, padding, z_chunk: int | None = None
) -> jax.Array:
    """``dL/dw`` of :func:`_conv3d_folded` for x/y stride 1 as ``kx`` matmuls over the padded grid per z chunk.

    ``dw[i, j] = sum_q S[q] dy[q - (i, j)]`` with ``S`` the z-stacked, x/y-padded input ``(B, X', Y', Zo, kz*I)``
    and ``dy`` zero-padded into that grid at offset ``(i, j)``. Shifting the narrow ``dy`` (``O`` channels)
    instead of slicing ``kx*ky`` windows out of the ``kz*I``-channel ``S`` keeps the transient memory at one
    copy of ``S`` plus ``ky`` shifted ``dy``; per ``i`` one matmul ``S^T (kz*I, N') @ [dy_i0 .. dy_i(ky-1)]``.
    The sum runs over chunks of ``z_chunk`` output z-slices (default from :data:`FOLD_CHUNK_BYTES`), one after
    the other, so ``S`` exists for one chunk at a time (at (1,128,128,16,128) -> 64: ~100 MB instead of 415 MB). Written by hand because XLA:CPU's weight
    gradient of the folded 2-D conv is ~2x slower (measured at (1,128,128,16,128) -> 64, 3x3x3).
    """
    kx, ky, kz, ci, co = w_shape
    px, py, pz = padding
    sz = stride[2]
    xo, yo, zo = dy.shape[1], dy.shape[2], dy.shape[3]
    if z_chunk is None:
        z_chunk = _fold_z_chunk(x.shape, kz, x.dtype.itemsize, zo, 4 * FOLD_CHUNK_BYTES, (px, py))
    dw = None
    for z0 in range(0, zo, z_chunk):
        z1 = min(z0 + z_chunk, zo)
        # each chunk starts once the previous one is summed: one chunk's S alive at a time
        src = x if dw is None else after(x, dw)
        xs = jnp.pad(_z_chunk_input(src, z0, z1, kz, sz, pz), ((0, 0), (px, px), (py, py), (0, 0), (0, 0)))
        sp = _z_stacked(xs, kz, sz, 0)  # (B, X', Y', z1 - z0, kz*I)
        b, gx, gy, _, kc = sp.shape
        s2 = sp.reshape(-1, kc)
        d_chunk = jax.lax.slice_in_dim(dy, z0, z1, axis=3)
        rows = []
        for i in range(kx):
            # each row's shifted dy waits for the previous row's matmul: one (N', ky*O) copy alive at a time
            d_src = after(d_chunk, rows[-1]) if rows else d_chunk
            shifted = [
                jnp.pad(d_src, ((0, 0), (i, gx - xo - i), (j, gy - yo - j), (0, 0), (0, 0))).reshape(-1, co)
                for j in range(ky)
            ]
            d = jnp.concatenate(shifted, axis=-1) if ky > 1 else shifted[0]  # (N', ky*O)
            rows.append(_matmul_tn(s2, d))  # (kz*I, ky*O)
        part = jnp.stack(rows)
        dw = part if dw is None else dw + part
    dw = dw.reshape(kx, kz, ci, ky, co)
    return jnp.transpose(dw, (0, 3, 1, 2, 4))


def _conv3d_folded_input_grad(dy: jax.Array, w: jax.Array, padding, z_chunk: int | str | None = "auto") -> jax.Array:
    """``dL/dx`` of :func:`_conv3d_folded` for stride 1 and ``padding <= kernel - 1``: the folded forward conv of
    ``dy`` with the flipped, in/out-swapped kernel and padding ``k - 1 - p``, ``z_chunk`` output slices at a time.

    XLA's transpose of the folded conv instead writes the ``kz*I``-channel gradient of the whole z-stacked input
    and un-stacks it (3x the memory; measured 0.97 s for per-z-tap transposed convs and more for XLA's, vs
    0.79 s for this at (1,128,128,16,128) -> 64, 3x3x3). Written by hand for that speed and memory.
    """
    k = w.shape[:3]
    w_t = jnp.flip(w, (0, 1, 2)).transpose(0, 1, 2, 4, 3)
    return _conv3d_folded_forward(dy, w_t, (1, 1, 1), tuple(kk - 1 - p for kk, p in zip(k, padding)), z_chunk)


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv3d_folded(x: jax.Array, w: jax.Array, stride, padding) -> jax.Array:
    """3-D conv as 2-D convs: the kz input slices stacked into channels, output Z folded into the batch.

    ``x (B, X, Y, Z, I)``, ``w (kx, ky, kz, I, O)``. Exact (same sums in a different order). Runs over chunks of
    output z-slices sized by :data:`FOLD_CHUNK_BYTES` (:func:`_conv3d_folded_forward`). Custom VJP: the input gradient
    :func:`_conv3d_folded_input_grad` for stride 1 (XLA's transposed folded conv otherwise), the weight gradient
    :func:`_conv3d_folded_weight_grad` (z chunks too); the residual is ``x`` itself, not the 3x larger z-stacked
    copy. (A variant summing ``kz`` 2-D convs over z-slices without any stacked copy was slower inside the
    released head's train step.)
    """
    return _conv3d_folded_forward(x, w, stride, padding, "auto")


def _conv3d_folded_fwd(x, w, stride, padding):
    return _conv3d_folded_forward(x, w, stride, padding, "auto"), (x, w)


def _conv3d_folded_bwd(stride, padding, res, dy):
    # Pinned after dy: otherwise XLA:CPU hoists the z-stacking and padding of x (which needs only the forward
    # input) into the forward pass and keeps that 3x larger copy alive until here.
    x, w = after(res, dy)
    if stride[:2] == (1, 1):
        dw = _conv3d_folded_weight_grad(x, dy, w.shape, stride, padding)
    else:  # strided x/y (the ResNet3D downsampling convs): XLA's weight gradient
        (dw,) = jax.vjp(lambda w_: _conv3d_folded_forward(x, w_, stride, padding), w)[1](dy)
    # the input gradient after the weight gradient: the rest of the backward pass waits for dx, so the weight
    # gradient's temporaries are gone before anything upstream allocates its own
    dy_x = after(dy, dw)
    if stride == (1, 1, 1) and all(p <= k - 1 for p, k in zip(padding, w.shape[:3])):
        dx = _conv3d_folded_input_grad(dy_x, w, padding, "auto")
    else:  # strided (the ResNet3D downsampling convs): XLA's transposed conv
        (dx,) = jax.vjp(lambda x_: _conv3d_folded_forward(x_, w, stride, padding), x)[1](dy_x)
    return dx, dw.astype(w.dtype)


_conv3d_folded.defvjp(_conv3d_folded_fwd, _conv3d_folded_bwd)


# Winograd F(m, 3) transforms (Lavin & Gray 2016; interpolation points 0, 1, -1, infinity, plus 2, -2 for m = 4):
# input B^T (m+2, m+2), kernel G (m+2, 3), output A^T (m, m+2).
_WINOGRAD = {
    2: (
        ((1, 0, -1, 0), (0, 1, 1, 0), (0, -1, 1, 0), (0, 1, 0, -1)),
        ((1, 0, 0), (1 / 2, 1 / 2, 1 / 2), (1 / 2, -1 / 2, 1 / 2), (0, 0, 1)),
        ((1, 1, 1, 0), (0, 1, -1, -1)),
    ),
    4: (
        (
            (4, 0, -5, 0, 1, 0),
            (0, -4, -4, 1, 1, 0),
            (0, 4, -4, -1, 1, 0),
            (0, -2, -1, 2, 1, 0),
            (0, 2, -1, -2, 1, 0),
            (0, 4, 0, -5, 0, 1),
        ),
        (
            (1 / 4, 0, 0),
            (-1 / 6, -1 / 6, -1 / 6),
            (-1 / 6, 1 / 6, -1 / 6),
            (1 / 24, 1 / 12, 1 / 6),
            (1 / 24, -1 / 12, 1 / 6),
            (0, 0, 1),
        ),
        ((1, 1, 1, 1, 1, 0), (0, 1, -1, 2, -2, 0), (0, 1, 1, 4, 4, 0), (0, 1, -1, 8, -8, 1)),
    ),
}


def winograd_z_tile(nz: int) -> int | None:
    """Output z-slices per Winograd tile for a Z of ``nz``: 4 (F(4, 3)) when ``nz % 4 == 0``, 2 (F(2, 3)) when
    ``nz`` is even, else ``None`` (no Winograd)."""
    return 4 if nz % 4 == 0 else 2 if nz % 2 == 0 else None


def winograd_z_applies(x_shape, kernel_size, stride, padding, groups=1, dilation=(1, 1, 1)) -> bool:
    """Whether :func:`_conv3d_winograd_z` computes this 3-D conv: z kernel 3 with z padding 1, stride 1, even Z,
    x/y padding at most kernel - 1, no groups or dilation (``Conv(impl="winograd")`` uses ``"fold"`` otherwise)."""
    return (
        len(kernel_size) == 3
        and kernel_size[2] == 3
        and padding[2] == 1
        and tuple(stride) == (1, 1, 1)
        and winograd_z_tile(x_shape[3]) is not None
        and all(p <= k - 1 for p, k in zip(padding[:2], kernel_size[:2]))
        and groups == 1
        and tuple(dilation) == (1, 1, 1)
    )


def _combine(coefs, terms: list[jax.Array]) -> jax.Array:
    """``sum_i coefs[i] * terms[i]``, skipping zero coefficients and multiplying only where ``|c| != 1``."""
    out = None
    for c, t in zip(coefs, terms):
        if c == 0:
            continue
        v = t if c == 1 else -t if c == -1 else t * jnp.asarray(c, t.dtype)
        out = v if out is None else out + v
    return out


def _winograd_input_tiles(x: jax.Array, m: int) -> list[jax.Array]:
    """Winograd F(m, 3) input transform along z: ``(B, X, Y, Z, I)`` -> ``m + 2`` tiles ``(B, Z/m, X, Y, I)``.

    Tile ``i`` is ``sum_k B^T[i, k] d_k`` with ``d_k`` the z-padded input at ``m t + k`` (``t`` the output tile).
    z moves to the front so each tile is a batch of (X, Y) planes for a 2-D conv.
    """
    bt = _WINOGRAD[m][0]
    nz = x.shape[3]
    xp = jnp.pad(jnp.transpose(x, (0, 3, 1, 2, 4)), ((0, 0), (1, 1), (0, 0), (0, 0), (0, 0)))
    d = [jax.lax.slice_in_dim(xp, k, k + nz - m + 1, stride=m, axis=1) for k in range(m + 2)]
    return [_combine(row, d) for row in bt]


def _winograd_weight_tiles(w: jax.Array, m: int) -> list[jax.Array]:
    """Winograd F(m, 3) kernel transform along z: ``(kx, ky, 3, I, O)`` -> ``m + 2`` kernels ``G g``
    ``(kx, ky, I, O)``."""
    g = [w[:, :, k] for k in range(3)]
    return [_combine(row, g) for row in _WINOGRAD[m][1]]


def _conv3d_winograd_z_forward(x: jax.Array, w: jax.Array, padding) -> jax.Array:
    """``x (B, X, Y, Z, I)``, ``w (kx, ky, 3, I, O)``, stride 1, z padding 1 -> ``(B, X', Y', Z, O)``.

    ``m + 2`` 2-D convs over (X, Y) (the tiles' z in the batch), ``p_i = conv(u_i, G g)_i``, then the output
    transform: output z ``m t + j`` is ``sum_i A^T[j, i] p_i``.
    """
    b, nx, ny, nz, _ = x.shape
    m = winograd_z_tile(nz)
    p = []
    for u, g in zip(_winograd_input_tiles(x, m), _winograd_weight_tiles(w, m)):
        y = jax.lax.conv_general_dilated(
            u.reshape(b * (nz // m), nx, ny, u.shape[-1]),
            g,
            window_strides=(1, 1),
            padding=[(padding[0], padding[0]), (padding[1], padding[1])],
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        p.append(y.reshape(b, nz // m, *y.shape[1:]))
    y = jnp.stack([_combine(row, p) for row in _WINOGRAD[m][2]], axis=2)  # (B, Z/m, m, X', Y', O)
    return jnp.transpose(y.reshape(b, nz, *y.shape[3:]), (0, 2, 3, 1, 4))


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv3d_winograd_z(x: jax.Array, w: jax.Array, padding) -> jax.Array:
    """3-D conv with a z kernel of 3 (stride 1, z padding 1, even Z) by Winograd F(m, 3) along z.

    Every tile of ``m`` output z-slices (``m = 4`` when 4 divides Z, else 2; :func:`winograd_z_tile`) takes
    ``m + 2`` 2-D (kx x ky) convs of transformed inputs instead of the ``3 m`` of the direct sum over the z
    taps: 1/2 of the multiply-adds of :func:`_conv3d_folded` for F(4, 3), 2/3 for F(2, 3). Exact in exact
    arithmetic; in float32 the transforms reassociate the sums (F(4, 3) with coefficients up to 8 and 1/24):
    at (1,16,16,16,64) -> 32 against a float64 reference, max / rms error 2.0e-5 / 2.0e-6 for F(4, 3), 4.9e-6 /
    7.7e-7 for F(2, 3), 9.0e-6 / 7.2e-7 for the folded conv (outputs up to 10). The tests compare it with torch,
    gradients included, at the parity tolerances of the fold and XLA convs.

    Hand-written for speed: at (1,128,128,16,128) -> 64, 3x3x3, conv + GroupNorm + ReLU forward and backward
    measured 1.64 s with F(4, 3), 2.05 s with F(2, 3), 3.08 s with ``"fold"`` on the 2-core CPU (one process,
    medians of 4; the VoxDet head's conv branches).

    Custom VJP: the input gradient is the same Winograd conv of ``dy`` with the flipped, in/out-swapped kernel
    (padding ``k - 1 - p``); the weight gradient is Winograd too: the ``m + 2`` weight gradients of the 2-D convs
    (:func:`_conv3d_folded_weight_grad` with a z kernel of 1) against ``A dy`` (the transposed output
    transform), mapped back through ``G^T``. The residual is ``x``; its tiles are recomputed in the backward pass.
    """
    return _conv3d_winograd_z_forward(x, w, padding)


def _conv3d_winograd_z_fwd(x, w, padding):
    return _conv3d_winograd_z_forward(x, w, padding), (x, w)


def _conv3d_winograd_z_bwd(padding, res, dy):
    x, w = after(res, dy)  # as in _conv3d_folded_bwd: the tiles of x are recomputed here, not kept from the forward
    b, nx, ny, nz, ci = x.shape
    kx, ky, _, _, co = w.shape
    m = winograd_z_tile(nz)
    _, g, at = _WINOGRAD[m]
    xo, yo = dy.shape[1], dy.shape[2]
    # dy once into its own buffer: the (m + 2) x kx x ky shifted copies below would each recompute its producer
    # (typically a GroupNorm backward) otherwise
    dyt = materialized(jnp.transpose(dy, (0, 3, 1, 2, 4)).reshape(b, nz // m, m, xo, yo, co))
    dys = [dyt[:, :, j] for j in range(m)]
    dp = [_combine(col, dys) for col in zip(*at)]  # A dy: the cotangent of each 2-D conv's output
    dg = []
    for u, dpi in zip(_winograd_input_tiles(x, m), dp):
        u = after(u, dg[-1]) if dg else u  # one tile's copies alive at a time
        grad = _conv3d_folded_weight_grad(
            u.reshape(b * (nz // m), nx, ny, 1, ci),
            dpi.reshape(b * (nz // m), xo, yo, 1, co),
            (kx, ky, 1, ci, co),
            (1, 1, 1),
            (padding[0], padding[1], 0),
            z_chunk=1,
        )
        dg.append(grad[:, :, 0])
    dw = jnp.stack([_combine(col, dg) for col in zip(*g)], axis=2)  # G^T: back to the 3 z taps
    w_t = jnp.flip(w, (0, 1, 2)).transpose(0, 1, 2, 4, 3)
    pad_t = (kx - 1 - padding[0], ky - 1 - padding[1], 1)
    dx = _conv3d_winograd_z_forward(after(dy, dw), w_t, pad_t)
    return dx, dw.astype(w.dtype)


_conv3d_winograd_z.defvjp(_conv3d_winograd_z_fwd, _conv3d_winograd_z_bwd)


class Conv2d(Conv):
    """2-D convolution on ``(B, H, W, C)``; torch ``nn.Conv2d``. See :class:`Conv`."""

    def __init__(self, in_channels, out_channels, kernel_size, **kw):
        super().__init__(in_channels, out_channels, kernel_size, ndim=2, **kw)


class Conv3d(Conv):
    """3-D convolution on ``(B, X, Y, Z, C)``; torch ``nn.Conv3d`` (``D, H, W`` = ``X, Y, Z``). See :class:`Conv`."""

    def __init__(self, in_channels, out_channels, kernel_size, **kw):
        super().__init__(in_channels, out_channels, kernel_size, ndim=3, **kw)


class Linear(nnx.Module):
    """``y = x @ W + b`` on the last axis; torch ``nn.Linear`` (weight ``(O, I)`` there, ``(I, O)`` here)."""

    TORCH_LAYOUT = {
        "weight": ("weight", linear_weight_from_torch, linear_weight_to_torch),
        "bias": ("bias", _identity, _identity),
    }

    def __init__(self, in_features: int, out_features: int, *, use_bias: bool = True, rngs: nnx.Rngs):
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nnx.Param(_torch_default_uniform(rngs.params(), (in_features, out_features), in_features))
        self.bias = nnx.Param(_torch_default_uniform(rngs.params(), (out_features,), in_features)) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.shape[-1] != self.in_features:
            raise ValueError(f"Linear expects x with last axis {self.in_features}, got {x.shape}")
        y = x @ self.weight[...].astype(x.dtype)
        if self.bias is not None:
            y = y + self.bias[...].astype(y.dtype)
        return y


# ----------------------------------------------------------------------------------------------------------
# normalisation


class GroupNorm(nnx.Module):
    """GroupNorm over the channel-last axis; torch ``nn.GroupNorm(num_groups, C, eps=1e-5)``.

    Statistics per sample and group over all spatial positions and the group's channels, two-pass variance
    (mean first, then the mean squared deviation), computed in float32 whatever the input dtype.
    ``x (B, ..., C)`` -> same shape and dtype.
    """

    TORCH_LAYOUT = {
        "weight": ("weight", _identity, _identity),
        "bias": ("bias", _identity, _identity),
    }

    def __init__(self, num_groups: int, num_channels: int, *, eps: float = 1e-5, rngs: nnx.Rngs | None = None):
        if num_channels % num_groups:
            raise ValueError(f"num_channels ({num_channels}) must be divisible by num_groups ({num_groups})")
        self.num_groups = num_groups
        self.num_channels = num_channels
        self.eps = eps
        self.weight = nnx.Param(jnp.ones((num_channels,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_channels,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.shape[-1] != self.num_channels:
            raise ValueError(f"GroupNorm expects {self.num_channels} channels, got x of shape {x.shape}")
        return group_norm(x, self.weight[...], self.bias[...], self.num_groups, self.eps)


def _gn_stats(x3: jax.Array, num_groups: int, eps: float) -> tuple[jax.Array, jax.Array]:
    """Per-channel broadcasts ``(B, C)`` of the group mean and ``1/sqrt(var + eps)`` of ``x3 (B, N, C)`` float32.

    Two-pass: per-channel sums -> group mean; per-channel sums of squared deviations from it -> group variance.
    """
    b, n, c = x3.shape
    cg = c // num_groups
    count = n * cg
    mean_g = jnp.einsum("bnc->bc", x3).reshape(b, num_groups, cg).sum(-1) / count
    mean_c = jnp.repeat(mean_g, cg, axis=1)
    d = x3 - mean_c[:, None, :]
    var_g = jnp.einsum("bnc,bnc->bc", d, d).reshape(b, num_groups, cg).sum(-1) / count
    return mean_c, jnp.repeat(jax.lax.rsqrt(var_g + eps), cg, axis=1)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _group_norm_f32(x3: jax.Array, weight: jax.Array, bias: jax.Array, num_groups: int, eps: float) -> jax.Array:
    return _group_norm_f32_fwd(x3, weight, bias, num_groups, eps)[0]


def _group_norm_f32_fwd(x3, weight, bias, num_groups, eps):
    mean_c, rstd_c = _gn_stats(x3, num_groups, eps)
    return (x3 - mean_c[:, None]) * (rstd_c * weight)[:, None] + bias, (x3, weight, mean_c, rstd_c)


def _group_norm_f32_bwd(num_groups, eps, res, g):
    x3, weight, mean_c, rstd_c = res
    b, n, c = x3.shape
    cg = c // num_groups
    count = n * cg
    xhat = (x3 - mean_c[:, None]) * rstd_c[:, None]
    sum_g = jnp.einsum("bnc->bc", g)  # per channel: sum g, sum g * xhat
    sum_gx = jnp.einsum("bnc,bnc->bc", g, xhat)
    # group means of dxhat = g * w and of dxhat * xhat, broadcast back to channels
    m1 = jnp.repeat((sum_g * weight).reshape(b, num_groups, cg).sum(-1), cg, axis=1) / count
    m2 = jnp.repeat((sum_gx * weight).reshape(b, num_groups, cg).sum(-1), cg, axis=1) / count
    dx = rstd_c[:, None] * (g * weight - m1[:, None] - xhat * m2[:, None])
    return dx, sum_gx.sum(0), sum_g.sum(0)


_group_norm_f32.defvjp(_group_norm_f32_fwd, _group_norm_f32_bwd)


def group_norm(x: jax.Array, weight: jax.Array, bias: jax.Array, num_groups: int, eps: float = 1e-5) -> jax.Array:
    """Functional GroupNorm, channel-last: ``x (B, ..., C)``, ``weight``/``bias`` ``(C,)`` -> ``x.shape``, ``x.dtype``.

    torch ``F.group_norm`` (biased variance, two-pass), computed in float32. Hand-written VJP: every statistic,
    forward and backward, is a per-channel sum over the ``(B, N, C)`` view (contiguous, vectorised over C) reduced
    to groups afterwards, and the backward pass needs only two of them (``sum g`` and ``sum g * xhat``, which are
    also the bias and weight gradients). Autodiff of the grouped ``(B, N, G, C/G)`` formulation reduces over
    strided axes and was ~3x slower (measured fwd+bwd at (1,128,128,16,128): 223 ms vs 67 ms).
    """
    b, c = x.shape[0], x.shape[-1]
    x3 = x.astype(jnp.float32).reshape(b, -1, c)
    y = _group_norm_f32(x3, weight.astype(jnp.float32), bias.astype(jnp.float32), int(num_groups), float(eps))
    return y.reshape(x.shape).astype(x.dtype)


class BatchNorm(nnx.Module):
    """BatchNorm over the channel-last axis with torch semantics (``nn.BatchNorm1d/3d``, eps 1e-5, momentum 0.1).

    Training (``use_running_average=False``, set by ``model.train()``): normalise with the biased batch
    variance over every axis but the last, and update ``running_mean``/``running_var`` with momentum and the
    *unbiased* variance, as torch does; ``num_batches_tracked`` counts updates. Eval (``model.eval()``): use the
    running statistics. ``mask`` (broadcastable to ``x.shape[:-1]``) restricts the batch statistics to valid
    entries (padded LiDAR points); under a sharded ``jit`` the statistics are global, i.e. SyncBatchNorm.
    """

    TORCH_LAYOUT = {
        "weight": ("weight", _identity, _identity),
        "bias": ("bias", _identity, _identity),
        "running_mean": ("running_mean", _identity, _identity),
        "running_var": ("running_var", _identity, _identity),
        "num_batches_tracked": ("num_batches_tracked", _identity, _identity),
    }

    def __init__(
        self,
        num_features: int,
        *,
        eps: float = 1e-5,
        momentum: float = 0.1,
        use_running_average: bool = False,
        rngs: nnx.Rngs | None = None,
    ):
        self.num_features = num_features
        self.eps = eps
        self.momentum = momentum
        self.use_running_average = use_running_average
        self.weight = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))
        self.running_mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.running_var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))
        self.num_batches_tracked = nnx.BatchStat(jnp.zeros((), jnp.int32))

    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        if x.shape[-1] != self.num_features:
            raise ValueError(f"BatchNorm expects {self.num_features} channels, got x of shape {x.shape}")
        axes = tuple(range(x.ndim - 1))
        xf = x.astype(jnp.float32)
        if self.use_running_average:
            mean, var = self.running_mean[...], self.running_var[...]
        else:
            if mask is None:
                n = jnp.asarray(np.prod(x.shape[:-1]), jnp.float32)
                mean = jnp.mean(xf, axis=axes)
                var = jnp.mean(jnp.square(xf - mean), axis=axes)
            else:
                m = jnp.broadcast_to(mask, x.shape[:-1]).astype(jnp.float32)[..., None]
                n = jnp.maximum(jnp.sum(m), 1.0)
                mean = jnp.sum(xf * m, axis=axes) / n
                var = jnp.sum(jnp.square(xf - mean) * m, axis=axes) / n
            unbiased = var * n / jnp.maximum(n - 1.0, 1.0)
            mom = self.momentum
            self.running_mean[...] = (1 - mom) * self.running_mean[...] + mom * jax.lax.stop_gradient(mean)
            self.running_var[...] = (1 - mom) * self.running_var[...] + mom * jax.lax.stop_gradient(unbiased)
            self.num_batches_tracked[...] = self.num_batches_tracked[...] + 1
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps) * self.weight[...] + self.bias[...]
        return y.astype(x.dtype)


# ----------------------------------------------------------------------------------------------------------
# stochastic depth, containers


class DropPath(nnx.Module):
    """Stochastic depth per sample (timm ``DropPath``): zero whole samples with prob ``rate``, scale by 1/keep.

    Active only in training (``deterministic=False``, set by ``model.train()``); identity when ``rate == 0``.
    Uses the ``dropout`` RNG stream.
    """

    def __init__(self, rate: float, *, rngs: nnx.Rngs | None = None, deterministic: bool = False):
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"DropPath rate must be in [0, 1), got {rate}")
        self.rate = float(rate)
        self.deterministic = deterministic
        self.rngs = rngs["dropout"].fork() if (rngs is not None and rate > 0) else nnx.data(None)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.deterministic or self.rate == 0.0:
            return x
        if self.rngs is None:
            raise ValueError("DropPath with rate > 0 needs rngs (a 'dropout' stream) to train")
        keep = 1.0 - self.rate
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        mask = jax.random.bernoulli(self.rngs(), keep, shape)
        return jnp.where(mask, x / keep, 0).astype(x.dtype)


class Sequential(nnx.Module):
    """Calls its children in order; children are named ``"0"``, ``"1"``, ... as in torch ``nn.Sequential``.

    Entries may be parameter-free callables (e.g. ``relu``) so the indices of parametrised children match the
    torch state_dict keys (``bbox_convs.0.3.weight`` is child ``"3"``).
    """

    def __init__(self, *layers: Callable):
        self.num_layers = len(layers)
        for i, layer in enumerate(layers):
            setattr(self, str(i), layer)

    def __getitem__(self, i: int):
        return getattr(self, str(i))

    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.num_layers):
            x = getattr(self, str(i))(x)
        return x


def relu(x: jax.Array) -> jax.Array:
    """``nn.ReLU``."""
    return jax.nn.relu(x)


class ConvModule(nnx.Module):
    """mmcv ``ConvModule``: conv -> norm -> act, with torch key names ``conv``, ``bn`` / ``gn``.

    ``norm`` is ``"bn"`` (BatchNorm, eps 1e-5, momentum 0.1), ``"gn"`` (GroupNorm(``num_groups``) eps 1e-5)
    or ``None``. When a norm is present the conv has no bias. Conv weights use mmcv's init (kaiming normal,
    fan_out, relu), norms weight 1 bias 0. ``act`` is ``"relu"`` or ``None``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        *,
        ndim: int = 3,
        stride: int = 1,
        padding: int = 0,
        norm: str | None = "gn",
        num_groups: int = 32,
        act: str | None = "relu",
        conv_impl: str = "xla",
        rngs: nnx.Rngs,
    ):
        if norm not in ("bn", "gn", None):
            raise ValueError(f"norm must be 'bn', 'gn' or None, got {norm!r}")
        if act not in ("relu", None):
            raise ValueError(f"act must be 'relu' or None, got {act!r}")
        impl = conv_impl if ndim == 3 else "xla"
        self.conv = Conv(
            in_channels,
            out_channels,
            kernel_size,
            ndim=ndim,
            stride=stride,
            padding=padding,
            use_bias=norm is None,
            init="kaiming_fan_out",
            impl=impl,
            rngs=rngs,
        )
        self.norm_name = norm
        if norm == "bn":
            self.bn = BatchNorm(out_channels)
        elif norm == "gn":
            self.gn = GroupNorm(min(num_groups, out_channels), out_channels)
        self.act = act

    def __call__(self, x: jax.Array) -> jax.Array:
        x = self.conv(x)
        if self.norm_name == "bn":
            x = self.bn(x)
        elif self.norm_name == "gn":
            x = self.gn(x)
        if self.act == "relu":
            x = jax.nn.relu(x)
        return x


def count_params(module: nnx.Module) -> int:
    """Number of trainable parameters (``nnx.Param`` leaves), like ``sum(p.numel() for p in m.parameters())``."""
    state = nnx.state(module, nnx.Param)
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(state)))


def assert_channels_last(x: jax.Array, rank: int, channels: int, name: str) -> None:
    """Raise ``ValueError`` unless ``x`` has ``rank`` dims and ``channels`` in the last one."""
    if x.ndim != rank or x.shape[-1] != channels:
        raise ValueError(f"{name} must have rank {rank} with {channels} channels last, got shape {x.shape}")
    chex.assert_rank(x, rank)


# ----------------------------------------------------------------------------------------------------------
# rematerialisation


def _remat_after_cotangent(fn: Callable) -> Callable:
    """``fn(*args) -> (y, aux)`` whose VJP recomputes ``fn``'s forward pass from its saved inputs, pinned after
    the cotangent of ``y`` (``aux``: non-differentiated outputs such as updated batch statistics).

    Same numbers as ``jax.checkpoint(fn)``; the difference is scheduling. ``jax.checkpoint`` only keeps XLA from
    merging the recomputation with the original forward pass (CSE); XLA:CPU's scheduler still runs every
    recomputation as early as its inputs allow -- i.e. during the forward pass -- and keeps all of their outputs
    alive until the backward pass, which undoes the memory saving (measured on the released head's
    forward+loss+backward: 11.9 GB temporaries with ``nnx.remat`` vs 11.6 GB without). Here the saved inputs
    are made data-dependent on the incoming cotangent (:func:`~voxdet_jax.ops.schedule.after`), so no
    recomputation can start before the backward pass reaches it.
    """

    @jax.custom_vjp
    def call(*args):
        return fn(*args)

    def fwd(*args):
        return fn(*args), args

    def bwd(args, g):
        return jax.vjp(fn, *after(args, g[0]))[1](g)

    call.defvjp(fwd, bwd)
    return call


def remat_call(module: nnx.Module, *args: jax.Array, **kwargs) -> jax.Array:
    """``module(*args, **kwargs)`` with its activations recomputed in the backward pass (``jax.checkpoint``).

    Only the module's state and the array ``args`` are saved for the backward pass; the recomputation is pinned
    after the incoming cotangent (see :func:`_remat_after_cotangent`), so the saving survives XLA:CPU's
    scheduler -- ``nnx.remat`` / ``jax.checkpoint`` alone do not (their recomputations get hoisted into the
    forward pass). ``kwargs`` are static (e.g. ``sampler="official"``). State the call updates (BatchNorm
    running statistics in training) is written back to ``module`` as the plain call would; the recomputation
    runs from the state as it was before the call, so it sees the same inputs. Official counterpart:
    ``torch.utils.checkpoint.checkpoint`` (``with_cp=True``).
    """
    graphdef, params, rest = nnx.split(module, nnx.Param, ...)

    def apply(p, r, *xs):
        m = nnx.merge(graphdef, p, jax.tree.map(lambda v: v, r))  # fresh Variables at this trace level
        y = m(*xs, **kwargs)
        return y, nnx.split(m, nnx.Param, ...)[2]

    y, new_rest = _remat_after_cotangent(apply)(params, rest, *args)
    if jax.tree.leaves(rest):
        nnx.update(module, new_rest)
    return y
