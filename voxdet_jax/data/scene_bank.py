"""Synthetic scenes generated once per process, up front and in parallel, and a picklable grain source over them.

:func:`synthetic_scenes` generates ``count`` scenes (seeds ``seed .. seed + count - 1``) in spawned worker
processes when it pays and keeps them for the process (thread-safe: a lock, so grain's read threads never
generate a scene twice). :class:`SceneList` (``index -> {"labels", "points", ...}``, for
:class:`voxdet_jax.data.pipeline.GeneratorSource`) holds the generated arrays: grain workers receive them
pickled and never generate. Imports no JAX (the spawned generators stay light).

Generators: :func:`generate` (LiDAR: ``(labels, points)``), :func:`generate_with_instances` (the same plus the
ground-truth ``instances``, for the instance-aware VoxNT target) and :func:`generate_camera` (the camera benchmark:
a dict with the LiDAR fields, the per-point labels and the raw camera frame of
:func:`voxdet_jax.data.synthetic_camera.render_camera`).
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

Scene = tuple[np.ndarray, np.ndarray] | dict[str, np.ndarray]
"""``(labels (X, Y, Z) uint8, points (N, 4) float32)``, or a dict of named arrays (``"labels"`` among them)."""


def generate(seed: int, grid: tuple[int, int, int]) -> Scene:
    """One scene of :func:`voxdet_jax.data.synthetic.generate_scene` on a ``grid`` of 0.2 m voxels."""
    from voxdet_jax.data.synthetic import generate_scene

    s = generate_scene(seed, grid_shape=grid)
    return s.labels, s.points


def generate_with_instances(seed: int, grid: tuple[int, int, int]) -> dict:
    """:func:`generate`'s scene with its ground-truth instance ids: ``{"labels": (X, Y, Z) uint8, "points": (N, 4)
    float32, "instances": (X, Y, Z) int32}``, the ids of :func:`voxdet_jax.data.synthetic.frame_instances` (what
    ``write_sequences`` stores in ``voxels/*.inst`` for the same scene seed). A generator of its own, so that
    :func:`generate`'s scenes, their repr and saved iterator states stay as they were."""
    from voxdet_jax.data.synthetic import frame_instances, generate_scene

    s = generate_scene(seed, grid_shape=grid)
    return {"labels": s.labels, "points": s.points, "instances": frame_instances(s)}


def generate_camera(seed: int, grid: tuple[int, int, int], image_size: tuple[int, int] = (1241, 376)) -> dict:
    """One scene of the synthetic camera benchmark: :func:`generate`'s scene and the frame's camera.

    Returns ``{"labels": (X, Y, Z) uint8, "points": (N, 4) float32, "point_labels": (N,) uint8 learning ids,
    "image": (H, W, 3) uint8, "stereo_depth_raw": (H, W) float32, "P2": (4, 4) float64, "Tr": (4, 4) float64}``,
    the raw camera frame of the camera readers (``render_camera`` of ``image_size = (W, H)`` with the scene's own
    rig, :func:`voxdet_jax.data.synthetic_camera.camera_rng`), exactly what ``write_sequences(camera=True)``
    writes for the same scene seed.
    """
    from voxdet_jax.data.synthetic import generate_scene
    from voxdet_jax.data.synthetic_camera import camera_rng, render_camera

    s = generate_scene(seed, grid_shape=grid)
    frame = render_camera(s, image_size=image_size, rng=camera_rng(s.seed))
    return {"labels": s.labels, "points": s.points, "point_labels": s.point_labels,
            **{k: frame[k] for k in ("image", "stereo_depth_raw", "P2", "Tr")}}  # fmt: skip


def generator_name(generator: Callable) -> str:
    """A stable name of a scene generator: a module-level function's name, or ``name(key=value, ...)`` for a
    ``functools.partial`` of one (how a non-default ``image_size`` reaches :func:`generate_camera`)."""
    if isinstance(generator, functools.partial):
        args = [repr(a) for a in generator.args] + [f"{k}={v!r}" for k, v in sorted(generator.keywords.items())]
        return f"{generator_name(generator.func)}({', '.join(args)})"
    return getattr(generator, "__qualname__", None) or repr(generator)


def _generator_key(generator: Callable):
    if isinstance(generator, functools.partial):  # partials compare by identity: key them by what they call
        return (_generator_key(generator.func), generator.args, tuple(sorted(generator.keywords.items())))
    return generator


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
      generator: a picklable module-level function ``(seed, grid) -> (labels, points)`` or ``-> dict`` (a
        ``functools.partial`` of one is fine).

    Generation runs in up to ``min(cpu_count, count, 8)`` spawned processes (JAX in the caller is not fork-safe)
    when ``count >= 4``; concurrent callers with the same arguments wait for one generation.
    """
    if int(count) < 1:
        raise ValueError(f"count: expected >= 1, got {count}")
    key = (int(seed), int(count), tuple(int(g) for g in grid), _generator_key(generator))
    with _LOCK:
        if key not in _SCENES:
            _SCENES[key] = _generate_all(*key[:3], generator, desc)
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
    """Picklable ``index -> dict`` over :func:`synthetic_scenes` (generated when constructed): ``{"labels",
    "points"}`` for a generator of 2-tuples (:func:`generate`), a shallow copy of the scene's dict otherwise
    (:func:`generate_camera`: every field it gives)."""

    def __init__(self, seed: int, count: int, grid: tuple[int, int, int], desc: str = "", *, generator=generate):
        self.seed, self.count, self.grid, self.desc = int(seed), int(count), tuple(grid), desc
        # the LiDAR generator's repr predates the others (saved iterator states hold it): it names no generator
        self.generator = None if generator is generate else generator_name(generator)
        self.scenes = synthetic_scenes(seed, count, self.grid, desc=desc, generator=generator)

    def __call__(self, index: int) -> dict:
        scene = self.scenes[index]
        if isinstance(scene, dict):
            return dict(scene)
        labels, points = scene
        return {"labels": labels, "points": points}

    def __repr__(self) -> str:  # grain checks the source repr when restoring a state: keep it stable
        tail = "" if self.generator is None else f", generator={self.generator}"
        return f"synthetic_scenes(seed={self.seed}, count={self.count}, grid={self.grid}{tail})"
