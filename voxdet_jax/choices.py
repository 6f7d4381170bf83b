"""The allowed values of every named option, one tuple each, and the one check that enforces them.

Imports nothing (no JAX): configs validate against these before any heavy import, and ops, nn, losses and the
CLI check their arguments with :func:`check_choice` against the same tuples. Spec sections: §10 for the two
fidelities (``official`` / ``paper``), §4.8 for the ablation's SVE modes.
"""

from __future__ import annotations

__all__ = [
    "CHECKPOINT_WHICH",
    "CONV_IMPLS",
    "DATASETS",
    "DTYPES",
    "FIDELITIES",
    "INSTANCE_METHODS",
    "LABEL_DOWNSAMPLES",
    "LOSS_WEIGHT_PRESETS",
    "NONFINITE_POINTS",
    "PARKING",
    "SAMPLERS",
    "SVE_MODES",
    "VOXNT_TARGETS",
    "check_choice",
]

# 3-D convolution implementations (voxdet_jax.ops.conv): XLA's native conv, 2-D convs with depth folded into
# the batch, Winograd along z. Same numbers up to float32 rounding.
CONV_IMPLS = ("xla", "fold", "winograd")
# compute dtypes (parameters stay float32)
DTYPES = ("float32", "bfloat16")
# the released code vs the paper, where they differ (spec §10)
FIDELITIES = ("official", "paper")
# offset-guided aggregation sampling (spec §10): the released generate_grid + grid_sample, or the paper's
SAMPLERS = FIDELITIES
# occupancy-encoder neck of the ablation table (spec §4.8): decoupled cls/reg FPN branches with TPV modules in
# both (released), one shared branch, TPV on one branch only, or a plain FPN
SVE_MODES = ("decoupled", "shared", "reg", "cls", "none")
# loss-weight presets (spec §5)
LOSS_WEIGHT_PRESETS = ("lidar_semantickitti", "camera_semantickitti", "camera_kitti360")
# label grid factors below the dataset's grid (1 = the dataset's own)
LABEL_DOWNSAMPLES = (1, 2, 4)
# what to do with a point of a velodyne file whose x, y, z or remission is NaN or infinite: drop it (counted, with
# a warning naming the file) or refuse the file
NONFINITE_POINTS = ("drop", "error")
# how the synthetic street parks its vehicles (data.synthetic_parking): spaced apart, or cars bumper to bumper in rows
PARKING = ("spaced", "rows")
# the datasets a training run reads (data.dataset): class table, layout and evaluation
DATASETS = ("semantickitti", "kitti360")
# the train step's VoxNT regression targets (train.voxnt_target): the released run lengths (a run ends where the
# class changes) or the instance-aware ones of issue 21 (it also ends where the instance id changes; needs the
# data's instance ids, voxdet_jax.ops.voxnt.instance_run_lengths)
VOXNT_TARGETS = ("released", "instance")
# which checkpoint of a work directory to restore
CHECKPOINT_WHICH = ("best", "latest")
# how `voxdet-jax instances` groups thing voxels: the offset field, or connected components (the baseline)
INSTANCE_METHODS = ("offsets", "components")


def check_choice(name: str, value, allowed: tuple) -> None:
    """Raise ``ValueError("{name} must be one of {allowed}, got {value!r}")`` unless ``value in allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
