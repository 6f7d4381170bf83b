"""The camera models' image / depth front end: CGFormer's ``img_backbone`` + ``img_neck`` + ``depth_net``.

One home for what the camera VoxDet (:class:`voxdet_jax.models.voxdet_camera.VoxDetCamera`) and its depth
pretraining (:class:`voxdet_jax.models.cgformer_seg_depth.CGFormerSegDepth`) share, as the official ``VoxDet`` and
``CGFormerSegDepth`` share ``image_encoder`` / ``extract_img_feat`` (spec ``official_voxdet.md`` §2.1-2.3, §7):

* :data:`CAMERA_PARAM_NAMES` -- the official ``img_inputs[1:7]``;
* :class:`CameraFrontEnd` -- a mixin for an ``nnx.Module`` whose ``self.config`` is a
  :class:`~voxdet_jax.configs.model.CameraFrontEndConfig` (with ``channels`` = ``numC_Trans``):
  :meth:`~CameraFrontEnd._build_front_end` attaches ``img_backbone`` (CustomResNet), ``img_neck`` (SECONDFPN) and
  ``depth_net`` (GeometryDepth_Net) under their official names (so a torch state dict converts as a table and a
  pretraining checkpoint loads into the camera model key by key), :meth:`~CameraFrontEnd.check_inputs` validates
  the camera inputs, :meth:`~CameraFrontEnd.image_features` runs the three modules.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.configs.model import CAMERA_CHANNELS, IMG_DOWNSAMPLE, IMG_NECK_UPSAMPLE_STRIDES
from voxdet_jax.nn.geometry_depth import GeometryDepth_Net
from voxdet_jax.nn.image_backbone import CustomResNet
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.second_fpn import SECONDFPN

__all__ = ["CAMERA_PARAM_NAMES", "CameraFrontEnd"]

# img_inputs[1:7] of the official data pipeline, in that order
CAMERA_PARAM_NAMES = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")


def _set_dropout_rate(module: nnx.Module, rate: float) -> None:
    """Set every ``nnx.Dropout`` under ``module`` to ``rate`` (the depth net's only one is the ASPP's, built with
    the official 0.5; the config's ``aspp_dropout`` sets it, 0 for deterministic training)."""
    for _, node in nnx.iter_graph(module):
        if isinstance(node, nnx.Dropout):
            node.rate = float(rate)


class CameraFrontEnd:
    """Mixin of the camera models: the official ``img_backbone``, ``img_neck``, ``depth_net`` and their inputs.

    The host class is an ``nnx.Module`` with ``self.config`` (a
    :class:`~voxdet_jax.configs.model.CameraFrontEndConfig` that also has ``channels``) and ``self.options``.
    """

    config: object
    options: BuildOptions

    def _build_front_end(self, cfg, options: BuildOptions, rngs: nnx.Rngs) -> None:
        """Attach ``img_backbone``, ``img_neck``, ``depth_net`` (in that order: the parameter RNG stream is drawn in
        construction order) from the front-end fields of ``cfg``; context width ``cfg.channels``."""
        neck_out = (cfg.neck_channels,) * len(IMG_NECK_UPSAMPLE_STRIDES)
        self.img_backbone = CustomResNet(
            stem_width=cfg.img_stem_width,
            channels=cfg.img_widths,
            layers=cfg.img_layers,
            drop_path_rate=cfg.img_drop_path_rate,
            options=options,
            rngs=rngs,
        )
        self.img_neck = SECONDFPN(cfg.img_neck_in_channels, neck_out, IMG_NECK_UPSAMPLE_STRIDES, rngs=rngs)
        self.depth_net = GeometryDepth_Net(
            IMG_DOWNSAMPLE,
            sum(neck_out),
            cfg.channels,
            CAMERA_CHANNELS,
            dbound=cfg.dbound,
            aggregation_dims=cfg.depth_agg_channels,
            options=options,
            rngs=rngs,
        )
        _set_dropout_rate(self.depth_net, cfg.aspp_dropout)

    def check_inputs(self, img, cam_params, stereo_depth):
        """Normalise and validate the inputs: ``(img (B, N, H, W, 3), cams tuple, stereo_depth (B, H, W))``.

        ``ValueError`` naming the argument, the expected and the received shape: an image of another size than
        the config's ``input_size``, camera parameters of the wrong shape (e.g. 3x3 intrinsics), a stereo depth
        map of another resolution than the image.
        """
        cfg = self.config
        h, w = cfg.input_size
        img = jnp.asarray(img)
        if img.ndim == 4:
            img = img[:, None]
        if img.ndim != 5 or img.shape[1] != 1 or img.shape[-1] != 3 or not jnp.issubdtype(img.dtype, jnp.floating):
            raise ValueError(
                f"img must be a float image (B, 1, H, W, 3) (one camera, channel-last; (B, H, W, 3) also accepted), "
                f"got shape {tuple(img.shape)} dtype {img.dtype}"
            )
        if img.shape[2:4] != (h, w):
            raise ValueError(
                f"img must be {h}x{w} (the preset's input_size (H, W) = {cfg.input_size}), got {img.shape[2]}x"
                f"{img.shape[3]} (shape {tuple(img.shape)})"
            )
        b, n = img.shape[:2]
        if isinstance(cam_params, dict):
            missing = [k for k in CAMERA_PARAM_NAMES if k not in cam_params]
            if missing:
                raise ValueError(f"cam_params: missing {missing}; expected the keys {CAMERA_PARAM_NAMES}")
            cam_params = [cam_params[k] for k in CAMERA_PARAM_NAMES]
        if len(cam_params) != len(CAMERA_PARAM_NAMES):
            raise ValueError(
                f"cam_params must be the {len(CAMERA_PARAM_NAMES)} arrays {CAMERA_PARAM_NAMES} (img_inputs[1:7]), "
                f"got {len(cam_params)}"
            )
        expected = {
            "rots": (b, n, 3, 3),
            "trans": (b, n, 3),
            "intrins": (b, n, 4, 4),
            "post_rots": (b, n, 3, 3),
            "post_trans": (b, n, 3),
            "bda": (b, 4, 4),
        }
        cams = []
        for name, arr in zip(CAMERA_PARAM_NAMES, cam_params, strict=True):
            arr = jnp.asarray(arr)
            if tuple(arr.shape) != expected[name] or not jnp.issubdtype(arr.dtype, jnp.floating):
                hint = " (the 4x4 P2 padded with [0, 0, 0, 1])" if name == "intrins" else ""
                raise ValueError(
                    f"cam_params {name} must be float {expected[name]}{hint} for img {tuple(img.shape)}, "
                    f"got shape {tuple(arr.shape)} dtype {arr.dtype}"
                )
            cams.append(arr.astype(jnp.float32))
        depth = jnp.asarray(stereo_depth)
        if depth.ndim == 4 and depth.shape[1] == 1:
            depth = depth[:, 0]
        if tuple(depth.shape) != (b, h, w) or not jnp.issubdtype(depth.dtype, jnp.floating):
            raise ValueError(
                f"stereo_depth must be a float depth map (B, H, W) = {(b, h, w)} in metres at the image resolution "
                f"((B, 1, H, W) also accepted), got shape {tuple(depth.shape)} dtype {depth.dtype}"
            )
        return img, tuple(cams), depth.astype(jnp.float32)

    def image_features(self, img, cams, stereo_depth) -> tuple[jax.Array, jax.Array]:
        """The official ``image_encoder`` + ``depth_net`` (inputs as :meth:`check_inputs` returns them):
        ``(context (B * N, fH, fW, C), depth (B * N, fH, fW, D))``, the depth a softmax over the ``D`` bins."""
        b, n, h, w, _ = img.shape
        x = img.reshape(b * n, h, w, 3).astype(self.options.jnp_dtype)
        feats = self.img_neck(self.img_backbone(x))  # (B*N, fH, fW, 4 * neck_channels)
        mlp_input = self.depth_net.get_mlp_input(*cams)  # (B, N, 33)
        return self.depth_net(feats, mlp_input.reshape(b * n, -1), stereo_depth)
