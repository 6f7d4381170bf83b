"""The stereo depth one-hot of the camera model: per-patch minimum depth, binned with the released rule.

* :func:`depth_bins` -- the number of depth bins of a ``dbound = (start, stop, step)`` (``torch.arange`` length).
* :func:`downsampled_depth_values` -- the bin coordinate ``t`` of the minimum non-zero depth of every
  ``downsample x downsample`` patch.
* :func:`downsampled_depth_one_hot` -- its one-hot over the ``D`` bins (the stereo volume of ``GeometryDepth_Net``).

torch counterpart: ``GeometryDepth_Net.get_downsampled_gt_depth`` (``mmdet3d_plugin/models/img2bev/
GeometryDepth_Net.py``), which returns ``(gt_depths_vals, one_hot)``; spec ``official_voxdet.md`` §2, fixture
``torch_official_camera/depth_net.npz`` sub-case ``stereo/`` (README behaviour 6).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp

__all__ = ["NO_DEPTH", "depth_bins", "downsampled_depth_one_hot", "downsampled_depth_values"]

NO_DEPTH = 1e5
"""What a zero (missing) depth becomes before the per-patch minimum (official ``1e5 * ones_like``)."""


def _check_dbound(dbound: Sequence[float]) -> tuple[float, float, float]:
    if len(dbound) != 3 or not float(dbound[2]) > 0 or not float(dbound[1]) > float(dbound[0]):
        raise ValueError(f"dbound must be (start, stop, step) with stop > start and step > 0, got {tuple(dbound)}")
    return float(dbound[0]), float(dbound[1]), float(dbound[2])


def depth_bins(dbound: Sequence[float]) -> int:
    """``D = len(torch.arange(*dbound))`` = ``ceil((stop - start) / step)`` (112 for the released ``(2, 58, 0.5)``)."""
    start, stop, step = _check_dbound(dbound)
    return int(math.ceil((stop - start) / step))


def _check_depth(depth: jax.Array, downsample: int) -> None:
    if isinstance(downsample, bool) or not isinstance(downsample, numbers.Integral) or downsample < 1:
        raise ValueError(f"downsample must be a positive int, got {downsample!r}")
    if depth.ndim != 3:
        raise ValueError(f"depth must have shape (B, H, W), got {depth.shape}")
    _, h, w = depth.shape
    if h % downsample or w % downsample:
        raise ValueError(
            f"depth must have H and W that are multiples of downsample={downsample}, got (H, W) = ({h}, {w})"
        )
    if not jnp.issubdtype(depth.dtype, jnp.floating):
        raise ValueError(f"depth must be a floating-point array, got dtype {depth.dtype}")


def downsampled_depth_values(
    depth: jax.Array, *, downsample: int = 8, dbound: Sequence[float] = (2.0, 58.0, 0.5)
) -> jax.Array:
    """The bin coordinate of every patch's nearest depth (the official ``gt_depths_vals``).

    Args:
      depth: ``(B, H, W)`` float depth map in metres, 0 = no depth (the stereo depth of one camera per sample;
        the official ``(B, N, H, W)`` with ``N = 1`` squeezed).
      downsample: patch size; ``H`` and ``W`` must be multiples of it.
      dbound: ``(start, stop, step)`` of the depth bins.

    Returns:
      ``(B, H // downsample, W // downsample)`` float (the input dtype): ``t = (m - (start - step / 2)) / step``
      with ``m`` the patch minimum over the non-zero depths (``NO_DEPTH`` = 1e5 when the patch has none). Bin ``k``
      of the one-hot holds ``k + 1 <= t < k + 2`` (see :func:`downsampled_depth_one_hot`).
    """
    _check_depth(depth, downsample)
    start, _, step = _check_dbound(dbound)
    b, h, w = depth.shape
    patches = depth.reshape(b, h // downsample, downsample, w // downsample, downsample)
    patches = jnp.where(patches == 0.0, jnp.asarray(NO_DEPTH, depth.dtype), patches)
    nearest = jnp.min(patches, axis=(2, 4))
    t = (nearest - (start - step / 2)) / step  # float32 arithmetic with Python scalars, as torch
    chex.assert_shape(t, (b, h // downsample, w // downsample))
    return t


def downsampled_depth_one_hot(
    depth: jax.Array,
    *,
    downsample: int = 8,
    dbound: Sequence[float] = (2.0, 58.0, 0.5),
    dtype: jnp.dtype = jnp.float32,
) -> jax.Array:
    """The stereo depth one-hot: one bin per patch for its nearest depth, channel-last.

    The released rule: class ``int(t)`` (truncation) if ``0 <= t < D + 1`` else 0, ``one_hot(D + 1)`` with
    column 0 dropped; i.e. bin ``trunc(t) - 1``, and an all-zero row for ``t < 1`` (depth below
    ``start + step / 2``: 2.25 m for the released bins), ``t >= D + 1`` (58.25 m and beyond) or a patch without
    depth. No gradient flows through it (integer bins).

    Args:
      depth: ``(B, H, W)`` float depth map, 0 = no depth.
      downsample, dbound: as :func:`downsampled_depth_values`.
      dtype: output dtype (the official returns float).

    Returns:
      ``(B, H // downsample, W // downsample, D)`` of 0/1, ``D = depth_bins(dbound)``; the official
      ``(B * h * w, D)`` rows in the same (b, row, column) order, reshaped.
    """
    d = depth_bins(dbound)
    t = jax.lax.stop_gradient(downsampled_depth_values(depth, downsample=downsample, dbound=dbound))
    cls = jnp.where((t < d + 1) & (t >= 0.0), t, 0.0).astype(jnp.int32)  # float -> int truncates toward zero
    one_hot = jax.nn.one_hot(cls - 1, d, dtype=dtype)  # class 0 -> index -1 -> an all-zero row
    chex.assert_shape(one_hot, (*t.shape, d))
    return one_hot
