"""The camera model's 2-D -> 3-D lifting modules: ``LSSViewTransformer`` and ``VoxelProposalLayer``, channel-last.

torch counterparts: ``mmdet3d_plugin/models/img2bev/LSSViewTransformer.py`` and ``VoxelProposalLayer.py`` of the
official VoxDet (the detector's ``img_view_transformer`` and ``proposal_layer``); spec ``official_voxdet.md``
§2.4, §2.5, §4.7. Neither owns a trainable parameter: their state_dict entries (``frustum``, ``dx``, ``bx``, ``nx``;
``image_grid``) are constants, held here as :class:`~voxdet_jax.nn.layers.Frozen` variables that load from and
export to the torch state_dict but are not counted, differentiated or optimised. The maths is in
:mod:`voxdet_jax.ops.lss`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.nn.layers import Frozen
from voxdet_jax.ops import lss

__all__ = ["LSSViewTransformer", "VoxelProposalLayer", "gen_dx_bx"]

CamParams = Sequence[jax.Array]  # (rots, trans, intrins, post_rots, post_trans, bda), see voxdet_jax.ops.lss


def gen_dx_bx(xbound: Sequence[float], ybound: Sequence[float], zbound: Sequence[float]):
    """Voxel size, first voxel centre and voxel counts ``(3,)`` float32 each, as the official ``gen_dx_bx``.

    ``dx = step``, ``bx = start + step / 2``, ``nx = (stop - start) / step``, each computed in double and rounded
    to float32 (``torch.Tensor([...])``).
    """
    rows = [xbound, ybound, zbound]
    for name, row in zip(("xbound", "ybound", "zbound"), rows, strict=True):
        if len(row) != 3 or not row[2] > 0 or not row[1] > row[0]:
            raise ValueError(
                f"grid_config[{name!r}] must be (start, stop, step) with stop > start, step > 0, got {row}"
            )
    dx = np.array([r[2] for r in rows], np.float32)
    bx = np.array([r[0] + r[2] / 2.0 for r in rows], np.float32)
    nx = np.array([(r[1] - r[0]) / r[2] for r in rows], np.float32)
    return dx, bx, nx


def _split_cams(cam_params: CamParams, name: str = "cam_params"):
    if len(cam_params) != 6:
        raise ValueError(
            f"{name} must be (rots, trans, intrins, post_rots, post_trans, bda), got {len(cam_params)} arrays"
        )
    return tuple(jnp.asarray(a) for a in cam_params)


class LSSViewTransformer(nnx.Module):
    """LSS lift-splat of the image context into the voxel grid (the detector's ``img_view_transformer``).

    Args:
      grid_config: ``{"xbound", "ybound", "zbound", "dbound"}``, each ``(start, stop, step)`` (released:
        x [0, 51.2, 0.4], y [-25.6, 25.6, 0.4], z [-2, 4.4, 0.4], d [2, 58, 0.5] -> grid 128x128x16, D = 112).
      input_size: ``(H_img, W_img)`` of the network input (released ``(384, 1280)``).
      downsample: image -> feature map stride (8).

    Frozen state (torch state_dict keys, not parameters): ``frustum (D, fH, fW, 3)``, ``dx``, ``bx``, ``nx (3,)``.

    ``__call__(feat, depth, cam_params)``, channel-last: ``feat (B, N, fH, fW, C)`` or ``(B * N, fH, fW, C)`` context
    (torch ``(B, N, C, fH, fW)``), ``depth (B, N, fH, fW, D)`` or ``(B * N, fH, fW, D)`` depth distribution (torch
    ``(B * N, D, fH, fW)``), ``cam_params`` the six camera arrays of :mod:`voxdet_jax.ops.lss` (they give B and N)
    -> ``(B, X, Y, Z, C)`` (torch ``(B, C, X, Y, Z)``). torch counterpart: ``LSSViewTransformer.forward``; fixture
    ``lss_view_transformer.npz``.
    """

    TORCH_LAYOUT = {
        "frustum": ("frustum", "identity"),
        "dx": ("dx", "identity"),
        "bx": ("bx", "identity"),
        "nx": ("nx", "identity"),
    }

    def __init__(self, grid_config: Mapping[str, Sequence[float]], input_size: Sequence[int], downsample: int = 8):
        missing = [k for k in ("xbound", "ybound", "zbound", "dbound") if k not in grid_config]
        if missing:
            raise ValueError(f"grid_config must have xbound, ybound, zbound and dbound; missing {missing}")
        dx, bx, nx = gen_dx_bx(grid_config["xbound"], grid_config["ybound"], grid_config["zbound"])
        frustum = lss.create_frustum(input_size, downsample, grid_config["dbound"])
        self.input_size = tuple(int(s) for s in input_size)
        self.downsample = int(downsample)
        self.D, self.fH, self.fW = frustum.shape[:3]
        self.grid = tuple(int(n) for n in nx)  # static output shape (torch: int(self.nx[i]) in bev_pool)
        self.frustum = Frozen(jnp.asarray(frustum))
        self.dx = Frozen(jnp.asarray(dx))
        self.bx = Frozen(jnp.asarray(bx))
        self.nx = Frozen(jnp.asarray(nx))

    def get_geometry(self, cam_params: CamParams) -> jax.Array:
        """Ego coordinates of the frustum points ``(B, N, D, fH, fW, 3)`` (torch ``get_geometry``)."""
        return lss.frustum_geometry(self.frustum[...], *_split_cams(cam_params))

    def __call__(self, feat: jax.Array, depth: jax.Array, cam_params: CamParams) -> jax.Array:
        cams = _split_cams(cam_params)
        B, N = lss.check_camera_params(*cams)
        shape = (self.fH, self.fW)
        feat = self._per_camera("feat", feat, B, N, "C")
        depth = self._per_camera("depth", depth, B, N, "D")
        if feat.shape[2:4] != shape:
            raise ValueError(
                f"feat must be (B, N, {self.fH}, {self.fW}, C) (input_size {self.input_size} / {self.downsample}),"
                f" got shape {feat.shape}"
            )
        if depth.shape[2:] != shape + (self.D,):
            raise ValueError(
                f"depth must be (B, N, {self.fH}, {self.fW}, {self.D}), channel-last with the D = {self.D} bins of dbound"
                f" last (torch's (B * N, D, fH, fW) moved to (B * N, fH, fW, D)), got shape {depth.shape}"
            )
        geom = lss.frustum_geometry(self.frustum[...], *cams)
        return lss.lift_splat(depth, feat, geom, self.dx[...], self.bx[...], self.nx[...], self.grid)

    @staticmethod
    def _per_camera(name: str, x: jax.Array, B: int, N: int, last: str) -> jax.Array:
        """``(B, N, H, W, last)`` from itself or ``(B * N, H, W, last)``; ``ValueError`` naming ``name`` otherwise."""
        if x.ndim == 4 and x.shape[0] == B * N:
            return x.reshape(B, N, *x.shape[1:])
        if x.ndim == 5 and x.shape[:2] == (B, N):
            return x
        raise ValueError(
            f"{name} must be (B, N, fH, fW, {last}) or (B * N, fH, fW, {last}) with (B, N) = {(B, N)} of cam_params,"
            f" got shape {x.shape}"
        )


class VoxelProposalLayer(nnx.Module):
    """Occupancy proposal from the stereo depth (the detector's ``proposal_layer``).

    Args:
      point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres (released ``[0, -25.6, -2, 51.2,
        25.6, 4.4]``).
      input_dimensions: voxel grid ``(X, Y, Z)`` (the official default ``[256, 256, 32]``; released config
        ``[128, 128, 16]``).
      input_size: ``(H_img, W_img)`` of the network input and of the stereo depth (released ``(384, 1280)``).
      per_sample_fallback: apply the "< 10 points" fallback per sample, not over the whole batch (not the
        released behaviour; see :func:`voxdet_jax.ops.lss.proposal_occupancy`).

    Frozen state: ``image_grid (1, H_img, W_img, 2)`` (torch buffer ``(1, 2, H_img, W_img)``).

    ``__call__(cam_params, stereo_depth, *, key=None)``: ``stereo_depth (B, H_img, W_img, 1)`` (channel-last; torch
    ``(B, 1, H_img, W_img)``) or ``(B, H_img, W_img)`` metres, one camera -> ``(B, X, Y, Z, 1)`` float32 0/1
    (torch ``(B, 1, X, Y, Z)``, with fewer than B entries in the cases documented in
    :func:`~voxdet_jax.ops.lss.proposal_occupancy`; here always B, zero-padded). ``key``: PRNG key of the fallback's
    random points (torch uses its global RNG). No parameters (torch has none either). torch counterpart:
    ``VoxelProposalLayer.forward``; fixture ``voxel_proposal.npz``.
    """

    TORCH_LAYOUT = {"image_grid": ("image_grid", "channels_last")}

    def __init__(
        self,
        point_cloud_range: Sequence[float] = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4),
        input_dimensions: Sequence[int] = (256, 256, 32),
        input_size: Sequence[int] = (384, 1280),
        *,
        per_sample_fallback: bool = False,
    ):
        if len(point_cloud_range) != 6:
            raise ValueError(f"point_cloud_range must be 6 numbers (min xyz, max xyz), got {point_cloud_range}")
        if len(input_dimensions) != 3 or any(int(d) <= 0 for d in input_dimensions):
            raise ValueError(f"input_dimensions must be 3 positive ints (X, Y, Z), got {input_dimensions}")
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.input_dimensions = tuple(int(d) for d in input_dimensions)
        self.input_size = tuple(int(s) for s in input_size)
        self.per_sample_fallback = bool(per_sample_fallback)
        self.image_grid = Frozen(jnp.asarray(lss.create_image_grid(input_size))[None])

    def __call__(self, cam_params: CamParams, stereo_depth: jax.Array, *, key: jax.Array | None = None) -> jax.Array:
        cams = _split_cams(cam_params)
        H, W = self.input_size
        depth = stereo_depth[..., 0] if stereo_depth.ndim == 4 and stereo_depth.shape[-1] == 1 else stereo_depth
        if depth.ndim != 3 or depth.shape[1:] != (H, W):
            raise ValueError(
                f"stereo_depth must be (B, {H}, {W}, 1) or (B, {H}, {W}) (input_size {self.input_size}), got shape"
                f" {stereo_depth.shape}"
            )
        occ = lss.voxel_proposal(
            depth,
            self.image_grid[...][0],
            *cams,
            pc_range=self.point_cloud_range,
            spatial_shape=self.input_dimensions,
            key=key,
            per_sample_fallback=self.per_sample_fallback,
        )
        return occ[..., None]
