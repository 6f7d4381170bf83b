"""Torch <-> channel-last layout transforms of parameters, by the layout names layers declare.

Every parameter-owning layer in :mod:`voxdet_jax.nn` declares ``TORCH_LAYOUT = {torch leaf: (attribute,
layout)}`` with ``layout`` a key of :data:`LAYOUTS`; :mod:`voxdet_jax.porting.torch_state` resolves it here.
Conv weights are ``(k..., I // groups, O)`` here and ``(O, I // groups, k...)`` in torch; linear ``(I, O)`` here,
``(O, I)`` in torch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = [
    "LAYOUTS",
    "channels_last_from_torch",
    "channels_last_to_torch",
    "conv_weight_from_torch",
    "conv_weight_to_torch",
    "conv_transpose_weight_from_torch",
    "conv_transpose_weight_to_torch",
    "layout_transforms",
    "linear_weight_from_torch",
    "linear_weight_to_torch",
]


def conv_weight_from_torch(w: np.ndarray) -> np.ndarray:
    """torch conv weight ``(O, I, k1..kn)`` -> ``(k1..kn, I, O)``."""
    nd = w.ndim - 2
    return np.transpose(w, tuple(range(2, 2 + nd)) + (1, 0))


def conv_weight_to_torch(w: np.ndarray) -> np.ndarray:
    """``(k1..kn, I, O)`` -> torch ``(O, I, k1..kn)``."""
    nd = w.ndim - 2
    return np.transpose(w, (nd + 1, nd) + tuple(range(nd)))


def linear_weight_from_torch(w: np.ndarray) -> np.ndarray:
    """torch Linear weight ``(O, I)`` -> ``(I, O)``."""
    return np.transpose(w)


linear_weight_to_torch = linear_weight_from_torch


def conv_transpose_weight_from_torch(w: np.ndarray) -> np.ndarray:
    """torch transposed-conv weight ``(I, O, k1..kn)`` -> ``(k1..kn, I, O)``."""
    nd = w.ndim - 2
    return np.transpose(w, tuple(range(2, 2 + nd)) + (0, 1))


def conv_transpose_weight_to_torch(w: np.ndarray) -> np.ndarray:
    """``(k1..kn, I, O)`` -> torch ``(I, O, k1..kn)``."""
    nd = w.ndim - 2
    return np.transpose(w, (nd, nd + 1) + tuple(range(nd)))


def _identity(w: np.ndarray) -> np.ndarray:
    return w


def channels_last_from_torch(a: np.ndarray) -> np.ndarray:
    """A torch ``(N, C, *spatial)`` buffer (e.g. an image grid) -> ``(N, *spatial, C)``."""
    return np.moveaxis(a, 1, -1)


def channels_last_to_torch(a: np.ndarray) -> np.ndarray:
    """``(N, *spatial, C)`` -> torch ``(N, C, *spatial)``."""
    return np.moveaxis(a, -1, 1)


LAYOUTS: dict[str, tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]] = {
    "identity": (_identity, _identity),
    "conv": (conv_weight_from_torch, conv_weight_to_torch),
    "linear": (linear_weight_from_torch, linear_weight_to_torch),
    "conv_transpose": (conv_transpose_weight_from_torch, conv_transpose_weight_to_torch),
    "channels_last": (channels_last_from_torch, channels_last_to_torch),
}
"""layout name -> ``(from_torch, to_torch)``."""


def layout_transforms(layout: str) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """``(from_torch, to_torch)`` of a declared layout name; ``ValueError`` for an unknown one."""
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"layout must be one of {tuple(LAYOUTS)}, got {layout!r}") from None
