"""``BuildOptions``: the build settings every block shares, in one frozen value passed down the module tree.

Block-specific arguments (channels, strides, the head's sampler, ...) stay explicit; what every block needs --
the 3-D conv implementation, the GroupNorm groups, rematerialisation and the compute dtype -- travels as one
:class:`BuildOptions`. Each value is checked once, here, against :mod:`voxdet_jax.choices`.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

import jax.numpy as jnp

from voxdet_jax.choices import CONV_IMPLS, DTYPES, check_choice

__all__ = ["BuildOptions"]


@dataclass(frozen=True)
class BuildOptions:
    """Build settings shared by every block of a model (hashable: modules keep it as a static attribute).

    Fields:
      conv_impl: 3-D conv implementation, one of ``CONV_IMPLS`` (``"xla"``, ``"fold"``, ``"winograd"``; the same
        numbers up to float32 rounding, see :func:`voxdet_jax.ops.conv.conv`).
      num_groups: GroupNorm groups (released 32; torch ``norm_cfg=dict(type="GN", num_groups=...)``).
      remat: recompute activations in the backward pass (:func:`voxdet_jax.nn.layers.remat_call`, the official
        ``with_cp``): per residual block, TPV module and FPN conv, aggregation layer and head conv branch. Same
        numbers, less memory.
      dtype: compute dtype, one of ``DTYPES`` (parameters stay float32); :attr:`jnp_dtype` is the JAX dtype.
    """

    conv_impl: str = "xla"
    num_groups: int = 32
    remat: bool = False
    dtype: str = "float32"

    def __post_init__(self):
        check_choice("conv_impl", self.conv_impl, CONV_IMPLS)
        check_choice("dtype", self.dtype, DTYPES)
        if (
            isinstance(self.num_groups, bool)
            or not isinstance(self.num_groups, numbers.Integral)
            or self.num_groups < 1
        ):
            raise ValueError(f"num_groups must be a positive int, got {self.num_groups!r}")
        object.__setattr__(self, "num_groups", int(self.num_groups))  # frozen: normalise a NumPy int in place
        if not isinstance(self.remat, bool):
            raise ValueError(f"remat must be a bool, got {self.remat!r}")

    @property
    def jnp_dtype(self) -> jnp.dtype:
        """The compute dtype as a JAX dtype (``jnp.float32`` / ``jnp.bfloat16``)."""
        return jnp.dtype(self.dtype)

    @classmethod
    def from_config(cls, config) -> BuildOptions:
        """The options of a model config: its ``conv_impl``, ``num_groups``, ``remat`` and ``dtype`` fields."""
        return cls(conv_impl=config.conv_impl, num_groups=config.num_groups, remat=config.remat, dtype=config.dtype)

    def replace(self, **overrides) -> BuildOptions:
        """A copy with ``overrides`` applied (validated again)."""
        return dataclasses.replace(self, **overrides)
