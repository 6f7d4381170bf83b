"""Spatially decoupled FPN: separate top-down FPN branches for classification and regression, with TPV modules.

torch counterpart: ``SpatiallyDecoupledFPN`` in ``mmdet3d_plugin/models/necks/spatial_deocupled_fpn_dense.py``
(spec ``official_voxdet.md`` §1.5, §4.4), the ``local_encoder_neck`` of the occupancy encoder. Channel-last.

Each branch runs the GeneralizedLSSFPN top-down pass over 3 levels ``[e0, e1, e2]`` (finest first). For
``i = 1`` then ``i = 0``::

    u    = trilinear_resize(c[i + 1] -> size of c[i])        # align_corners=False (F.interpolate(size=...))
    c[i] = fpn_convs[i](lateral_convs[i](concat[TPV_i(c[i]), u]))

with ``c`` starting from the raw inputs, so the coarsest level never passes a TPV module and level 0 sees the
already-updated level 1. ``lateral_convs[i]`` is a 1x1x1 ConvModule (conv without bias, GN, ReLU) from
``C_i + (C_2 if i == 1 else out)`` channels, ``fpn_convs[i]`` a 3x3x3 ConvModule. Outputs ``[c0, c1]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import ConvModule, assert_channels_last, maybe_remat
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.tpv import TPVDecoupleModule
from voxdet_jax.ops.sampling import resize

__all__ = ["SpatiallyDecoupledFPN"]


class SpatiallyDecoupledFPN(nnx.Module):
    """Official ``SpatiallyDecoupledFPN`` (3 input levels, 2 outputs per branch), plus ablation switches.

    Args:
      in_channels: channels of the 3 input levels ``(C0, C1, C2)`` (released: ``(128, 128, 128)``).
      out_channels: output channels of every level (released 128).
      share_fpn: ``False`` (released): two branches with separate weights, attributes ``lateral_convs_cls``,
        ``fpn_convs_cls``, ``sp_tpvs_cls`` and the same with ``_reg``. ``True`` (ablation "task-shared SVE"): ONE
        branch with attributes ``lateral_convs``, ``fpn_convs``, ``sp_tpvs`` (GeneralizedLSSFPN-style names) whose
        outputs are returned for both tasks (``cls is reg``). ``"convs"``: the official ``share_fpn=True``, which
        shares the lateral/fpn convs (stored under the ``_cls`` names, no ``_reg`` conv keys) but keeps separate
        ``sp_tpvs_cls`` / ``sp_tpvs_reg`` TPV modules, so the two outputs still differ.
      tpv_cls, tpv_reg: whether the classification / regression branch has TPV modules (an absent TPV is the
        identity; no parameters). With ``share_fpn=True`` the single branch has TPVs iff ``tpv_cls`` (and
        ``tpv_reg`` must equal it). ``tpv_cls=tpv_reg=False`` with ``share_fpn=True`` is a plain LSS-FPN.
      tpv_kernel_size: ``kernel_size`` of the TPV plane 1x1 convs (released 1).
      tpv_down_ratio: TPV ``mid_channels = int(out_channels // tpv_down_ratio)`` (released 1.0).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`: ``num_groups`` of the ConvModules and of the TPV
        modules (released 32 for both; the official FPN has separate ``norm_cfg`` / ``num_groups``, always equal
        in the released configs), ``conv_impl``, and ``remat``: recompute each TPV module and each lateral and
        fpn conv in the backward pass (:func:`~voxdet_jax.nn.layers.remat_call`; same numbers, less memory).
      rngs: parameter RNG.

    ``__call__(feats)`` with ``feats`` a sequence of 3 arrays ``(B, X_i, Y_i, Z_i, C_i)`` -> ``(cls, reg)``, each a
    list ``[level0 (B, X0, Y0, Z0, out), level1 (B, X1, Y1, Z1, out)]``.

    Parameters (released, C = 128): 4,190,424.
    """

    def __init__(
        self,
        in_channels: Sequence[int] = (128, 128, 128),
        out_channels: int = 128,
        *,
        share_fpn: bool | str = False,
        tpv_cls: bool = True,
        tpv_reg: bool = True,
        tpv_kernel_size: int = 1,
        tpv_down_ratio: float = 1.0,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        in_channels = tuple(int(c) for c in in_channels)
        if len(in_channels) != 3:
            raise ValueError(f"in_channels must list 3 levels, got {in_channels}")
        if share_fpn not in (False, True, "convs"):
            raise ValueError(f"share_fpn must be False, True or 'convs', got {share_fpn!r}")
        if share_fpn is True and tpv_cls != tpv_reg:
            raise ValueError(f"share_fpn=True has one branch: tpv_cls ({tpv_cls}) must equal tpv_reg ({tpv_reg})")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.share_fpn = share_fpn
        self.options = options
        mid = int(out_channels // tpv_down_ratio)
        n = len(in_channels) - 1  # levels with a lateral/fpn conv

        def convs(prefix: str) -> None:
            lat, fpn = [], []
            for i in range(n):
                cin = in_channels[i] + (in_channels[i + 1] if i == n - 1 else out_channels)
                lat.append(ConvModule(cin, out_channels, 1, norm="gn", options=options, rngs=rngs))
                fpn.append(ConvModule(out_channels, out_channels, 3, padding=1, norm="gn", options=options, rngs=rngs))
            setattr(self, f"lateral_convs{prefix}", nnx.List(lat))
            setattr(self, f"fpn_convs{prefix}", nnx.List(fpn))

        def tpvs(name: str) -> None:
            mods = [
                TPVDecoupleModule(
                    in_channels[i],
                    mid_channels=mid,
                    kernel_size=tpv_kernel_size,
                    options=options,
                    rngs=rngs,
                )
                for i in range(n)
            ]
            setattr(self, name, nnx.List(mods))

        if share_fpn is True:
            self.branches = ("",)
            convs("")
            if tpv_cls:
                tpvs("sp_tpvs")
        else:
            self.branches = ("_cls", "_reg")
            convs("_cls")
            if share_fpn is False:
                convs("_reg")
            if tpv_cls:
                tpvs("sp_tpvs_cls")
            if tpv_reg:
                tpvs("sp_tpvs_reg")

    def _branch(self, feats: list[jax.Array], suffix: str) -> list[jax.Array]:
        conv_suffix = "_cls" if self.share_fpn == "convs" else suffix
        lateral = getattr(self, f"lateral_convs{conv_suffix}")
        fpn = getattr(self, f"fpn_convs{conv_suffix}")
        tpv = getattr(self, f"sp_tpvs{suffix}", None)
        c = list(feats)
        for i in range(len(c) - 2, -1, -1):
            u = resize(c[i + 1], size=c[i].shape[1:4], mode="linear")
            remat = self.options.remat
            t = maybe_remat(tpv[i], c[i], remat=remat) if tpv is not None else c[i]
            cat = jnp.concatenate([t, u.astype(t.dtype)], axis=-1)
            c[i] = maybe_remat(fpn[i], maybe_remat(lateral[i], cat, remat=remat), remat=remat)
        return c[:-1]

    def __call__(self, feats: Sequence[jax.Array]) -> tuple[list[jax.Array], list[jax.Array]]:
        if len(feats) != 3:
            raise ValueError(f"SpatiallyDecoupledFPN expects 3 levels, got {len(feats)}")
        for i, (f, c) in enumerate(zip(feats, self.in_channels, strict=True)):
            assert_channels_last(f, 5, c, f"SpatiallyDecoupledFPN feats[{i}]")
            if f.shape[0] != feats[0].shape[0]:
                raise ValueError(f"feats[{i}] batch {f.shape[0]} != feats[0] batch {feats[0].shape[0]}")
        feats = list(feats)
        if self.share_fpn is True:
            out = self._branch(feats, "")
            return out, out
        return self._branch(feats, "_cls"), self._branch(feats, "_reg")
