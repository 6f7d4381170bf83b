"""The camera-parameter vector of the camera DepthNet (BEVDepth's camera-aware "mlp_input").

torch counterpart: ``GeometryDepth_Net.get_mlp_input`` (``mmdet3d_plugin/models/img2bev/GeometryDepth_Net.py``;
spec ``official_voxdet.md`` section 2.3; fixture ``torch_official_camera/depth_net.npz`` sub-case ``mlp/``). The
vector goes through ``DepthNet.bn`` (BatchNorm1d) and the two camera-aware SE gates of
:class:`voxdet_jax.nn.depth_net.DepthNet`.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

__all__ = ["camera_mlp_input", "camera_mlp_channels"]


def camera_mlp_channels(intrins_width: int = 4, bda_size: int = 4) -> int:
    """Length of :func:`camera_mlp_input`'s vector: 33 for the released 4x4 intrinsics and 4x4 bda.

    ``intrins_width`` 4 (KITTI's 3x4 / 4x4 projection) gives 18 scalars, plus 3 for a 4x4 bda's translation;
    3 (a 3x3 K) gives 15 scalars and never the bda translation (the official code adds it only in the 4-wide
    branch); then 12 for ``[rot | tran]``.
    """
    if intrins_width == 4:
        return 18 + (3 if bda_size == 4 else 0) + 12
    return 15 + 12


def _check(name: str, a: jax.Array, shapes: tuple[tuple[int | None, ...], ...], what: str) -> None:
    ok = any(a.ndim == len(s) and all(w is None or w == d for w, d in zip(s, a.shape)) for s in shapes)
    if not ok:
        raise ValueError(f"camera_mlp_input: {name} must have shape {what}, got {tuple(a.shape)}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise ValueError(f"camera_mlp_input: {name} must be floating point, got dtype {a.dtype}")


def camera_mlp_input(
    rots: jax.Array,
    trans: jax.Array,
    intrins: jax.Array,
    post_rots: jax.Array,
    post_trans: jax.Array,
    bda: jax.Array | None = None,
) -> jax.Array:
    """The per-camera vector of intrinsics, image-augmentation, bda and camera-to-LiDAR extrinsics.

    Args:
      rots: ``(B, N, 3, 3)`` camera-to-LiDAR rotation.
      trans: ``(B, N, 3)`` camera-to-LiDAR translation.
      intrins: ``(B, N, 4, 4)`` or ``(B, N, 3, 4)`` (KITTI's projection P2, the released case) or ``(B, N, 3, 3)``.
      post_rots: ``(B, N, 3, 3)`` image-augmentation rotation (resize).
      post_trans: ``(B, N, 3)`` image-augmentation translation (crop).
      bda: ``(B, 4, 4)`` (released) or ``(B, 3, 3)`` BEV augmentation; ``None`` = identity 3x3 (as the official).

    Returns:
      ``(B, N, C)`` in the dtype of the promoted inputs, ``C`` = :func:`camera_mlp_channels` (33 released). With
      4-wide intrinsics the order is ``fx, fy, cx, cy, P[0,3], P[1,3], P[2,3], post_rot[0,0], post_rot[0,1],
      post_tran[0], post_rot[1,0], post_rot[1,1], post_tran[1], bda[0,0], bda[0,1], bda[1,0], bda[1,1],
      bda[2,2]``, then ``bda[:3, 3]`` if bda is 4x4, then ``[rot | tran]`` (3x4) row-major. With a 3x3 K the three
      ``P[:, 3]`` values and the bda translation are absent (the official 3x3 branch).

    Pure, jit/vmap/grad-safe; shapes are static so the branch is chosen at trace time.
    """
    rots, trans, intrins = jnp.asarray(rots), jnp.asarray(trans), jnp.asarray(intrins)
    post_rots, post_trans = jnp.asarray(post_rots), jnp.asarray(post_trans)
    _check("rots", rots, ((None, None, 3, 3),), "(B, N, 3, 3)")
    B, N = rots.shape[:2]
    _check("trans", trans, ((B, N, 3),), f"(B, N, 3) = ({B}, {N}, 3)")
    _check(
        "intrins",
        intrins,
        ((B, N, 4, 4), (B, N, 3, 4), (B, N, 3, 3)),
        f"(B, N, 4, 4), (B, N, 3, 4) or (B, N, 3, 3) with (B, N) = ({B}, {N})",
    )
    _check("post_rots", post_rots, ((B, N, 3, 3),), f"(B, N, 3, 3) = ({B}, {N}, 3, 3)")
    _check("post_trans", post_trans, ((B, N, 3),), f"(B, N, 3) = ({B}, {N}, 3)")
    dt = jnp.result_type(rots, trans, intrins, post_rots, post_trans)
    if bda is None:
        bda = jnp.broadcast_to(jnp.eye(3, dtype=dt), (B, 3, 3))
    bda = jnp.asarray(bda)
    _check("bda", bda, ((B, 4, 4), (B, 3, 3)), f"(B, 4, 4) or (B, 3, 3) with B = {B}")
    dt = jnp.result_type(dt, bda)
    bda = jnp.broadcast_to(bda[:, None].astype(dt), (B, N, *bda.shape[-2:]))
    k, pr, pt = intrins.astype(dt), post_rots.astype(dt), post_trans.astype(dt)
    values = [k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2]]
    if intrins.shape[-1] == 4:
        values += [k[..., 0, 3], k[..., 1, 3], k[..., 2, 3]]
    values += [pr[..., 0, 0], pr[..., 0, 1], pt[..., 0], pr[..., 1, 0], pr[..., 1, 1], pt[..., 1]]
    values += [bda[..., 0, 0], bda[..., 0, 1], bda[..., 1, 0], bda[..., 1, 1], bda[..., 2, 2]]
    parts = [jnp.stack(values, axis=-1)]
    if intrins.shape[-1] == 4 and bda.shape[-1] == 4:
        parts.append(bda[..., :3, 3])
    sensor2ego = jnp.concatenate([rots.astype(dt), trans.astype(dt)[..., None]], axis=-1).reshape(B, N, 12)
    out = jnp.concatenate(parts + [sensor2ego], axis=-1)
    chex.assert_shape(out, (B, N, camera_mlp_channels(intrins.shape[-1], bda.shape[-1])))
    return out
