"""LSS lifting (frustum geometry, lift, splat, BEV pooling) and the stereo-depth voxel proposal, channel-last.

torch counterparts (official VoxDet, CGFormer's lifting): ``LSSViewTransformer.create_frustum`` /
``get_geometry`` / ``voxel_pooling`` (+ mmdet3d ``bev_pool``) and ``VoxelProposalLayer.depth2lidar`` /
``Voxelization`` (``mmdet3d_plugin/models/img2bev/``). Spec ``official_voxdet.md`` §2.4, §2.5, §3.2; fixture
README ``torch_official_camera/README.md``, behaviours 10-12 and the sections of ``lss_view_transformer.npz`` /
``voxel_proposal.npz``.

Camera parameters (the detector's ``img_inputs[1:7]``), all float32:

* ``rots (B, N, 3, 3)`` and ``trans (B, N, 3)``: camera -> LiDAR rotation / translation (blocks of inv(Tr));
* ``intrins (B, N, 4, 4)``: the KITTI projection P2 padded to 4x4 (its ``[:3, 3]`` column is the shift that is
  subtracted, as the official ``intrins.shape[3] == 4`` branch does);
* ``post_rots (B, N, 3, 3)``, ``post_trans (B, N, 3)``: the image resize / crop (``diag(r, r, 1)``,
  ``(-crop_w, -crop_h, 0)``);
* ``bda (B, 4, 4)``: the BEV augmentation, applied homogeneously (identity in the released config).

Layouts: the frustum ``(D, fH, fW, 3)`` as ``(u, v, d)``; geometry ``(B, N, D, fH, fW, 3)`` as ego ``(x, y, z)``
metres; the lifted volume ``(B, N, D, fH, fW, C)``; the pooled volume ``(B, X, Y, Z, C)`` (torch:
``(B, C, X, Y, Z)`` after its permute of ``bev_pool``'s ``(B, C, Z, X, Y)``). Everything is jit/vmap/grad-safe:
points outside the grid are masked (their segment id points past the output and the scatter drops them), never
removed, so shapes are static.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "bev_pool",
    "check_camera_params",
    "create_frustum",
    "create_image_grid",
    "frustum_geometry",
    "lift",
    "lift_splat",
    "proposal_occupancy",
    "splat_indices",
    "unproject_depth",
    "voxel_proposal",
]

# VoxelProposalLayer / Voxelization constants of the released code
PROPOSAL_MARGIN = 1e-4  # filter_pc keeps lo + 1e-4 < p < hi - 1e-4
PROPOSAL_MIN_POINTS = 10  # fewer surviving points -> 10 random points in [0, 1)^3


# ---------------------------------------------------------------------------------------------------------------
# static grids (host NumPy; they are constants of the module)
# ---------------------------------------------------------------------------------------------------------------


def _torch_linspace(start: float, end: float, steps: int) -> np.ndarray:
    """``torch.linspace(start, end, steps, dtype=torch.float)`` bit for bit: a float32 step; the first half counts
    up from ``start``, the second half down from ``end``, each value rounded once (the CPU kernel's fused
    multiply-add; plain float32 arithmetic is off by an ulp at some points, e.g. ``linspace(0, 319, 40)[26]``)."""
    if steps == 1:
        return np.array([start], np.float32)
    step = np.float64(np.float32((end - start) / (steps - 1)))
    i = np.arange(steps, dtype=np.float64)
    up = np.float64(start) + step * i
    down = np.float64(end) - step * (steps - 1 - i)
    return np.where(i < steps // 2, up, down).astype(np.float32)


def create_frustum(input_size: Sequence[int], downsample: int, dbound: Sequence[float]) -> np.ndarray:
    """The LSS frustum ``(D, fH, fW, 3)`` float32 of ``(u, v, d)`` image-plane points.

    ``u = linspace(0, W_img - 1, fW)``, ``v = linspace(0, H_img - 1, fH)`` (pixel coordinates of the network
    input ``input_size = (H_img, W_img)``), ``fH, fW = H_img // downsample, W_img // downsample`` and
    ``d = arange(*dbound)`` (released: 2.0, 2.5, ..., 57.5 -> D = 112). Values equal torch's bit for bit.

    torch counterpart: ``LSSViewTransformer.create_frustum`` (an ``nn.Parameter(requires_grad=False)``).
    """
    if len(input_size) != 2 or any(int(s) <= 0 for s in input_size):
        raise ValueError(f"input_size must be (H_img, W_img) positive ints, got {input_size}")
    if int(downsample) <= 0:
        raise ValueError(f"downsample must be a positive int, got {downsample}")
    if len(dbound) != 3 or not dbound[2] > 0 or not dbound[1] > dbound[0]:
        raise ValueError(f"dbound must be (start, stop, step) with stop > start and step > 0, got {dbound}")
    H, W = int(input_size[0]), int(input_size[1])
    fH, fW = H // int(downsample), W // int(downsample)
    if fH == 0 or fW == 0:
        raise ValueError(f"input_size {input_size} is smaller than downsample {downsample}")
    ds = np.arange(*dbound, dtype=np.float64).astype(np.float32)  # torch.arange accumulates in double on CPU
    D = ds.shape[0]
    xs = _torch_linspace(0.0, W - 1.0, fW)
    ys = _torch_linspace(0.0, H - 1.0, fH)
    return (
        np.stack(np.broadcast_arrays(xs[None, None, :], ys[None, :, None], ds[:, None, None]), axis=-1)
        .astype(np.float32)
        .reshape(D, fH, fW, 3)
    )


def create_image_grid(input_size: Sequence[int]) -> np.ndarray:
    """The pixel grid ``(H_img, W_img, 2)`` float32 of ``(u, v)`` (every pixel of the network input).

    torch counterpart: ``VoxelProposalLayer.create_grid`` (the buffer ``image_grid (1, 2, H, W)``).
    """
    if len(input_size) != 2 or any(int(s) <= 0 for s in input_size):
        raise ValueError(f"input_size must be (H_img, W_img) positive ints, got {input_size}")
    H, W = int(input_size[0]), int(input_size[1])
    xs, ys = _torch_linspace(0.0, W - 1.0, W), _torch_linspace(0.0, H - 1.0, H)
    return np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# camera parameters and the image -> ego geometry
# ---------------------------------------------------------------------------------------------------------------


def check_camera_params(rots, trans, intrins, post_rots, post_trans, bda) -> tuple[int, int]:
    """Validate the camera parameters; return ``(B, N)``. ``ValueError`` naming the argument otherwise."""
    trans = jnp.asarray(trans)
    if trans.ndim != 3 or trans.shape[-1] != 3:
        raise ValueError(f"trans must be (B, N, 3), got shape {trans.shape}")
    B, N = trans.shape[:2]
    want = {
        "rots": (rots, (B, N, 3, 3)),
        "intrins": (intrins, (B, N, 4, 4)),
        "post_rots": (post_rots, (B, N, 3, 3)),
        "post_trans": (post_trans, (B, N, 3)),
        "bda": (bda, (B, 4, 4)),
    }
    for name, (a, shape) in want.items():
        if tuple(jnp.shape(a)) != shape:
            raise ValueError(f"{name} must be {shape} (B={B}, N={N} from trans), got shape {tuple(jnp.shape(a))}")
    for name, a in (("trans", trans),) + tuple((n, v[0]) for n, v in want.items()):
        if not jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got dtype {jnp.asarray(a).dtype}")
    return B, N


def _rounded(x: jax.Array) -> jax.Array:
    """``x``, rounded to its dtype here: stops the compiler from contracting the multiply that made ``x`` with a
    following add into a fused multiply-add (XLA:CPU does; GPU code generators do too). An identity on every value (NaN stays
    NaN) that XLA does not simplify away."""
    return jnp.where(jnp.isnan(x), jnp.nan, x).astype(x.dtype)


def _dot3(a: list[jax.Array], b: list[jax.Array]) -> jax.Array:
    """``sum_j a[j] * b[j]`` as torch's CPU matmul computes it for these tiny matrices: each product rounded, the sum
    left to right, no fused multiply-add (so the geometry equals the official one bit for bit and the truncating
    splat puts every point in the same cell, where a dot kernel with FMA would move a few border points)."""
    total = _rounded(a[0] * b[0])
    for x, y in zip(a[1:], b[1:], strict=True):
        total = total + _rounded(x * y)
    return total


def _matvec(m: jax.Array, p: jax.Array) -> jax.Array:
    """``m (B, N, K, K) @ p (B, N, P, K)`` per point -> ``(B, N, P, K)``, see :func:`_dot3`."""
    K = m.shape[-1]
    cols = [p[..., j] for j in range(K)]
    return jnp.stack([_dot3([m[:, :, i, j][:, :, None] for j in range(K)], cols) for i in range(K)], axis=-1)


def _matmul3(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a (..., 3, 3) @ b (..., 3, 3)``, see :func:`_dot3`."""
    return jnp.stack(
        [
            jnp.stack([_dot3([a[..., i, j] for j in range(3)], [b[..., j, k] for j in range(3)]) for k in range(3)], -1)
            for i in range(3)
        ],
        axis=-2,
    )


def _image_to_ego(uvd: jax.Array, rots, trans, intrins, post_rots, post_trans, bda) -> jax.Array:
    """``uvd (B, N, P, 3)`` image points (pixel u, v; depth d metres) -> ``(B, N, P, 3)`` ego / LiDAR ``(x, y, z)``.

    The official order of operations: ``p = inv(post_rot) @ (uvd - post_tran)``; ``p = (u*d, v*d, d) - P[:3, 3]``;
    ``p = (rot @ inv(K3)) @ p + tran``; ``p = (bda @ [p, 1])[:3]``, in float32 with torch's rounding (:func:`_dot3`).
    """
    dt = uvd.dtype
    with jax.default_matmul_precision("float32"):  # no bfloat16 passes in the LU solves on an accelerator
        inv_post_rots = jnp.linalg.inv(post_rots.astype(dt))
        inv_k = jnp.linalg.inv(intrins[..., :3, :3].astype(dt))
    p = uvd - post_trans[:, :, None, :].astype(dt)
    p = _matvec(inv_post_rots, p)
    p = jnp.concatenate([_rounded(p[..., :2] * p[..., 2:3]), p[..., 2:3]], axis=-1)
    p = p - intrins[:, :, None, :3, 3].astype(dt)
    combine = _matmul3(rots.astype(dt), inv_k)
    p = _matvec(combine, p) + trans[:, :, None, :].astype(dt)
    p = jnp.concatenate([p, jnp.ones_like(p[..., :1])], axis=-1)
    B, N = p.shape[:2]
    p = _matvec(jnp.broadcast_to(bda.astype(dt)[:, None], (B, N, 4, 4)), p)
    return p[..., :3]


def frustum_geometry(frustum: jax.Array, rots, trans, intrins, post_rots, post_trans, bda) -> jax.Array:
    """Ego coordinates of every frustum point: ``(B, N, D, fH, fW, 3)`` float32 ``(x, y, z)`` metres.

    Args:
      frustum: ``(D, fH, fW, 3)`` from :func:`create_frustum`.
      rots, trans, intrins, post_rots, post_trans, bda: the camera parameters (module docstring).

    torch counterpart: ``LSSViewTransformer.get_geometry`` (fixture ``lss_view_transformer.npz`` ``mid/geom``).
    """
    B, N = check_camera_params(rots, trans, intrins, post_rots, post_trans, bda)
    frustum = jnp.asarray(frustum)
    if frustum.ndim != 4 or frustum.shape[-1] != 3:
        raise ValueError(f"frustum must be (D, fH, fW, 3), got shape {frustum.shape}")
    D, fH, fW, _ = frustum.shape
    uvd = jnp.broadcast_to(frustum.reshape(1, 1, D * fH * fW, 3), (B, N, D * fH * fW, 3))
    geom = _image_to_ego(uvd, rots, trans, intrins, post_rots, post_trans, bda)
    chex.assert_shape(geom, (B, N, D * fH * fW, 3))
    return geom.reshape(B, N, D, fH, fW, 3)


# ---------------------------------------------------------------------------------------------------------------
# lift, splat, pool
# ---------------------------------------------------------------------------------------------------------------


def lift(depth: jax.Array, context: jax.Array) -> jax.Array:
    """The LSS outer product ``volume[b, n, d, h, w, c] = depth[b, n, h, w, d] * context[b, n, h, w, c]``.

    Args:
      depth: ``(B, N, H, W, D)`` depth distribution (softmax over D), channel-last (torch ``(B * N, D, H, W)``).
      context: ``(B, N, H, W, C)`` image features, channel-last (torch ``(B, N, C, H, W)``).

    Returns ``(B, N, D, H, W, C)``: the points in the frustum's order (:func:`frustum_geometry`).
    torch counterpart: ``depth_prob.unsqueeze(2) * feat.unsqueeze(3)`` then the permute to ``(B, N, D, H, W, C)``.
    """
    _check_lift_inputs(depth, context)
    return jnp.moveaxis(depth, -1, 2)[..., None] * context[:, :, None]


def _check_lift_inputs(depth, context):
    if depth.ndim != 5:
        raise ValueError(f"depth must be (B, N, H, W, D), got shape {depth.shape}")
    if context.ndim != 5:
        raise ValueError(f"context must be (B, N, H, W, C), got shape {context.shape}")
    if context.shape[:4] != depth.shape[:4]:
        raise ValueError(
            f"context must be (B, N, H, W, C) with (B, N, H, W) = {depth.shape[:4]} of depth, got {context.shape}"
        )
    for name, a in (("depth", depth), ("context", context)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got dtype {a.dtype}")


def _div_trunc(x: jax.Array, s: jax.Array) -> jax.Array:
    """``trunc(x / s)`` (float, toward zero) with ``x / s`` correctly rounded, as torch and NumPy divide; ``s > 0``.

    XLA:CPU's float32 division is not correctly rounded (within an ulp: ``4300.7998 / 51.2`` gives 84.0, not
    83.99999), which moves points that sit within an ulp below a cell border into the next cell (7 of 2 million
    random points at the proposal's grid). Only a quotient within a few ulps of an integer ``k`` can truncate
    differently, and for those the correctly rounded quotient is ``>= k`` iff ``|x| >= (k - h) * s`` with ``h`` half
    the spacing of floats just below ``k``. That sign is computed exactly: ``s = s_hi + s_lo`` with 12-bit halves
    (a bit mask), so ``k * s_hi`` and ``k * s_lo`` are exact for ``k <= 4096``, ``|x| - k * s_hi`` is exact
    (Sterbenz), ``- k * s_lo`` stays exact (the result is a small multiple of ulp(s)), and the last ``+ h * s`` is
    rounded but keeps its sign. NaN stays NaN, infinities stay infinite.
    """
    q = x / s
    a, qa = jnp.abs(x), jnp.abs(q)
    k = jnp.round(qa)
    near = (jnp.abs(qa - k) <= k * 2.0**-20) & (k >= 1.0) & (k <= 4096.0)
    bits = lax.bitcast_convert_type(jnp.broadcast_to(s, q.shape).astype(jnp.float32), jnp.uint32)
    s_hi = lax.bitcast_convert_type(bits & jnp.uint32(0xFFFFF000), jnp.float32).astype(q.dtype)
    s_lo = s - s_hi
    h = (k - jnp.nextafter(k, jnp.zeros_like(k))) * 0.5
    above = ((a - k * s_hi) - k * s_lo) + h * s >= 0
    n = jnp.where(near, jnp.where(above, k, k - 1.0), jnp.trunc(qa))
    return jnp.copysign(n, x)


def splat_indices(geom: jax.Array, dx, bx, nx) -> tuple[jax.Array, jax.Array]:
    """Voxel indices of ego points with the released TRUNCATION toward zero, and which are inside the grid.

    ``t = (geom - (bx - dx / 2)) / dx`` (float32, that order, correctly rounded: :func:`_div_trunc`),
    ``idx = int(t)`` truncating toward 0 (torch ``.long()``: ``-1 < t < 0`` gives 0, so a point up to one voxel
    below the grid's lower face lands in cell 0), kept iff ``0 <= idx < nx`` on all three axes (NaN never is).

    Args:
      geom: ``(..., 3)`` ego ``(x, y, z)``.
      dx, bx, nx: ``(3,)`` voxel size, first voxel centre, voxel counts (the module's frozen ``dx/bx/nx``; ``nx``
        may be a float array as in torch).

    Returns:
      ``idx (..., 3)`` int32 (0 where not kept) and ``kept (...)`` bool.
    """
    if geom.shape[-1:] != (3,):
        raise ValueError(f"geom must be (..., 3), got shape {geom.shape}")
    dx = jnp.asarray(dx, geom.dtype)
    bx = jnp.asarray(bx, geom.dtype)
    nx = jnp.asarray(nx, geom.dtype)
    t = _div_trunc(geom - (bx - dx / 2.0), dx)
    kept = jnp.all((t >= 0.0) & (t < nx), axis=-1)  # t = -0.0 (from -1 < x / dx < 0) is kept, in cell 0
    idx = jnp.where(kept[..., None], t, 0.0).astype(jnp.int32)
    return idx, kept


def _segment_ids(idx: jax.Array, kept: jax.Array, grid: Sequence[int]) -> jax.Array:
    """Flat cell ids ``((b * X + x) * Y + y) * Z + z`` of ``idx (B, ..., 3)``; ``B * X * Y * Z`` (dropped) where not
    kept."""
    X, Y, Z = grid
    B = idx.shape[0]
    b = lax.broadcasted_iota(jnp.int32, idx.shape[:-1], 0)
    flat = ((b * X + idx[..., 0]) * Y + idx[..., 1]) * Z + idx[..., 2]
    return jnp.where(kept, flat, B * X * Y * Z)


def bev_pool(volume: jax.Array, idx: jax.Array, kept: jax.Array, grid: Sequence[int]) -> jax.Array:
    """Sum-pool lifted points into their voxels: ``(B, X, Y, Z, C)``.

    Args:
      volume: ``(B, ..., C)`` point features (``(B, N, D, H, W, C)`` from :func:`lift`).
      idx: ``(B, ..., 3)`` int voxel indices and ``kept (B, ...)`` bool from :func:`splat_indices`.
      grid: static ``(X, Y, Z)`` voxel counts.

    A segment sum (``jax.ops.segment_sum``) over flat cell ids; points that are not kept get an id past the end,
    which the scatter drops (and whose gradient is 0): masked, not removed, so the shape is static. Same numbers
    as mmdet3d ``bev_pool`` (a cumsum trick on CUDA, index_add here) up to float summation order.
    torch counterpart: ``LSSViewTransformer.voxel_pooling`` after the index computation.
    """
    X, Y, Z = (int(g) for g in grid)
    B, C = volume.shape[0], volume.shape[-1]
    if idx.shape != volume.shape[:-1] + (3,) or kept.shape != volume.shape[:-1]:
        raise ValueError(f"idx (..., 3) and kept must match volume {volume.shape[:-1]}, got {idx.shape}, {kept.shape}")
    ids = _segment_ids(idx, kept, (X, Y, Z)).reshape(-1)
    out = jax.ops.segment_sum(
        volume.reshape(-1, C), ids, num_segments=B * X * Y * Z, mode=lax.GatherScatterMode.FILL_OR_DROP
    )
    return out.reshape(B, X, Y, Z, C)


def lift_splat(depth: jax.Array, context: jax.Array, geom: jax.Array, dx, bx, nx, grid: Sequence[int]) -> jax.Array:
    """LSS lift + splat, ``bev_pool(lift(depth, context), *splat_indices(geom, dx, bx, nx), grid)``, without
    materialising the lifted volume.

    Args:
      depth: ``(B, N, H, W, D)``; context: ``(B, N, H, W, C)``; geom: ``(B, N, D, H, W, 3)``
        (:func:`frustum_geometry`); dx, bx, nx: ``(3,)``; grid: static ``(X, Y, Z)``.

    Returns ``(B, X, Y, Z, C)`` (torch ``(B, C, X, Y, Z)``) in the dtype of ``depth * context``, accumulated in
    float32 (at least).

    A ``lax.scan`` over the D depth bins: step ``d`` scatter-adds ``depth[..., d, None] * context`` (one
    ``(B * N * H * W, C)`` slab) into the accumulator, so the ``(B, N, D, H, W, C)`` outer product (440 MB at the
    released size) never exists, in the forward pass or, through autodiff of the scan (a gather of the cotangent
    per bin), in the backward pass. Same sums as :func:`bev_pool` of :func:`lift` up to float summation order
    (timings and memory: ``experiments/_bench_camera_lss.py``). torch counterpart: ``LSSViewTransformer.forward``
    after ``get_geometry``.
    """
    _check_lift_inputs(depth, context)
    B, N, H, W, D = depth.shape
    if geom.shape != (B, N, D, H, W, 3):
        raise ValueError(f"geom must be (B, N, D, H, W, 3) = {(B, N, D, H, W, 3)} to match depth, got {geom.shape}")
    X, Y, Z = (int(g) for g in grid)
    C = context.shape[-1]
    dtype = jnp.result_type(depth.dtype, context.dtype)
    acc_dtype = jnp.promote_types(dtype, jnp.float32)
    idx, kept = splat_indices(geom, dx, bx, nx)
    ids = jnp.moveaxis(_segment_ids(idx, kept, (X, Y, Z)), 2, 0).reshape(D, B * N * H * W)
    weights = jnp.moveaxis(depth.reshape(B * N * H * W, D), -1, 0).astype(dtype)
    rows = context.reshape(B * N * H * W, C).astype(dtype)

    def body(acc, step):
        w, i = step
        slab = (w[:, None] * rows).astype(acc_dtype)
        return acc.at[i].add(slab, mode=lax.GatherScatterMode.FILL_OR_DROP), None

    out, _ = lax.scan(body, jnp.zeros((B * X * Y * Z, C), acc_dtype), (weights, ids))
    return out.reshape(B, X, Y, Z, C).astype(dtype)


# ---------------------------------------------------------------------------------------------------------------
# voxel proposal from the stereo depth
# ---------------------------------------------------------------------------------------------------------------


def unproject_depth(depth: jax.Array, image_grid: jax.Array, rots, trans, intrins, post_rots, post_trans, bda):
    """Every pixel of a depth map as an ego point: ``(B, H * W, 3)`` float32, pixels row-major.

    Args:
      depth: ``(B, H, W)`` metres (the stereo depth at the network input resolution).
      image_grid: ``(H, W, 2)`` pixel ``(u, v)`` (:func:`create_image_grid`).
      rots, ...: camera parameters with ``N == 1`` (the official ``depth2lidar`` views them as one camera).

    torch counterpart: ``VoxelProposalLayer.depth2lidar`` (the LSS maths of :func:`frustum_geometry`).
    """
    B, N = check_camera_params(rots, trans, intrins, post_rots, post_trans, bda)
    if N != 1:
        raise ValueError(f"the voxel proposal takes one camera (N == 1, as the official depth2lidar), got N={N}")
    image_grid = jnp.asarray(image_grid)
    if image_grid.ndim != 3 or image_grid.shape[-1] != 2:
        raise ValueError(f"image_grid must be (H, W, 2), got shape {image_grid.shape}")
    H, W = image_grid.shape[:2]
    if depth.shape != (B, H, W):
        raise ValueError(f"depth must be (B, H, W) = ({B}, {H}, {W}) (the image_grid's size), got shape {depth.shape}")
    if not jnp.issubdtype(depth.dtype, jnp.floating):
        raise ValueError(f"depth must be floating point, got dtype {depth.dtype}")
    uv = jnp.broadcast_to(image_grid.reshape(1, H * W, 2).astype(depth.dtype), (B, H * W, 2))
    uvd = jnp.concatenate([uv, depth.reshape(B, H * W, 1)], axis=-1)[:, None]
    return _image_to_ego(uvd, rots, trans, intrins, post_rots, post_trans, bda)[:, 0]


def _range_arrays(pc_range: Sequence[float]):
    lo = np.asarray(pc_range[:3], np.float64)
    hi = np.asarray(pc_range[3:], np.float64)
    return lo, hi


def _quantize(points: jax.Array, pc_range, spatial_shape) -> jax.Array:
    """``int(S * (p - lo) / (hi - lo))`` per axis, float32 in that order (official ``sparse_quantize``)."""
    lo, hi = _range_arrays(pc_range)
    S = np.asarray(spatial_shape, np.float32)
    t = _div_trunc(S * (points - lo.astype(np.float32)), (hi - lo).astype(np.float32))
    return jnp.where(jnp.isfinite(t), t, -1.0).astype(jnp.int32)  # non-finite points are never kept


def proposal_occupancy(
    points: jax.Array,
    pc_range: Sequence[float],
    spatial_shape: Sequence[int],
    *,
    key: jax.Array | None = None,
    per_sample_fallback: bool = False,
) -> jax.Array:
    """Occupancy ``(B, X, Y, Z)`` float32 (0/1) of ego points, with the released filter, quantisation and fallback.

    Args:
      points: ``(B, P, 3)`` ego points (:func:`unproject_depth`).
      pc_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``; spatial_shape: static ``(X, Y, Z)``.
      key: PRNG key of the fallback's random points (default ``jax.random.key(0)``).
      per_sample_fallback: the fallback rule (below) per sample instead of over the whole batch.

    Official rules (``Voxelization``): a point is kept iff ``lo + 1e-4 < p < hi - 1e-4`` on every axis (strict,
    thresholds rounded to float32 as torch compares them); its cell is ``int(S * (p - lo) / (hi - lo))`` in float32
    (multiply first), truncated; a cell is 1 iff some kept point lands in it (torch ``unique`` + spconv ``dense``).

    Fallback and batch size -- the documented deviations, both needed to keep shapes static under jit:

    * Official: if fewer than 10 points survive in the WHOLE batch, 10 ``torch.rand`` points in ``[0, 1)^3``
      (metres, the global torch RNG) with batch index 0 replace them. Here: the same rule with ``key`` instead of
      torch's global RNG (the 10 points are drawn every call and used only under the rule, a ``where``); only the
      cell they hit differs from torch's, and at the fixture grid every such point lands in (0, 8, 1) (at the
      released 128x128x16: x 0..2, y 64..66, z 5..7). ``per_sample_fallback=True`` applies the rule to each sample
      on its own (each sample with fewer than 10 points gets its own 10 points), which is what a batched trainer
      would want; it is not the released behaviour.
    * Official: the dense batch size is ``max(batch index) + 1``, so a batch whose last samples have no point (the
      fallback included) returns FEWER than B entries. Here the output always has B entries; the missing ones are
      all zero. That is the official output zero-padded to B, and equivalent downstream: the VoxFormer head makes
      every voxel a query both for an empty slice ``proposal[i:i+1]`` and for an all-zero one (``sum() < 2``).

    torch counterpart: ``Voxelization.forward`` + the ``SparseConvTensor(...).dense()`` of
    ``VoxelProposalLayer.forward``.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, P, 3), got shape {points.shape}")
    if len(pc_range) != 6:
        raise ValueError(f"pc_range must be 6 numbers (min xyz, max xyz), got {pc_range}")
    if len(spatial_shape) != 3:
        raise ValueError(f"spatial_shape must be (X, Y, Z), got {spatial_shape}")
    X, Y, Z = (int(s) for s in spatial_shape)
    B = points.shape[0]
    lo, hi = _range_arrays(pc_range)
    low = (lo + PROPOSAL_MARGIN).astype(np.float32)
    high = (hi - PROPOSAL_MARGIN).astype(np.float32)
    kept = jnp.all((points > low) & (points < high), axis=-1)  # (B, P)
    idx = jnp.clip(_quantize(points, pc_range, (X, Y, Z)), 0, np.array([X - 1, Y - 1, Z - 1], np.int32))

    if key is None:
        key = jax.random.key(0)
    n_rand = PROPOSAL_MIN_POINTS
    rand = jax.random.uniform(key, (B if per_sample_fallback else 1, n_rand, 3), points.dtype)
    ridx = jnp.clip(_quantize(rand, pc_range, (X, Y, Z)), 0, np.array([X - 1, Y - 1, Z - 1], np.int32))
    counts = jnp.sum(kept, axis=-1)  # (B,)
    if per_sample_fallback:
        fallback = counts < n_rand  # (B,)
        kept = kept & ~fallback[:, None]
        rkept = jnp.broadcast_to(fallback[:, None], (B, n_rand))
    else:
        fallback = jnp.sum(counts) < n_rand
        kept = kept & ~fallback
        ridx = jnp.concatenate([ridx, jnp.zeros((B - 1, n_rand, 3), jnp.int32)], axis=0)
        rkept = jnp.zeros((B, n_rand), bool).at[0].set(fallback)
    ids = jnp.concatenate([_segment_ids(idx, kept, (X, Y, Z)), _segment_ids(ridx, rkept, (X, Y, Z))], axis=1)
    occ = jnp.zeros((B * X * Y * Z,), jnp.float32).at[ids.reshape(-1)].set(1.0, mode="drop")
    return occ.reshape(B, X, Y, Z)


def voxel_proposal(
    depth: jax.Array,
    image_grid: jax.Array,
    rots,
    trans,
    intrins,
    post_rots,
    post_trans,
    bda,
    *,
    pc_range: Sequence[float],
    spatial_shape: Sequence[int],
    key: jax.Array | None = None,
    per_sample_fallback: bool = False,
) -> jax.Array:
    """The stereo-depth voxel proposal ``(B, X, Y, Z)`` float32 0/1: :func:`unproject_depth` then
    :func:`proposal_occupancy` (see there for the fallback and batch-size rules and their documented deviations).

    Args:
      depth: ``(B, H, W)`` stereo depth in metres at the network input size; image_grid: ``(H, W, 2)``.
      rots, trans, intrins, post_rots, post_trans, bda: camera parameters, ``N == 1``.

    torch counterpart: ``VoxelProposalLayer.forward`` (``(B, 1, X, Y, Z)`` there). Not differentiable (an
    occupancy); no gradient flows to ``depth``.
    """
    points = unproject_depth(depth, image_grid, rots, trans, intrins, post_rots, post_trans, bda)
    points = lax.stop_gradient(points)
    return proposal_occupancy(points, pc_range, spatial_shape, key=key, per_sample_fallback=per_sample_fallback)
