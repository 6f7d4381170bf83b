"""Synthetic scenes generated once per process, up front and in parallel, and a picklable grain source over them.

:func:`synthetic_scenes` generates ``count`` scenes (seeds ``seed .. seed + count - 1``) in spawned worker
processes when it pays and keeps them for the process (thread-safe: a lock, so grain's read threads never
generate a scene twice). :class:`SceneList` (``index -> {"labels", "points"}``, for
:class:`voxdet_jax.data.pipeline.GeneratorSource`) holds the generated arrays: grain workers receive them
pickled and never generate. Imports no JAX (the spawned generators stay light).
"""

from __future__ import annotations

import concurrent.futures
import functools
import multiprocessing
import os
import threading
from collections.abc import Callable

import numpy as np
from tqdm.auto import tqdm

Scene = tuple[np.ndarray, np.ndarray]
"""``(labels (X, Y, Z) uint8, points (N, 4) float32)``."""


def generate(seed: int, grid: tuple[int, int, int]) -> Scene:
    """One scene of :func:`voxdet_jax.data.synthetic.generate_scene` on a ``grid`` of 0.2 m voxels."""
    from voxdet_jax.data.synthetic import generate_scene

    s = generate_scene(seed, grid_shape=grid)
    return s.labels, s.points


_LOCK = threading.Lock()
_SCENES: dict[tuple, tuple[Scene, ...]] = {}
_MAX_KEPT = 4  # scene sets kept per process (train + val of two configs)


def synthetic_scenes(
    seed: int,
    count: int,
    grid: tuple[int, int, int],
    *,
    desc: str = "",
    generator: Callable[[int, tuple[int, int, int]], Scene] = generate,
) -> tuple[Scene, ...]:
    """The ``count`` scenes ``generator(seed + i, grid)``, generated on the first call in this process.

    Args:
      seed, count: seeds ``seed .. seed + count - 1`` (``count >= 1``).
      grid: ``(X, Y, Z)`` voxel grid.
      desc: what the progress bar calls them (``"train"``, ``"val"``).
      generator: a picklable module-level function ``(seed, grid) -> (labels, points)``.

    Generation runs in up to ``min(cpu_count, count, 8)`` spawned processes (JAX in the caller is not fork-safe)
    when ``count >= 4``; concurrent callers with the same arguments wait for one generation.
    """
    if int(count) < 1:
        raise ValueError(f"count: expected >= 1, got {count}")
    key = (int(seed), int(count), tuple(int(g) for g in grid), generator)
    with _LOCK:
        if key not in _SCENES:
            _SCENES[key] = _generate_all(*key, desc)
            while len(_SCENES) > _MAX_KEPT:
                _SCENES.pop(next(iter(_SCENES)))
        return _SCENES[key]


def _generate_all(seed: int, count: int, grid: tuple[int, int, int], generator, desc: str) -> tuple[Scene, ...]:
    workers = min(os.cpu_count() or 1, count, 8)
    seeds = [seed + i for i in range(count)]
    bar = functools.partial(
        tqdm, total=count, desc=" ".join(["generating", str(count), *([desc] if desc else []), "scenes"]), leave=False
    )
    if workers <= 1 or count < 4:
        return tuple(generator(s, grid) for s in bar(seeds))
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        return tuple(bar(pool.map(generator, seeds, [grid] * count)))


class SceneList:
    """Picklable ``index -> {"labels", "points"}`` over :func:`synthetic_scenes` (generated when constructed)."""

    def __init__(self, seed: int, count: int, grid: tuple[int, int, int], desc: str = "", *, generator=generate):
        self.seed, self.count, self.grid, self.desc = int(seed), int(count), tuple(grid), desc
        self.scenes = synthetic_scenes(seed, count, self.grid, desc=desc, generator=generator)

    def __call__(self, index: int) -> dict:
        labels, points = self.scenes[index]
        return {"labels": labels, "points": points}

    def __repr__(self) -> str:  # grain checks the source repr when restoring a state: keep it stable
        return f"synthetic_scenes(seed={self.seed}, count={self.count}, grid={self.grid})"
