"""The named presets, one registry: each name is a whole experiment (model + data + optimisation).

Named after the paper setting they reproduce or the CPU job they serve:

* ``voxdet_l_semantickitti`` -- the released VoxDet-L (``configs/voxdet-semnatickitti-lidar.py``, spec §1, §7):
  22,084,900 parameters (21,862,308 without the aux head);
* ``tiny_synthetic`` -- the README's main job on the built-in synthetic benchmark (CPU, minutes; notebook 02 runs it
  on a shorter schedule); its ablation rows ``tiny_ablation_a`` ... ``_f``;
* ``synthetic_study`` -- the paper-analysis studies (``experiments/``); its ablation rows
  ``synthetic_study_a`` ... ``_f``;
* ``voxdet_c_semantickitti`` -- the released camera VoxDet (``configs/voxdet-semantickitti-cam.py``, spec §2, §7):
  52,757,158 trainable parameters; ``voxdet_c_kitti360`` -- its KITTI-360 variant
  (``configs/voxdet-kitt360-cam.py``, spec §2.8): 19 classes, 1408x376 images padded to 384 rows, 48x176 feature
  maps, 52,757,030 parameters, ``data.dataset = "kitti360"``; ``tiny_camera_synthetic`` -- the README's camera
  job on the built-in synthetic camera benchmark (the camera model at the widths of the official e2e fixture,
  96x320 images, 32x32x8 labels of 0.8 m; 6,500,907 parameters; CPU, minutes); ``tiny_camera_smoke`` -- the
  camera model at its smallest (64x96 images, 16x16x8 labels) for tests and CI smoke runs. The released presets'
  data and training sections are the released settings.
* ``depth_pretrain`` -- the camera model's depth pretraining (``configs/depth_pretrain.py``, ``CGFormerSegDepth``,
  spec §7): 40,653,794 parameters, 50k steps of batch 8; its checkpoint initialises ``voxdet_c_semantickitti``
  non-strictly (:func:`voxdet_jax.porting.init_from.init_from`); ``tiny_depth_pretrain_synthetic`` -- the same on
  the front end of ``tiny_camera_synthetic``, 120 steps on a CPU.

:func:`get_experiment` returns a preset, :func:`get_model_config` just its model (``voxdet-jax convert
--preset``), and a name's default work directory is ``runs/<name>``.
"""

from __future__ import annotations

from collections.abc import Callable

from voxdet_jax.configs.experiment import DataConfig, ExperimentConfig, TrainConfig
from voxdet_jax.configs.model import ABLATION_ROWS, DepthPretrainConfig, VoxDetCameraConfig, VoxDetLiDARConfig

__all__ = ["PRESETS", "get_experiment", "get_model_config", "preset_names"]

# The released model. Its convs stay "xla" (portable, cuDNN on a GPU); on a CPU "winograd" is faster (see
# docs/performance.md and experiments/bench_model.py).
_RELEASED_MODEL = VoxDetLiDARConfig()

# The main job's network: 16 channels, 32x32x4 features, 64x64x8 labels (0.8 m voxels, the synthetic 256x256x32
# scenes downsampled 4x). The auxiliary OccHead is off: its three full-resolution losses double the step time of
# this small model. Why this grid and not 128x128x16 (experiments/results/main_job_recipe.md): at 0.3 s per step
# 1500 steps fit the 10 minutes and the classes appear; 128x128x16 costs ~0.8 s per step, and its ~500 steps
# leave a ground slab of road and sidewalk.
_TINY_MODEL = VoxDetLiDARConfig(
    channels=16,
    label_shape=(64, 64, 8),
    backbone_layers=(1, 1, 1),
    occ_encoder_layers=(1, 1, 1),
    drop_path_rate=0.1,
    num_groups=4,
    head_channels=8,
    num_inst_layer=2,
    aux_head=False,
    conv_impl="fold",
)

# The studies' network: the same, 16 channels on 64x64x8 labels (0.8 m voxels).
_STUDY_MODEL = _TINY_MODEL.replace(label_shape=(64, 64, 8), channels=16, head_channels=8, num_groups=4)


# The released camera model (spec §2, §4.8) and its KITTI-360 variant: one class fewer, 1408-wide images.
_CAMERA_MODEL = VoxDetCameraConfig()
_CAMERA_KITTI360_MODEL = VoxDetCameraConfig(num_classes=19, input_size=(384, 1408))

# The camera model for CPU work on the synthetic camera benchmark: the widths of the official e2e fixture
# (voxdet_camera_e2e.npz: 96x320 images, a ResNet-50d with stem 8 and widths (4, 8, 16, 32), SECONDFPN 4 x 16,
# 16 channels with GN(4)) on 32x32x8 labels of 0.8 m (the synthetic 128x128x32 scenes of 0.2 m downsampled 4x:
# 25.6 m ahead, +-12.8 m to the sides). The depth bins stay 112 (the depth aggregation's attention is hard-coded
# to 112); the depth aggregation's 3-D U-Net runs at 8 channels instead of 32 and the 3-D convs fold depth into
# the batch ("fold"): at 32 channels that U-Net over (112, 12, 40) volumes took 5.5 of the 5.7 s of a batch-2
# train step here (docs/performance.md).
_TINY_CAMERA_MODEL = VoxDetCameraConfig(
    channels=16,
    label_shape=(32, 32, 8),
    point_cloud_range=(0.0, -12.8, -2.0, 25.6, 12.8, 4.4),
    num_groups=4,
    head_channels=8,
    input_size=(96, 320),
    img_stem_width=8,
    img_widths=(4, 8, 16, 32),
    neck_channels=16,
    depth_agg_channels=8,
    conv_impl="fold",
)


# The camera configs set optimizer_config = dict(grad_clip=dict(max_norm=20)), which the released trainer never
# reads (spec §7): the camera presets clip at 20 as the configs say; `--set train.clip_norm=None` is the released run.
CAMERA_CLIP_NORM = 20.0


# The camera model at its smallest, for tests and CI smoke runs (a train step compiles in a fraction of the tiny
# preset's time): 64x96 images, 8 channels, one layer or block wherever the config allows, 16x16x8 labels of 0.8 m
# over 12.8 x 12.8 m (the synthetic 64x64x32 scenes downsampled 4x); dropout and drop path off (deterministic).
_SMOKE_CAMERA_MODEL = _TINY_CAMERA_MODEL.replace(
    input_size=(64, 96),
    label_shape=(16, 16, 8),
    point_cloud_range=(0.0, -6.4, -2.0, 12.8, 6.4, 4.4),
    channels=8,
    num_groups=2,
    head_channels=8,
    voxformer_heads=2,
    voxformer_layers=1,
    img_layers=(1, 1, 1, 1),
    occ_encoder_layers=(1, 1, 1),
    num_inst_layer=1,
    drop_path_rate=0.0,
    img_drop_path_rate=0.0,
    aspp_dropout=0.0,
    voxformer_dropout=0.0,
)


def _tiny_camera_smoke(model: VoxDetCameraConfig = _SMOKE_CAMERA_MODEL, name: str = "tiny_camera_smoke"):
    # a plumbing check of the whole camera pipeline (tests, notebook 04 under CI), not a model that learns much
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(num_train_scenes=4, num_val_scenes=2, label_downsample=4, batch_size=2),
        train=TrainConfig(
            steps=30, max_lr=5e-3, pct_start=0.1, loss_weights="camera_semantickitti", eval_every=30,
            checkpoint_every=30, log_every=5, seed=0, clip_norm=CAMERA_CLIP_NORM,
        ),
    )  # fmt: skip


def _voxdet_c_semantickitti(model: VoxDetCameraConfig = _CAMERA_MODEL, name: str = "voxdet_c_semantickitti"):
    # 2 GPUs x 2 samples, 25k steps, lr 3e-4 (spec §7); the released loss weights and car filter
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(batch_size=4, worker_count=4),
        train=TrainConfig(
            steps=25_000, max_lr=3e-4, loss_weights="camera_semantickitti", eval_every=958, checkpoint_every=958,
            seed=42, clip_norm=CAMERA_CLIP_NORM,
        ),
    )  # fmt: skip


def _voxdet_c_kitti360(model: VoxDetCameraConfig = _CAMERA_KITTI360_MODEL, name: str = "voxdet_c_kitti360"):
    # 4 per GPU, 27k steps, lr 2e-4, loss weights CE 4 / sem 4 / geo 4 / reg 1 / aux 0.2, no car filter (spec §2.8)
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(batch_size=4, worker_count=4, dataset="kitti360", train_split="train", val_split="test"),
        train=TrainConfig(
            steps=27_000, max_lr=2e-4, loss_weights="camera_kitti360", gt_refine=False, eval_every=530,
            checkpoint_every=530, seed=42, clip_norm=CAMERA_CLIP_NORM,
        ),
    )  # fmt: skip


def _tiny_camera_synthetic(model: VoxDetCameraConfig = _TINY_CAMERA_MODEL, name: str = "tiny_camera_synthetic"):
    # the README's camera job: fits 10 minutes on a 2-core CPU including scene rendering and compilation (quiet:
    # 9 min 19 s; ~3.5 min of generation, compiles and the start report, then 1.58 steps/s; 600 steps: 10 min 17 s)
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(num_train_scenes=32, num_val_scenes=6, label_downsample=4, batch_size=2),
        train=TrainConfig(
            steps=500, max_lr=5e-3, pct_start=0.1, loss_weights="camera_semantickitti", eval_every=250,
            checkpoint_every=250, log_every=10, seed=0, clip_norm=CAMERA_CLIP_NORM,
        ),
    )  # fmt: skip


# The depth pretraining (spec §7; configs/depth_pretrain.py): the released camera front end with drop path 0.0 and
# the seg head (128, 64, 32) -> 20 classes; 40,653,794 parameters (img_backbone 23,527,264 + img_neck 4,916,224 +
# depth_net 12,102,702 + plugin_head 107,604). Its tiny variant is the front end of tiny_camera_synthetic, so its
# checkpoint initialises that preset (voxdet_jax.porting.init_from).
_DEPTH_PRETRAIN_MODEL = DepthPretrainConfig.from_camera(_CAMERA_MODEL)
_TINY_DEPTH_PRETRAIN_MODEL = DepthPretrainConfig.from_camera(_TINY_CAMERA_MODEL, seg_channels=(16, 16, 8))


def _depth_pretrain(model: DepthPretrainConfig = _DEPTH_PRETRAIN_MODEL, name: str = "depth_pretrain"):
    # batch 8, 50k steps, AdamW lr 3e-4 wd 0.01, OneCycleLR (total_steps = steps + 10, pct_start 0.05, cos); no
    # gradient clipping (the config sets none); the released seed
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(batch_size=8, worker_count=8),
        train=TrainConfig(steps=50_000, max_lr=3e-4, eval_every=5_000, checkpoint_every=5_000, seed=42),
    )


def _tiny_depth_pretrain_synthetic(
    model: DepthPretrainConfig = _TINY_DEPTH_PRETRAIN_MODEL, name: str = "tiny_depth_pretrain_synthetic"
):
    # the synthetic camera scenes of tiny_camera_synthetic, batch 2. A batch-2 train step of this front end cost
    # 3.0 s on the shared 2-core CPU (depth_agg_channels=8, "xla" 3-D convs; 5.4 s at 32 channels; compile ~40 s)
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(num_train_scenes=32, num_val_scenes=6, label_downsample=4, batch_size=2),
        train=TrainConfig(
            steps=120, max_lr=1e-3, pct_start=0.1, eval_every=60, checkpoint_every=60, log_every=10, seed=0
        ),
    )


def _voxdet_l_semantickitti(model: VoxDetLiDARConfig = _RELEASED_MODEL, name: str = "voxdet_l_semantickitti"):
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(batch_size=4, max_points=130_000, worker_count=4),
        train=TrainConfig(steps=25_000, max_lr=3e-4, eval_every=958, checkpoint_every=958, seed=42),
    )


def _tiny_synthetic(model: VoxDetLiDARConfig = _TINY_MODEL, name: str = "tiny_synthetic"):
    # fits 10 minutes on a 2-core CPU including scene generation and compilation (main_job_recipe.md)
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(num_train_scenes=64, num_val_scenes=8, label_downsample=4, max_points=16_384, batch_size=1),
        train=TrainConfig(
            steps=1500, max_lr=8e-3, pct_start=0.1, eval_every=250, checkpoint_every=750, log_every=10, seed=0
        ),
    )


def _synthetic_study(model: VoxDetLiDARConfig = _STUDY_MODEL, name: str = "synthetic_study"):
    # 64x64x8 labels (the synthetic 256x256x32 scenes downsampled 4x), 1000 batch-1 steps at the main job's
    # max lr 8e-3 (at 3e-3 and 800 steps the classes appeared late and seeds differed by up to 9 mIoU points):
    # ~5 min per run on one core, two runs side by side on the 2-core CPU (experiments/_study.py)
    return ExperimentConfig(
        name=name,
        model=model,
        data=DataConfig(num_train_scenes=32, num_val_scenes=8, label_downsample=4, max_points=8192, batch_size=1),
        train=TrainConfig(
            steps=1000, max_lr=8e-3, pct_start=0.1, eval_every=250, checkpoint_every=1000, log_every=20, seed=0
        ),
    )


def _rows(prefix: str, make: Callable, base: VoxDetLiDARConfig) -> dict[str, Callable[[], ExperimentConfig]]:
    return {
        f"{prefix}_{row}": (lambda ov=ov, n=f"{prefix}_{row}": make(base.replace(**ov), n))
        for row, ov in ABLATION_ROWS.items()
    }


PRESETS: dict[str, Callable[[], ExperimentConfig]] = {
    "voxdet_l_semantickitti": _voxdet_l_semantickitti,
    "tiny_synthetic": _tiny_synthetic,
    **_rows("tiny_ablation", _tiny_synthetic, _TINY_MODEL),
    "synthetic_study": _synthetic_study,
    **_rows("synthetic_study", _synthetic_study, _STUDY_MODEL),
    "voxdet_c_semantickitti": _voxdet_c_semantickitti,
    "voxdet_c_kitti360": _voxdet_c_kitti360,
    "tiny_camera_synthetic": _tiny_camera_synthetic,
    "tiny_camera_smoke": _tiny_camera_smoke,
    "depth_pretrain": _depth_pretrain,
    "tiny_depth_pretrain_synthetic": _tiny_depth_pretrain_synthetic,
}


def preset_names() -> list[str]:
    """Every preset name, sorted."""
    return sorted(PRESETS)


def get_experiment(name: str) -> ExperimentConfig:
    """The named preset; ``ValueError`` listing the valid names for an unknown one."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(preset_names())}")
    return PRESETS[name]()


def get_model_config(name: str) -> VoxDetLiDARConfig | VoxDetCameraConfig | DepthPretrainConfig:
    """The model config of the named preset (``get_experiment(name).model``)."""
    return get_experiment(name).model
