"""The one NumPy reference of VoxNT run lengths: a port of the released sequential loop (tests and benchmarks only).

Production computes VoxNT on device (:func:`voxdet_jax.ops.voxnt.run_lengths`, inside the train step); this
module is what ``tests/ops/test_voxnt.py`` and ``experiments/bench_voxnt.py`` compare it with.
"""

from __future__ import annotations

import numpy as np


def sequential_run_lengths(labels) -> np.ndarray:
    """Slow NumPy port of ``compute_all_direction_distances`` (the released loop), channel-last.

    ``R[L-1] = 1``; ``R[i] = R[i+1] + 1 if label[i] == label[i+1] else 1`` for ``i = L-2 .. 0`` (one sliced step
    at a time, vectorised over the other axes); the ``-`` direction is the same on the flipped axis, flipped back.

    Args:
      labels: ``(B, X, Y, Z)`` integer array.

    Returns:
      ``(B, X, Y, Z, 6)`` int32, channels ``(x+, x-, y+, y-, z+, z-)``, same semantics as
      :func:`voxdet_jax.ops.voxnt.run_lengths` (channel-first ``(B, 6, X, Y, Z)`` in the released code).
    """
    labels = np.asarray(labels)
    if labels.ndim != 4:
        raise ValueError(f"labels: expected (B, X, Y, Z), got shape {labels.shape}")
    out = np.empty(labels.shape + (6,), np.int32)
    for c, axis in enumerate((1, 2, 3)):
        for sign in (0, 1):
            lab = np.moveaxis(np.flip(labels, axis) if sign else labels, axis, -1)
            run = np.ones(lab.shape, np.int32)
            for i in range(lab.shape[-1] - 2, -1, -1):
                run[..., i] = np.where(lab[..., i] == lab[..., i + 1], run[..., i + 1] + 1, 1)
            run = np.moveaxis(run, -1, axis)
            out[..., 2 * c + sign] = np.flip(run, axis) if sign else run
    return out
