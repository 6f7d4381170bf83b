"""Pure array functions: no parameters, no Flax. Channel-last layouts (see ``shared/design.md``).

* :mod:`voxdet_jax.ops.voxnt`        VoxNT run lengths, offset targets, instance scales, label refinement
* :mod:`voxdet_jax.ops.sampling`     torch-exact ``grid_sample`` and ``interpolate``
* :mod:`voxdet_jax.ops.deform`       deformable conv (torchvision ``deform_conv2d``) by bilinear gather
* :mod:`voxdet_jax.ops.tpv`          TPV softmax projection onto the xy / yz / zx planes and back
* :mod:`voxdet_jax.ops.aggregation`  offset-guided attention over the 6 regressed directions
* :mod:`voxdet_jax.ops.conv`         N-d convolution; folded and Winograd 3-D convs with hand-written VJPs
* :mod:`voxdet_jax.ops.norm`         GroupNorm with a hand-written VJP
* :mod:`voxdet_jax.ops.schedule`     ``after`` / ``materialized``: scheduling helpers for XLA:CPU
* :mod:`voxdet_jax.ops.neighborhood_attention`  NATTEN 2-D neighbourhood attention with relative-position bias
"""
