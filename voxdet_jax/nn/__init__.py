"""Flax NNX modules that own parameters and call :mod:`voxdet_jax.ops`.

Attribute names follow the official torch module tree so the converter in :mod:`voxdet_jax.porting` is a
table of renames and transposes. The settings every block shares (conv implementation, GroupNorm groups, remat,
compute dtype) come in one :class:`voxdet_jax.nn.options.BuildOptions` (``options=``).
"""
