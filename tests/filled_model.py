"""Small camera-model configs and concrete models without running their initialisers (tests only).

Building the camera front end eagerly (or compiling its initialisers) costs minutes on a 2-core CPU; tests that need
*some* weights build the model abstractly (``nnx.eval_shape``) and fill every variable from NumPy instead:
Gaussian weights scaled by 1/sqrt(fan-in), unit / zero BatchNorm affine and statistics, fixed RNG keys.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.configs import DepthPretrainConfig, VoxDetCameraConfig
from voxdet_jax.models import build_model
from voxdet_jax.porting.convert import _cheap_tracer_errors

# The smallest front end the modules accept: 64x64 images (8x8 features: the NA window needs >= 5 and the
# U-Nets a multiple of 4), one bottleneck per stage, 8 channels; no dropout.
MINI_CAMERA = VoxDetCameraConfig(
    channels=8,
    num_groups=4,
    head_channels=4,
    label_shape=(16, 16, 8),
    num_classes=5,
    input_size=(64, 64),
    img_stem_width=8,
    img_widths=(4, 8, 8, 8),
    img_layers=(1, 1, 1, 1),
    neck_channels=8,
    depth_agg_channels=8,
    aspp_dropout=0.0,
    voxformer_layers=1,
    voxformer_dropout=0.0,
)
MINI_PRETRAIN = DepthPretrainConfig.from_camera(MINI_CAMERA, seg_channels=(8, 8, 8))


def _fill(path, v, rng: np.random.Generator):
    name = str(path[-1])
    value = v.get_value()
    if isinstance(v, nnx.Param):
        shape = value.shape
        if len(shape) <= 1:
            return np.ones(shape, np.float32) if name == "weight" else 0.1 * rng.normal(size=shape).astype(np.float32)
        return (rng.normal(size=shape) / np.sqrt(np.prod(shape[:-1]))).astype(np.float32)
    if jax.dtypes.issubdtype(value.dtype, jax.dtypes.prng_key):
        return jax.random.key(int(rng.integers(1 << 30)))
    if name == "running_var":
        return rng.uniform(0.5, 1.5, value.shape).astype(value.dtype)
    if name == "running_mean":
        return 0.1 * rng.normal(size=value.shape).astype(value.dtype)
    return np.zeros(value.shape, value.dtype)


@functools.lru_cache(maxsize=8)
def filled_model(config, seed: int = 0) -> nnx.Module:
    """``build_model(config)``'s structure (training mode) with every variable filled from NumPy (see module doc).

    Cached per ``(config, seed)`` for the test session: read it (``nnx.state`` / ``nnx.split``), never mutate it.
    """
    with _cheap_tracer_errors():
        model = nnx.eval_shape(lambda: build_model(config))
    rng = np.random.default_rng(seed)
    flat = [(p, v.replace(jnp.asarray(_fill(p, v, rng)))) for p, v in nnx.to_flat_state(nnx.state(model))]
    nnx.update(model, nnx.from_flat_state(flat))
    return model


def camera_batch(config, batch: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    """A random depth-pretraining batch for ``config`` (keys of ``cgformer_seg_depth.BATCH_KEYS``)."""
    rng = np.random.default_rng(seed)
    h, w = config.input_size
    eye3 = np.tile(np.eye(3, dtype=np.float32), (batch, 1, 1, 1))
    k = np.array([[0.7 * w, 0, w / 2, 40.0], [0, 0.7 * w, h / 2, 0.2], [0, 0, 1, 0.003], [0, 0, 0, 1]], np.float32)
    lidar = rng.uniform(size=(batch, h, w)) < 0.15
    return dict(
        img=rng.normal(size=(batch, h, w, 3)).astype(np.float32),
        rots=eye3,
        trans=rng.normal(size=(batch, 1, 3)).astype(np.float32),
        intrins=np.tile(k, (batch, 1, 1, 1)),
        post_rots=eye3.copy(),
        post_trans=np.zeros((batch, 1, 3), np.float32),
        bda=np.tile(np.eye(4, dtype=np.float32), (batch, 1, 1)),
        stereo_depth=np.where(rng.uniform(size=(batch, h, w)) < 0.8, rng.uniform(1, 60, (batch, h, w)), 0).astype(
            np.float32
        ),
        gt_depths=np.where(lidar, rng.uniform(1, 40, (batch, h, w)), 0).astype(np.float32),
        gt_semantics=np.where(lidar, rng.integers(0, config.num_classes, (batch, h, w)), 255).astype(np.uint8),
    )
