"""Flax NNX modules that own parameters and call :mod:`voxdet_jax.ops`.

Attribute names follow the official torch module tree so the converter in :mod:`voxdet_jax.porting` is a
table of renames and transposes.
"""
