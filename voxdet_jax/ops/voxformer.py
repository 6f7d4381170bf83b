"""The VoxFormer encoder's geometry: voxel reference points, their projection into the image, the visibility mask.

torch counterparts (official VoxDet, spec ``official_voxdet.md`` section 2.6; fixture
``torch_official_camera/voxformer_head.npz``, README behaviours 1 and 3):

* :func:`voxel_indices` -- ``VoxFormerHeadCrossAttention.get_voxel_indices`` (buffers ``vox_coords``, ``ref_3d``);
* :func:`point_sampling` -- ``VoxFormerEncoder_DFA3D.point_sampling``;
* :func:`gather_query_slots` -- the proposal gather ``unmasked_idx`` of the head's forward, into a static capacity.

Voxel order everywhere is the official flat order ``x * Y * Z + y * Z + z`` (a C-order reshape of a channel-last
``(X, Y, Z, C)`` volume to ``(X * Y * Z, C)``).

The released visibility mask has a view bug (behaviour 1): ``points_d`` is a view of the depth column, which is
overwritten with the normalised depth ``(d - d_min) / (d_max - d_min)`` before the mask is built, so the depth
test is ``(d - 2) / 56 > 1e-5`` (d > 2.00056 m), not ``d > 1e-5``. ``fidelity="official"`` reproduces it;
``fidelity="paper"`` tests the metric depth ``d > 1e-5`` as the code intends (spec section 2.6 names it a parity
bug; section 10 does not list it, so "paper" here means "as intended", the other fidelity's convention).
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from voxdet_jax.choices import FIDELITIES, check_choice
from voxdet_jax.ops.lss import check_camera_params

__all__ = ["EPS", "gather_query_slots", "point_sampling", "voxel_indices"]

EPS = 1e-5
"""``eps`` of ``point_sampling``: the depth clamp of the perspective divide and the margin of the mask tests."""

_HI = jax.lax.Precision.HIGHEST  # "This function must use fp32!!!" (the official decorator): no bf16 passes


def voxel_indices(volume_shape: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """The official buffers ``vox_coords`` and ``ref_3d`` of a ``(X, Y, Z)`` voxel volume.

    Returns ``(vox_coords (X*Y*Z, 4) int32, ref_3d (X*Y*Z, 3) float32)``: ``vox_coords[i] = (x, y, z, i)`` with
    ``i = x*Y*Z + y*Z + z`` (int64 in torch), ``ref_3d[i] = ((x + .5)/X, (y + .5)/Y, (z + .5)/Z)`` -- the voxel
    centre in the unit cube, computed in float32 as torch does. NumPy (static, host-side): they are buffers.
    torch counterpart: ``VoxFormerHeadCrossAttention.get_voxel_indices``.
    """
    shape = tuple(int(s) for s in volume_shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"volume_shape must be three positive sizes (X, Y, Z), got {tuple(volume_shape)}")
    grids = np.meshgrid(*(np.arange(s) for s in shape), indexing="ij")
    flat = [g.reshape(-1) for g in grids]
    vox_coords = np.stack([*flat, np.arange(int(np.prod(shape)))], axis=-1).astype(np.int32)
    ref_3d = np.stack(
        [(f.astype(np.float32) + np.float32(0.5)) / np.float32(s) for f, s in zip(flat, shape)], axis=-1
    ).astype(np.float32)
    return vox_coords, ref_3d


def point_sampling(
    ref_3d: jax.Array,
    rots: jax.Array,
    trans: jax.Array,
    intrins: jax.Array,
    post_rots: jax.Array,
    post_trans: jax.Array,
    bda: jax.Array,
    *,
    pc_range: Sequence[float],
    input_size: Sequence[int],
    d_bound: Sequence[float] = (2.0, 58.0),
    fidelity: str = "official",
) -> tuple[jax.Array, jax.Array]:
    """Project unit-cube reference points into each camera: normalised ``(u, v, d)`` and the visibility mask.

    Args:
      ref_3d: ``(Q, 3)`` or ``(B, Q, 3)`` float, points in the unit cube of ``pc_range`` (x, y, z).
      rots, trans: ``(B, N, 3, 3)``, ``(B, N, 3)`` camera -> LiDAR rotation and translation (``cam2lidar``).
      intrins: ``(B, N, 4, 4)`` (the KITTI ``P2`` as 4x4, translation column included).
      post_rots, post_trans: ``(B, N, 3, 3)``, ``(B, N, 3)`` image augmentation (resize / crop); only the
        top-left 2x2 block and the first two entries act on (u, v).
      bda: ``(B, 4, 4)`` (homogeneous) BEV augmentation.
      pc_range: static ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres.
      input_size: static ``(H_img, W_img)`` of the network's input image (not the feature map).
      d_bound: static ``(d_min, d_max)`` of the depth normalisation; the encoder default ``(2, 58)``, NOT the
        LSS grid config (behaviour 3).
      fidelity: ``"official"`` (the released view bug: the depth test is on the normalised depth) or ``"paper"``
        (the intended test on the metric depth).

    Returns:
      ``reference_points_cam (B, N, Q, 3)`` float32 ``(u_px / W_img, v_px / H_img, (d - d_min) / (d_max -
      d_min))`` and ``mask (B, N, Q)`` bool: ``depth test & eps < u < 1 - eps & eps < v < 1 - eps``.

    Maths (float32, highest matmul precision): metres ``p = r * (hi - lo) + lo``; ``p = inv(bda) [p, 1]``;
    ``p = inv(rots) (p - trans)``; ``c = intrins [p, 1]``; ``d = c_z``; ``(u, v) =
    post_rots[:2, :2] (c_xy / max(d, eps)) + post_trans[:2]``. torch counterpart:
    ``VoxFormerEncoder_DFA3D.point_sampling`` (one pillar point per query, ``D = 1``), whose outputs are
    ``reference_points_cam (N, B, Q, 1, 3)`` and ``bev_mask (N, B, Q, 1)``; it also accepts 3x3 ``intrins`` /
    ``bda``, which the camera pipeline never produces (the camera parameters are checked as everywhere in the
    camera model, :func:`voxdet_jax.ops.lss.check_camera_params`).
    """
    check_choice("fidelity", fidelity, FIDELITIES)
    if len(pc_range) != 6:
        raise ValueError(f"pc_range must have 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got {pc_range}")
    if len(input_size) != 2:
        raise ValueError(f"input_size must be (H_img, W_img), got {input_size}")
    if len(d_bound) < 2:
        raise ValueError(f"d_bound must start with (d_min, d_max), got {d_bound}")
    B, N = check_camera_params(rots, trans, intrins, post_rots, post_trans, bda)
    if ref_3d.ndim == 2:
        ref_3d = jnp.broadcast_to(ref_3d, (B, *ref_3d.shape))
    if ref_3d.ndim != 3 or ref_3d.shape[0] != B or ref_3d.shape[-1] != 3:
        raise ValueError(f"ref_3d must have shape (Q, 3) or ({B}, Q, 3), got {tuple(ref_3d.shape)}")
    Q = ref_3d.shape[1]
    f32 = jnp.float32
    ref_3d, rots, trans, intrins, post_rots, post_trans, bda = (
        jnp.asarray(a, f32) for a in (ref_3d, rots, trans, intrins, post_rots, post_trans, bda)
    )

    lo = jnp.asarray(pc_range[:3], f32)
    hi = jnp.asarray(pc_range[3:], f32)
    p = ref_3d * (hi - lo) + lo  # (B, Q, 3) metres
    inv_bda = jnp.linalg.inv(bda)  # homogeneous 4x4: p = (inv(bda) [p, 1])[:3]
    p = jnp.einsum("bij,bqj->bqi", inv_bda[:, :3, :3], p, precision=_HI) + inv_bda[:, None, :3, 3]
    p = p[:, None] - trans[:, :, None, :]  # (B, N, Q, 3)
    p = jnp.einsum("bnij,bnqj->bnqi", jnp.linalg.inv(rots), p, precision=_HI)
    cam = jnp.einsum("bnij,bnqj->bnqi", intrins[..., :3, :3], p, precision=_HI) + intrins[:, :, None, :3, 3]
    d = cam[..., 2]
    uv = cam[..., :2] / jnp.maximum(d, EPS)[..., None]
    uv = jnp.einsum("bnij,bnqj->bnqi", post_rots[..., :2, :2], uv, precision=_HI) + post_trans[:, :, None, :2]
    h_img, w_img = (float(s) for s in input_size)
    u = uv[..., 0] / w_img
    v = uv[..., 1] / h_img
    d_norm = (d - d_bound[0]) / (d_bound[1] - d_bound[0])
    depth_ok = (d_norm if fidelity == "official" else d) > EPS
    mask = depth_ok & (u > EPS) & (u < 1.0 - EPS) & (v > EPS) & (v < 1.0 - EPS)
    points = jnp.stack([u, v, d_norm], axis=-1)
    chex.assert_shape(points, (B, N, Q, 3))
    chex.assert_shape(mask, (B, N, Q))
    return points, mask


def gather_query_slots(is_query: jax.Array, capacity: int) -> tuple[jax.Array, jax.Array]:
    """The first ``capacity`` query voxels of each sample, in the voxel order, as gather / scatter indices.

    ``is_query (B, Q)`` bool -> ``(index (B, K) int32, valid (B, K) bool)``: ``index[b, k]`` is the k-th query voxel
    of sample ``b`` for ``k < count_b`` and ``Q`` (out of range: a scatter with ``mode="drop"`` ignores it; clip
    it for gathering) for the padding slots, ``valid = k < count_b``. A sample with more than ``K`` queries keeps
    its first ``K`` (the caller checks the counts). No torch counterpart: the official head gathers a list of
    varying length (``unmasked_idx``, spec section 2.6).
    """
    if is_query.ndim != 2 or is_query.dtype != jnp.bool_:
        raise ValueError(f"is_query must be a (B, Q) bool array, got {is_query.dtype} {tuple(is_query.shape)}")
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    q = is_query.shape[1]
    index = jax.vmap(lambda m: jnp.nonzero(m, size=capacity, fill_value=q)[0])(is_query).astype(jnp.int32)
    return index, index < q
