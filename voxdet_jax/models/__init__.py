"""Whole networks assembled from :mod:`voxdet_jax.nn` blocks, and their named presets."""
