"""voxdet-jax: VoxDet (NeurIPS 2025) in JAX / Flax NNX.

Layers (dependencies point down only; see ``shared/design.md``):

* ``voxdet_jax.ops``      pure array functions (VoxNT, sampling, deformable conv, TPV, aggregation)
* ``voxdet_jax.nn``       Flax NNX modules that own parameters and call ops
* ``voxdet_jax.configs``  model / experiment configs and the named presets (JAX-free)
* ``voxdet_jax.models``   whole networks, built from their configs
* ``voxdet_jax.losses`` / ``voxdet_jax.metrics``  pure objectives
* ``voxdet_jax.data``     file formats, synthetic scenes, preprocessing, input pipeline (NumPy)
* ``voxdet_jax.train``    pure train/eval steps, sharding, optimiser, checkpoints, the loop
* ``voxdet_jax.porting``  torch state_dict <-> NNX state, parity reports
* ``voxdet_jax.cli``      the ``voxdet-jax`` command
"""

__version__ = "0.1.0"
