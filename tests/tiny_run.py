"""The tiny LiDAR training run the training tests share (``--set`` overrides of the ``tiny_synthetic`` preset)."""

# 32x32x16 labels (64x64x32 synthetic files downsampled 2x), 8 channels: compiles and runs in seconds.
TINY = [
    "model.label_shape=(32,32,16)",
    "data.label_downsample=2",
    "model.point_cloud_range=(0,-6.4,-2,12.8,6.4,4.4)",
    "model.channels=8",
    "model.num_groups=2",
    "model.head_channels=8",
    "model.num_inst_layer=1",
    "data.num_train_scenes=2",
    "data.num_val_scenes=1",
    "data.max_points=1024",
    "train.log_every=1",
]
