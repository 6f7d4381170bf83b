"""3-D (and N-d) convolutions, channel-last, as pure functions: XLA's, depth-folded and Winograd along z.

:func:`conv` is the one entry point (torch ``F.conv{1,2,3}d`` semantics, zero padding, groups, dilation); its
``impl`` picks how a 3-D conv runs (``voxdet_jax.choices.CONV_IMPLS``): ``"xla"`` (``lax.conv_general_dilated``
on the 5-D input), ``"fold"`` (:func:`conv3d_folded`: the kz taps stacked into channels, Z folded into the
batch, one 2-D conv) or ``"winograd"`` (:func:`conv3d_winograd_z`: Winograd F(4, 3) / F(2, 3) along z where
it applies, ``"fold"`` elsewhere). The same numbers up to float32 reassociation. ``"fold"`` and ``"winograd"``
carry hand-written VJPs written for XLA:CPU (see ``docs/performance.md``). Weights are ``(k..., I // groups, O)``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp

from voxdet_jax.choices import CONV_IMPLS, check_choice
from voxdet_jax.ops.schedule import after, materialized

__all__ = [
    "FOLD_CHUNK_BYTES",
    "FOLD_MAX_CHUNKS",
    "conv",
    "conv3d_folded",
    "conv3d_winograd_z",
    "conv_transpose",
    "ntuple",
    "winograd_z_applies",
    "winograd_z_tile",
]

_DIMENSION_NUMBERS = {1: ("NWC", "WIO", "NWC"), 2: ("NHWC", "HWIO", "NHWC"), 3: ("NDHWC", "DHWIO", "NDHWC")}


def ntuple(v: int | Sequence[int], n: int, name: str) -> tuple[int, ...]:
    """``v`` as ``n`` ints (an int repeated); ``ValueError`` naming ``name`` for a sequence of another length."""
    if isinstance(v, int):
        return (v,) * n
    v = tuple(int(i) for i in v)
    if len(v) != n:
        raise ValueError(f"{name} must be an int or a sequence of {n} ints, got {v}")
    return v


def conv(
    x: jax.Array,
    w: jax.Array,
    *,
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] = 0,
    dilation: int | Sequence[int] = 1,
    groups: int = 1,
    impl: str = "xla",
) -> jax.Array:
    """N-d convolution without bias, channel-last; torch ``F.conv1d/2d/3d(x, w, None, stride, padding, dilation,
    groups)`` (weight ``(O, I // groups, k...)`` there).

    Args:
      x: ``(B, *spatial, I)`` with 1 to 3 spatial axes, float.
      w: ``(*kernel, I // groups, O)``, same float dtype as ``x``.
      stride, padding, dilation: ints or per-axis tuples (torch's symmetric integer padding).
      groups: grouped convolution.
      impl: one of ``CONV_IMPLS``; only 3-D convs without groups or dilation use ``"fold"`` / ``"winograd"``,
        the rest run as ``"xla"``. A 1x1(x1) conv (stride 1, no padding, no groups) is one matmul whatever
        ``impl``.

    Returns ``(B, *spatial_out, O)`` in ``x.dtype``.
    """
    check_choice("impl", impl, CONV_IMPLS)
    nd = x.ndim - 2
    if nd not in _DIMENSION_NUMBERS or w.ndim != x.ndim:
        raise ValueError(f"x must be (B, 1 to 3 spatial axes, C) and w of the same rank, got {x.shape} and {w.shape}")
    if w.shape[-2] * groups != x.shape[-1]:
        raise ValueError(f"w {w.shape} needs x with {w.shape[-2] * groups} channels (groups={groups}), got {x.shape}")
    kernel = tuple(w.shape[:nd])
    stride, padding = ntuple(stride, nd, "stride"), ntuple(padding, nd, "padding")
    dilation = ntuple(dilation, nd, "dilation")
    ones = (1,) * nd
    if kernel == ones and stride == ones and padding == (0,) * nd and groups == 1:
        # a pointwise conv is one (N, I) @ (I, O) matmul, whose backward is two plain matmuls
        ci, co = w.shape[-2], w.shape[-1]
        return (x.reshape(-1, ci) @ w.reshape(ci, co)).reshape(x.shape[:-1] + (co,))
    if impl == "winograd" and nd == 3 and winograd_z_applies(x.shape, kernel, stride, padding, groups, dilation):
        return conv3d_winograd_z(x, w, padding)
    if impl in ("fold", "winograd") and nd == 3 and groups == 1 and dilation == ones:
        return conv3d_folded(x, w, stride, padding)
    return jax.lax.conv_general_dilated(
        x,
        w,
        window_strides=stride,
        padding=[(p, p) for p in padding],
        rhs_dilation=dilation,
        dimension_numbers=_DIMENSION_NUMBERS[nd],
        feature_group_count=groups,
    )


def conv_transpose(
    x: jax.Array,
    w: jax.Array,
    *,
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] = 0,
    output_padding: int | Sequence[int] = 0,
    impl: str = "xla",
) -> jax.Array:
    """N-d transposed convolution without bias, channel-last; torch ``F.conv_transpose1d/2d/3d(x, w, None,
    stride, padding, output_padding)`` with groups 1 and dilation 1 (weight ``(I, O, k...)`` there).

    Args:
      x: ``(B, *spatial, I)`` with 1 to 3 spatial axes, float.
      w: ``(*kernel, I, O)`` (the torch weight ``(I, O, k...)`` moved channel-last, not flipped).
      stride, padding, output_padding: ints or per-axis tuples; ``output_padding < stride`` as in torch.
      impl: a 3-D transposed conv with a stride > 1 runs as one stride-1 conv per output phase
        (:func:`_conv_transpose_phases`), each with this :func:`conv` ``impl``; otherwise unused.

    Returns ``(B, *spatial_out, O)`` with ``out = (in - 1) * stride - 2 * padding + k + output_padding``: the
    gradient of the strided conv, i.e. an input-dilated conv with the spatially flipped kernel (1-D / 2-D, and
    3-D with stride 1, run as exactly that).
    """
    check_choice("impl", impl, CONV_IMPLS)
    nd = x.ndim - 2
    if nd not in _DIMENSION_NUMBERS or w.ndim != x.ndim:
        raise ValueError(f"x must be (B, 1 to 3 spatial axes, C) and w of the same rank, got {x.shape} and {w.shape}")
    if w.shape[-2] != x.shape[-1]:
        raise ValueError(f"w {w.shape} needs x with {w.shape[-2]} channels, got {x.shape}")
    kernel = tuple(w.shape[:nd])
    stride, padding = ntuple(stride, nd, "stride"), ntuple(padding, nd, "padding")
    output_padding = ntuple(output_padding, nd, "output_padding")
    for s_, op in zip(stride, output_padding, strict=True):
        if not 0 <= op < s_:
            raise ValueError(f"output_padding must be in [0, stride), got {output_padding} with stride {stride}")
    for k, p in zip(kernel, padding, strict=True):
        if not 0 <= p <= k - 1:
            raise ValueError(f"padding must be in [0, kernel_size - 1], got {padding} with kernel {kernel}")
    if nd == 3 and any(s_ > 1 for s_ in stride):
        return _conv_transpose_phases(x, w, stride, padding, output_padding, impl)
    return _conv_transpose_dilated(x, w, stride, padding, output_padding)


def _conv_transpose_dilated(x: jax.Array, w: jax.Array, stride, padding, output_padding) -> jax.Array:
    """:func:`conv_transpose` as one input-dilated (``lhs_dilation``) conv with the flipped kernel."""
    nd = x.ndim - 2
    kernel = tuple(w.shape[:nd])
    flipped = jnp.flip(w, axis=tuple(range(nd)))
    return jax.lax.conv_general_dilated(
        x,
        flipped,
        window_strides=(1,) * nd,
        padding=[(k - 1 - p, k - 1 - p + op) for k, p, op in zip(kernel, padding, output_padding, strict=True)],
        lhs_dilation=stride,
        dimension_numbers=_DIMENSION_NUMBERS[nd],
    )


def _conv_transpose_phases(x: jax.Array, w: jax.Array, stride, padding, output_padding, impl: str) -> jax.Array:
    """:func:`conv_transpose` as ``prod(stride)`` stride-1 convs, one per output phase (sub-pixel decomposition).

    Along an axis with stride ``s`` the un-cropped output ``full[m * s + r] = sum_t x[m - t] * w[r + t * s]`` is,
    for each phase ``r < s``, an ordinary stride-1 conv of ``x`` with the sub-kernel ``w[r::s]`` (flipped, zero
    padding); the phases interleave into ``full``, which is cropped by ``padding`` (and zero-extended by
    ``output_padding`` where it reaches past the last input's taps). Every weight tap is used once per input
    position, so the work is that of a dense conv over the input, with no zero-dilated input: XLA:CPU runs the
    input-dilated form of a 3-D transposed conv (like the input gradient of a strided 3-D ``"xla"`` conv) far
    slower than a plain conv of the same size; the phase convs' gradients are plain convs again. Same numbers as
    :func:`_conv_transpose_dilated` up to float32 reassociation.
    """
    nd = x.ndim - 2
    b, spatial, co = x.shape[0], x.shape[1:-1], w.shape[-1]
    kernel = w.shape[:nd]
    out = [(n - 1) * s - 2 * p + k + op for n, s, p, k, op in zip(spatial, stride, padding, kernel, output_padding)]
    phase_len = [-(-((n - 1) * s + k) // s) for n, s, k in zip(spatial, stride, kernel)]  # ceil(full / s)
    phases = []
    for r in itertools.product(*(range(s) for s in stride)):
        sub = w[tuple(slice(ri, None, si) for ri, si in zip(r, stride))]
        taps = sub.shape[:nd]
        if 0 in taps:  # kernel smaller than the stride: this phase gets no tap
            phases.append(jnp.zeros((b, *phase_len, co), x.dtype))
            continue
        pads = [(0, 0)] + [(t - 1, m - n) for t, m, n in zip(taps, phase_len, spatial)] + [(0, 0)]
        phases.append(conv(jnp.pad(x, pads), jnp.flip(sub, axis=tuple(range(nd))), impl=impl))
    y = jnp.stack(phases, axis=1).reshape(b, *stride, *phase_len, co)
    perm = [0] + [a for i in range(nd) for a in (1 + nd + i, 1 + i)] + [1 + 2 * nd]  # (B, m0, r0, m1, r1, ..., O)
    y = jnp.transpose(y, perm).reshape(b, *(m * s for m, s in zip(phase_len, stride)), co)
    extend = [max(0, p + o - m * s) for p, o, m, s in zip(padding, out, phase_len, stride)]
    if any(extend):
        y = jnp.pad(y, [(0, 0)] + [(0, e) for e in extend] + [(0, 0)])
    return y[(slice(None),) + tuple(slice(p, p + o) for p, o in zip(padding, out))]


def _z_stacked(x: jax.Array, kz: int, sz: int, pz: int) -> jax.Array:
    """``(B, X, Y, Z, I)`` -> ``(B, X, Y, Zo, kz*I)``: for every output z the kz input slices it reads (z padded by
    ``pz``, stride ``sz``), stacked channel-major in ``(dz, I)`` order to match ``w.reshape(kx, ky, kz*I, O)``."""
    nz = x.shape[3]
    zo = (nz + 2 * pz - kz) // sz + 1
    xp = jnp.pad(x, ((0, 0), (0, 0), (0, 0), (pz, pz), (0, 0))) if pz else x
    taps = [jax.lax.slice_in_dim(xp, dz, dz + sz * (zo - 1) + 1, stride=sz, axis=3) for dz in range(kz)]
    return jnp.concatenate(taps, axis=-1) if kz > 1 else taps[0]


FOLD_CHUNK_BYTES = 32 << 20
"""Target size of one chunk's z-stacked copy in :func:`conv3d_folded`'s forward and input gradient (the weight
gradient takes 4x that); the number of chunks is capped at :data:`FOLD_MAX_CHUNKS`. Small volumes run in one
chunk (one 2-D conv), the released head's 3x3x3 128 -> 64 conv at 128x128x16 in 16. Chunks trade compile time
for peak memory (``docs/performance.md``)."""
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
    the 2-D conv makes of its input internally to ``cz`` slices. ``"auto"``: from :data:`FOLD_CHUNK_BYTES`;
    ``None``: one call (the form autodiff differentiates for strided convs).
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
    one of 2 cores mostly idle; as a batch of 2, each core takes one half. Same sums in two partial sums.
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
    """``dL/dw`` of :func:`conv3d_folded` for x/y stride 1 as ``kx`` matmuls over the padded grid per z chunk.

    ``dw[i, j] = sum_q S[q] dy[q - (i, j)]`` with ``S`` the z-stacked, x/y-padded input ``(B, X', Y', Zo, kz*I)``
    and ``dy`` zero-padded into that grid at offset ``(i, j)``. Shifting the narrow ``dy`` (``O`` channels)
    instead of slicing ``kx*ky`` windows out of the ``kz*I``-channel ``S`` keeps the transient memory at one
    copy of ``S`` plus ``ky`` shifted ``dy``; per ``i`` one matmul ``S^T (kz*I, N') @ [dy_i0 .. dy_i(ky-1)]``.
    The sum runs over chunks of ``z_chunk`` output z-slices (default from :data:`FOLD_CHUNK_BYTES`), one after
    the other, so ``S`` exists for one chunk at a time. Written by hand because XLA:CPU's weight gradient of the
    folded 2-D conv is slower and keeps more memory.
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
    """``dL/dx`` of :func:`conv3d_folded` for stride 1 and ``padding <= kernel - 1``: the folded forward conv of
    ``dy`` with the flipped, in/out-swapped kernel and padding ``k - 1 - p``, ``z_chunk`` output slices at a time.

    XLA's transpose of the folded conv instead writes the ``kz*I``-channel gradient of the whole z-stacked input
    and un-stacks it (3x the memory, and slower).
    """
    k = w.shape[:3]
    w_t = jnp.flip(w, (0, 1, 2)).transpose(0, 1, 2, 4, 3)
    return _conv3d_folded_forward(dy, w_t, (1, 1, 1), tuple(kk - 1 - p for kk, p in zip(k, padding)), z_chunk)


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv3d_folded(x: jax.Array, w: jax.Array, stride, padding) -> jax.Array:
    """3-D conv as 2-D convs: the kz input slices stacked into channels, output Z folded into the batch.

    ``x (B, X, Y, Z, I)``, ``w (kx, ky, kz, I, O)`` (same float dtype), ``stride`` / ``padding`` 3-tuples ->
    ``(B, X', Y', Z', O)``; torch ``F.conv3d`` without groups or dilation. Exact (same sums in a different
    order). Runs over chunks of output z-slices sized by :data:`FOLD_CHUNK_BYTES` (:func:`_conv3d_folded_forward`).
    Custom VJP: the input gradient :func:`_conv3d_folded_input_grad` for stride 1 (XLA's transposed folded conv
    otherwise), the weight gradient :func:`_conv3d_folded_weight_grad` (z chunks too); the residual is ``x``
    itself, not the 3x larger z-stacked copy.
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


conv3d_folded.defvjp(_conv3d_folded_fwd, _conv3d_folded_bwd)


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
    """Whether :func:`conv3d_winograd_z` computes this 3-D conv: z kernel 3 with z padding 1, stride 1, even Z,
    x/y padding at most kernel - 1, no groups or dilation (:func:`conv` with ``impl="winograd"`` uses ``"fold"`` otherwise)."""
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
def conv3d_winograd_z(x: jax.Array, w: jax.Array, padding) -> jax.Array:
    """3-D conv with a z kernel of 3 (stride 1, z padding 1, even Z) by Winograd F(m, 3) along z.

    Every tile of ``m`` output z-slices (``m = 4`` when 4 divides Z, else 2; :func:`winograd_z_tile`) takes
    ``m + 2`` 2-D (kx x ky) convs of transformed inputs instead of the ``3 m`` of the direct sum over the z
    taps: 1/2 of the multiply-adds of :func:`conv3d_folded` for F(4, 3), 2/3 for F(2, 3). Exact in exact
    arithmetic; in float32 the transforms reassociate the sums (F(4, 3) with coefficients up to 8 and 1/24), a
    few 1e-6 relative (``docs/performance.md``); tested against torch, gradients included, at the parity
    tolerances of the fold and XLA convs. ``x (B, X, Y, Z, I)``, ``w (kx, ky, 3, I, O)``, ``padding`` a 3-tuple
    -> ``(B, X', Y', Z, O)`` in ``x.dtype`` (check :func:`winograd_z_applies` first).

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


conv3d_winograd_z.defvjp(_conv3d_winograd_z_fwd, _conv3d_winograd_z_bwd)
