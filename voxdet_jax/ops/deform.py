"""Deformable 2-D convolution (DCNv1 / DCNv2) by bilinear gather, channel-last.

torch counterpart: ``torchvision.ops.deform_conv2d`` / ``torchvision.ops.DeformConv2d`` (and mmcv's ``DCN``, which
uses the same offset convention). The official VoxDet code uses it in ``TPVDecoupleModule`` (3x3, padding 1,
DCNv1, one offset group, no bias; spec section 1.5) and, with ``groups=4``, in the camera ``DepthNet``.

Layout differences from torch (the numbers are identical):

* activations are channel-last ``(B, H, W, C)`` instead of ``(N, C, H, W)``;
* ``offset`` is ``(B, Ho, Wo, 2 * offset_groups * kh * kw)``; the channel order is torchvision's: channel
  ``g * 2K + 2k`` is ``dy`` (along H) and ``g * 2K + 2k + 1`` is ``dx`` (along W) of kernel tap
  ``k = i * kw + j`` (row-major) of offset group ``g``;
* ``mask`` (DCNv2) is ``(B, Ho, Wo, offset_groups * kh * kw)``, channel ``g * K + k``;
* ``weight`` is HWIO ``(kh, kw, Cin // groups, Cout)`` (flax layout; torch's OIHW is ``w.transpose(2, 3, 1, 0)``).

Sampling rule (torchvision's): tap ``(i, j)`` of output pixel ``(ho, wo)`` samples
``(ho * sh - ph + i * dh + dy, wo * sw - pw + j * dw + dx)`` bilinearly; a corner outside the image contributes 0
and the other corner weights are NOT renormalised (so a sample with ``h <= -1`` or ``h >= H`` is exactly 0).

Implementation (hand-written for speed; numbers in ``experiments/bench_ops.py``): the four bilinear corners of
every tap are gathered as rows of ``Cin // offset_groups`` contiguous channels from the image flattened to
``(B * H * W * offset_groups, Cin // offset_groups)``, combined with their weights into an im2col tile
``(pixels, kh * kw * Cin)`` and contracted with the weight reshaped to ``(kh * kw * Cin, Cout)`` in one matmul.
The default ``impl="vjp"`` runs this as a ``lax.scan`` over blocks of ``block_pixels`` output pixels with a
``jax.custom_vjp`` whose backward, per block, re-gathers the corners, forms ``d_cols = g @ W^T`` once, accumulates
``d_weight += cols^T @ g``, scatter-adds the 4 weighted copies of ``d_cols`` into ``d_x`` (``.at[].add``) and
takes ``d_offset`` / ``d_mask`` from the per-corner row dots ``<d_cols, x[corner]>``. Nothing image-sized beyond
``x``, ``d_x`` and per-sample scalars is ever materialised (why: ``docs/performance.md``). ``impl="autodiff"`` differentiates the unblocked forward with plain JAX autodiff (tested to agree; it keeps
the 4 gathered corner tensors as residuals, so it is slower and uses ~10x the memory on CPU).

GPU note (not measured here, no device was available): jaxlib 0.10.2-0.11.0 lowers f32 scatter-add on GPU to a
CAS loop, and ``d_x`` is a scatter-add, so the backward may be slow on GPU; off CPU the default is one block.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["deform_conv2d", "deform_conv2d_output_size"]

IntOrPair = int | Sequence[int]

# output pixels per block of the scan on CPU: keeps the (block * kh * kw, Cin) im2col tile and its 4 corner
# gathers cache-sized (measured on the 2-core benchmark VM: 256..2048 are all within noise of each other)
_DEFAULT_BLOCK_CPU = 1024


def _pair(v: IntOrPair, name: str, minimum: int) -> tuple[int, int]:
    if isinstance(v, (int, np.integer)):
        out = (int(v), int(v))
    else:
        try:
            out = tuple(int(a) for a in v)
        except TypeError:
            raise ValueError(f"{name} must be an int or a pair of ints, got {v!r}") from None
        if len(out) != 2:
            raise ValueError(f"{name} must be an int or a pair of ints, got {v!r}")
    if min(out) < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v!r}")
    return out  # type: ignore[return-value]


def deform_conv2d_output_size(
    size: tuple[int, int],
    kernel: tuple[int, int],
    stride: IntOrPair = 1,
    padding: IntOrPair = 0,
    dilation: IntOrPair = 1,
) -> tuple[int, int]:
    """Output ``(Ho, Wo)`` of a (deformable) 2-D convolution: ``(H + 2p - d (k - 1) - 1) // s + 1`` per axis."""
    s = _pair(stride, "stride", 1)
    p = _pair(padding, "padding", 0)
    d = _pair(dilation, "dilation", 1)
    return tuple((size[a] + 2 * p[a] - d[a] * (kernel[a] - 1) - 1) // s[a] + 1 for a in range(2))  # type: ignore


# --------------------------------------------------------------------------------------------------------------------
# sampling geometry


def _corner_geometry(offset, mask, *, H, W, kh, kw, stride, padding, dilation, G):
    """Corner row indices and weights of every sample, flattened to rows ``r = (((b*Ho + ho)*Wo + wo)*K + k)*G + g``.

    offset (B, Ho, Wo, 2 G K), mask (B, Ho, Wo, G K) -> per corner c (order (y0, x0), (y0, x0+1), (y0+1, x0),
    (y0+1, x0+1)): ``idx[c]`` int32 (R,) rows of the image flattened to (B*H*W*G, Cg), ``valid[c]`` bool (R,),
    ``bw[c]`` (R,) bilinear weight times validity (no mask); plus ``ly, lx`` (R,) fractional parts and the mask
    ``m`` (R,). Everything is 1-D/2-D on purpose: XLA:CPU emits slow reductions and copies for the 6-D views.
    """
    B, Ho, Wo, _ = offset.shape
    K = kh * kw
    dt = jnp.promote_types(offset.dtype, jnp.float32)  # sampling geometry in >= float32 even for bf16 features
    offset = offset.astype(dt)
    mask = mask.astype(dt)
    off = offset.reshape(B, Ho, Wo, G, K, 2)
    dy = jnp.swapaxes(off[..., 0], 3, 4).reshape(-1)  # (B, Ho, Wo, K, G) flattened
    dx = jnp.swapaxes(off[..., 1], 3, 4).reshape(-1)
    m = jnp.swapaxes(mask.reshape(B, Ho, Wo, G, K), 3, 4).reshape(-1)
    ki = np.repeat(np.arange(kh), kw)
    kj = np.tile(np.arange(kw), kh)
    base_y = np.arange(Ho)[:, None] * stride[0] - padding[0] + ki[None, :] * dilation[0]  # (Ho, K)
    base_x = np.arange(Wo)[:, None] * stride[1] - padding[1] + kj[None, :] * dilation[1]  # (Wo, K)
    shape = (B, Ho, Wo, K, G)
    by = np.broadcast_to(base_y[None, :, None, :, None], shape).reshape(-1).astype(np.float32)
    bx = np.broadcast_to(base_x[None, None, :, :, None], shape).reshape(-1).astype(np.float32)
    brow = np.broadcast_to(np.arange(B)[:, None, None, None, None], shape).reshape(-1).astype(np.int32)
    grow = np.broadcast_to(np.arange(G)[None, None, None, None, :], shape).reshape(-1).astype(np.int32)
    py = jnp.asarray(by, dt) + dy
    px = jnp.asarray(bx, dt) + dx
    y0f = jnp.floor(py)
    x0f = jnp.floor(px)
    ly = py - y0f
    lx = px - x0f
    # clip before the int cast so huge offsets cannot overflow int32
    y0 = jnp.clip(y0f, -2, H).astype(jnp.int32)
    x0 = jnp.clip(x0f, -2, W).astype(jnp.int32)
    idx, bw, valid = [], [], []
    for cy, cx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        yy = y0 + cy
        xx = x0 + cx
        ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
        row = ((brow * H + jnp.clip(yy, 0, H - 1)) * W + jnp.clip(xx, 0, W - 1)) * G + grow
        wy = ly if cy else 1 - ly
        wx = lx if cx else 1 - lx
        idx.append(row)
        valid.append(ok)
        bw.append(jnp.where(ok, wy * wx, jnp.zeros_like(ly)))
    return idx, bw, valid, ly, lx, m


def _im2col(xf, idx, w):
    """sum_c w[c][:, None] * xf[idx[c]] -> (R, Cg)."""
    w = [a.astype(xf.dtype) for a in w]
    cols = w[0][:, None] * xf[idx[0]]
    for c in range(1, 4):
        cols = cols + w[c][:, None] * xf[idx[c]]
    return cols


def _contract(cols, weight, groups, precision):
    """cols (N, K * Cin) in (k, cin) order, weight (kh, kw, Cin/groups, Cout) -> (N, Cout)."""
    N = cols.shape[0]
    kh, kw, cin_g, Cout = weight.shape
    K = kh * kw
    if groups == 1:
        return jnp.dot(cols, weight.reshape(K * cin_g, Cout), precision=precision)
    wg = weight.reshape(K, cin_g, groups, Cout // groups)
    out = jnp.einsum("nkgc,kcgo->ngo", cols.reshape(N, K, groups, cin_g), wg, precision=precision)
    return out.reshape(N, Cout)


# --------------------------------------------------------------------------------------------------------------------
# core (static config in a hashable tuple)
#
# cfg = (H, W, kh, kw, stride, padding, dilation, G, groups, precision, block)


def _forward_core(cfg, x, offset, weight, mask):
    """Unblocked forward (reference for ``impl="autodiff"``): returns (B, Ho, Wo, Cout)."""
    H, W, kh, kw, stride, padding, dilation, G, groups, precision, _ = cfg
    B, _, _, Cin = x.shape
    _, Ho, Wo, _ = offset.shape
    K = kh * kw
    idx, bw, _, _, _, m = _corner_geometry(
        offset, mask, H=H, W=W, kh=kh, kw=kw, stride=stride, padding=padding, dilation=dilation, G=G
    )
    xf = x.reshape(B * H * W * G, Cin // G)
    cols = _im2col(xf, idx, [b * m for b in bw]).reshape(B * Ho * Wo, K * Cin)
    return _contract(cols, weight, groups, precision).reshape(B, Ho, Wo, -1)


def _blocked_geometry(cfg, offset, mask):
    """Per-row geometry, padded and split into blocks of ``block`` output pixels.

    Returns (idx (nb, 4, rows), w (nb, 4, rows), extras for the backward, n_blocks, N) where rows = block * K * G.
    Padding rows get index 0 and weight 0, so they contribute nothing and receive nothing.
    """
    H, W, kh, kw, stride, padding, dilation, G, groups, precision, block = cfg
    B, Ho, Wo, _ = offset.shape
    K = kh * kw
    N = B * Ho * Wo
    nblk = -(-N // block)
    pad = (nblk * block - N) * K * G
    idx, bw, valid, ly, lx, m = _corner_geometry(
        offset, mask, H=H, W=W, kh=kh, kw=kw, stride=stride, padding=padding, dilation=dilation, G=G
    )

    def blocks(a):  # (4, R) -> (nblk, 4, rows)
        a = jnp.pad(a, ((0, 0), (0, pad)))
        return jnp.swapaxes(a.reshape(a.shape[0], nblk, block * K * G), 0, 1)

    idx4 = blocks(jnp.stack(idx))
    w4 = blocks(jnp.stack([b * m for b in bw]))
    return idx4, w4, (bw, valid, ly, lx, m), nblk, N


def _block_cols(xf, idx, w):
    """Gather the 4 corners of one block: returns (corner rows list, im2col rows (rows, Cg))."""
    v = [xf[idx[c]] for c in range(4)]
    w = w.astype(xf.dtype)
    cols = w[0][:, None] * v[0] + w[1][:, None] * v[1] + w[2][:, None] * v[2] + w[3][:, None] * v[3]
    return v, cols


def _blocked_forward(cfg, x, offset, weight, mask):
    H, W, kh, kw, stride, padding, dilation, G, groups, precision, block = cfg
    B, _, _, Cin = x.shape
    _, Ho, Wo, _ = offset.shape
    K = kh * kw
    Cout = weight.shape[-1]
    idx4, w4, _, nblk, N = _blocked_geometry(cfg, offset, mask)
    xf = x.reshape(B * H * W * G, Cin // G)

    def body(_, blk):
        i, w = blk
        _, cols = _block_cols(xf, i, w)
        return None, _contract(cols.reshape(block, K * Cin), weight, groups, precision)

    _, out = lax.scan(body, None, (idx4, w4))
    return out.reshape(nblk * block, Cout)[:N].reshape(B, Ho, Wo, Cout)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _deform_vjp(cfg, x, offset, weight, mask):
    return _blocked_forward(cfg, x, offset, weight, mask)


def _deform_vjp_fwd(cfg, x, offset, weight, mask):
    return _blocked_forward(cfg, x, offset, weight, mask), (x, offset, weight, mask)


def _rowdot(a, b):
    """(R, C), (R, C) -> (R,) row-wise dot products."""
    return jnp.sum(a * b, axis=-1)


def _deform_vjp_bwd(cfg, res, g):
    H, W, kh, kw, stride, padding, dilation, G, groups, precision, block = cfg
    x, offset, weight, mask = res
    B, _, _, Cin = x.shape
    _, Ho, Wo, _ = offset.shape
    K = kh * kw
    Cg = Cin // G
    Cout = weight.shape[-1]
    idx4, w4, (bw, valid, ly, lx, m), nblk, N = _blocked_geometry(cfg, offset, mask)
    xf = x.reshape(B * H * W * G, Cg)
    gb = jnp.pad(g.reshape(N, Cout), ((0, nblk * block - N), (0, 0))).reshape(nblk, block, Cout)
    cin_g = Cin // groups
    wmat = weight.reshape(K * Cin, Cout) if groups == 1 else weight.reshape(K, cin_g, groups, Cout // groups)

    def body(carry, blk):
        d_xf, d_w = carry
        i, w, gblk = blk
        v, cols = _block_cols(xf, i, w)
        if groups == 1:
            d_w = d_w + jnp.dot(cols.reshape(block, K * Cin).T, gblk, precision=precision)
            d_cols = jnp.dot(gblk, wmat.T, precision=precision)
        else:
            gg = gblk.reshape(block, groups, Cout // groups)
            cg = cols.reshape(block, K, groups, cin_g)
            d_w = d_w + jnp.einsum("nkgc,ngo->kcgo", cg, gg, precision=precision)
            d_cols = jnp.einsum("ngo,kcgo->nkgc", gg, wmat, precision=precision)
        d_cols = d_cols.reshape(block * K * G, Cg)
        s = jnp.stack([_rowdot(v[c], d_cols) for c in range(4)]).astype(w.dtype)
        for c in range(4):
            d_xf = d_xf.at[i[c]].add(w[c][:, None].astype(d_cols.dtype) * d_cols)
        return (d_xf, d_w), s

    init = (jnp.zeros_like(xf), jnp.zeros(wmat.shape, jnp.promote_types(wmat.dtype, jnp.float32)))
    (d_xf, d_w), s = lax.scan(body, init, (idx4, w4, gb))
    s = jnp.swapaxes(s, 0, 1).reshape(4, -1)[:, : N * K * G]
    s = [jnp.where(valid[c], s[c], 0.0) for c in range(4)]
    d_mask_t = bw[0] * s[0] + bw[1] * s[1] + bw[2] * s[2] + bw[3] * s[3]
    d_ly = m * ((1 - lx) * (s[2] - s[0]) + lx * (s[3] - s[1]))
    d_lx = m * ((1 - ly) * (s[1] - s[0]) + ly * (s[3] - s[2]))
    shape = (B, Ho, Wo, K, G)
    d_off = jnp.stack(
        [jnp.swapaxes(d_ly.reshape(shape), 3, 4), jnp.swapaxes(d_lx.reshape(shape), 3, 4)], axis=-1
    ).reshape(offset.shape)
    d_mask = jnp.swapaxes(d_mask_t.reshape(shape), 3, 4).reshape(mask.shape)
    return (
        d_xf.reshape(x.shape),
        d_off.astype(offset.dtype),
        d_w.reshape(weight.shape).astype(weight.dtype),
        d_mask.astype(mask.dtype),
    )


_deform_vjp.defvjp(_deform_vjp_fwd, _deform_vjp_bwd)


def _deform_autodiff(cfg, x, offset, weight, mask):
    return _forward_core(cfg, x, offset, weight, mask)


# jitted once per static config, so that eager (un-jitted) calls compile one program instead of dozens of ops
_deform_vjp_jit = jax.jit(_deform_vjp, static_argnums=(0,))
_deform_autodiff_jit = jax.jit(_deform_autodiff, static_argnums=(0,))


# --------------------------------------------------------------------------------------------------------------------
# public entry point


def deform_conv2d(
    x: jax.Array,
    offset: jax.Array,
    weight: jax.Array,
    bias: jax.Array | None = None,
    mask: jax.Array | None = None,
    *,
    stride: IntOrPair = 1,
    padding: IntOrPair = 0,
    dilation: IntOrPair = 1,
    offset_groups: int = 1,
    precision: lax.Precision | str | None = None,
    impl: str = "vjp",
    block_pixels: int | None = None,
) -> jax.Array:
    """Deformable convolution with torchvision ``deform_conv2d`` semantics, channel-last.

    Args:
      x: ``(B, H, W, Cin)`` floating input.
      offset: ``(B, Ho, Wo, 2 * offset_groups * kh * kw)``; channel ``g*2K + 2k`` is dy (along H), ``g*2K + 2k + 1``
        is dx (along W) for kernel tap ``k = i * kw + j`` (torchvision layout, transposed to channel-last).
      weight: ``(kh, kw, Cin // groups, Cout)`` (HWIO). ``groups = Cin // weight.shape[2]`` (grouped convolution
        as torch's ``groups``; ``Cout`` must be divisible by it).
      bias: optional ``(Cout,)``.
      mask: optional ``(B, Ho, Wo, offset_groups * kh * kw)`` DCNv2 modulation (channel ``g*K + k``), multiplying
        each bilinear sample.
      stride, padding, dilation: int or ``(h, w)`` pair.
      offset_groups: number of offset groups; ``Cin`` must be divisible by it.
      precision: matmul precision of the two contractions (``None`` = JAX default, which follows
        ``jax.default_matmul_precision``).
      impl: ``"vjp"`` (hand-written backward, default) or ``"autodiff"`` (JAX differentiates the gather forward).
      block_pixels: output pixels per block of the blocked ``"vjp"`` path (a ``lax.scan`` over blocks); ``None``
        = 1024 on CPU, one block (no scan) on GPU/TPU, where a sequential scan of small blocks would idle the
        device. Results do not depend on it (up to float summation order of the weight gradient).

    Returns:
      ``(B, Ho, Wo, Cout)`` with ``Ho = (H + 2 ph - dh (kh - 1) - 1) // sh + 1`` (same for W), dtype of ``x``.

    Differentiable w.r.t. ``x``, ``offset``, ``weight``, ``bias`` and ``mask``; jit/vmap safe.

    torch counterpart: ``torchvision.ops.deform_conv2d(x_nchw, offset_nchw, weight_oihw, bias, stride, padding,
    dilation, mask_nchw)``.
    """
    x = jnp.asarray(x)
    offset = jnp.asarray(offset)
    weight = jnp.asarray(weight)
    for name, a in (("x", x), ("offset", offset), ("weight", weight)):
        if a.ndim != 4:
            raise ValueError(f"deform_conv2d: {name} must have rank 4, got shape {a.shape}")
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"deform_conv2d: {name} must be floating point, got dtype {a.dtype}")
    if impl not in ("vjp", "autodiff"):
        raise ValueError(f"deform_conv2d: impl must be 'vjp' or 'autodiff', got {impl!r}")
    if block_pixels is None:
        block_pixels = _DEFAULT_BLOCK_CPU if jax.default_backend() == "cpu" else 1 << 30
    if not isinstance(block_pixels, (int, np.integer)) or block_pixels < 1:
        raise ValueError(f"deform_conv2d: block_pixels must be a positive int, got {block_pixels!r}")
    B, H, W, Cin = x.shape
    kh, kw, cin_g, Cout = weight.shape
    if cin_g <= 0 or Cin % cin_g != 0:
        raise ValueError(
            f"deform_conv2d: weight.shape[2] (Cin // groups) must divide Cin={Cin}, got weight shape {weight.shape}"
        )
    groups = Cin // cin_g
    if Cout % groups != 0:
        raise ValueError(f"deform_conv2d: Cout={Cout} must be divisible by groups={groups} (weight {weight.shape})")
    G = int(offset_groups)
    if G < 1 or Cin % G != 0:
        raise ValueError(f"deform_conv2d: offset_groups must be >= 1 and divide Cin={Cin}, got {offset_groups}")
    s = _pair(stride, "stride", 1)
    p = _pair(padding, "padding", 0)
    d = _pair(dilation, "dilation", 1)
    Ho, Wo = deform_conv2d_output_size((H, W), (kh, kw), s, p, d)
    if Ho < 1 or Wo < 1:
        raise ValueError(f"deform_conv2d: empty output {(Ho, Wo)} for input {(H, W)}, kernel {(kh, kw)}")
    K = kh * kw
    exp_off = (B, Ho, Wo, 2 * G * K)
    if offset.shape != exp_off:
        raise ValueError(
            f"deform_conv2d: offset must have shape (B, Ho, Wo, 2*offset_groups*kh*kw) = {exp_off}, got {offset.shape}"
        )
    if mask is None:
        mask_arr = jnp.ones((B, Ho, Wo, G * K), offset.dtype)
    else:
        mask_arr = jnp.asarray(mask)
        exp_mask = (B, Ho, Wo, G * K)
        if mask_arr.shape != exp_mask:
            raise ValueError(
                f"deform_conv2d: mask must have shape (B, Ho, Wo, offset_groups*kh*kw) = {exp_mask}, "
                f"got {mask_arr.shape}"
            )
    if bias is not None:
        bias = jnp.asarray(bias)
        if bias.shape != (Cout,):
            raise ValueError(f"deform_conv2d: bias must have shape ({Cout},), got {bias.shape}")
    dt = jnp.result_type(x.dtype, weight.dtype)
    x = x.astype(dt)
    weight = weight.astype(dt)
    gdt = jnp.promote_types(dt, jnp.float32)  # offsets / mask stay >= float32 (coordinates up to H, W)
    offset = offset.astype(gdt)
    mask_arr = mask_arr.astype(gdt)
    cfg = (H, W, kh, kw, s, p, d, G, groups, precision, max(1, min(int(block_pixels), B * Ho * Wo)))
    fn = _deform_vjp_jit if impl == "vjp" else _deform_autodiff_jit
    out = fn(cfg, x, offset, weight, mask_arr)
    chex.assert_shape(out, (B, Ho, Wo, Cout))
    if bias is not None:
        out = out + bias.astype(dt)
    return out
