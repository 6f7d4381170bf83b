"""Synthetic scenes are generated once per seed: under a grain pipeline with a worker process and two read
threads, and with concurrent callers in one process."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from voxdet_jax.data import pipeline as P
from voxdet_jax.data import scene_bank

GRID = (16, 16, 8)
PCR = (0.0, -25.6, -2.0, 3.2, -22.4, -0.4)


def _scene(seed: int, grid: tuple[int, int, int]) -> scene_bank.Scene:
    return np.random.default_rng(seed).integers(0, 3, grid).astype(np.uint8), np.zeros((4, 4), np.float32)


def counting_generator(seed: int, grid: tuple[int, int, int]) -> scene_bank.Scene:
    """:func:`_scene`, appending its seed to ``$VOXDET_TEST_GENERATED`` (module level: runs in spawned processes)."""
    with open(os.environ["VOXDET_TEST_GENERATED"], "a") as f:
        f.write(f"{seed}\n")
    return _scene(seed, grid)


@pytest.fixture
def generated(tmp_path, monkeypatch):
    path = tmp_path / "generated.txt"
    path.touch()
    monkeypatch.setenv("VOXDET_TEST_GENERATED", str(path))
    return lambda: sorted(int(s) for s in path.read_text().split())


def test_each_scene_generated_once_under_workers_and_read_threads(generated):
    scenes = scene_bank.SceneList(500, 5, GRID, "train", generator=counting_generator)
    cfg = P.PipelineConfig(batch_size=1, max_points=8, point_cloud_range=PCR, occ_size=GRID, shuffle=True,
                           num_epochs=2, worker_count=1, read_threads=2)  # fmt: skip
    batches = list(P.InputPipeline(P.GeneratorSource(scenes, 5, name=repr(scenes)), cfg))
    assert sorted(int(b["index"][0]) for b in batches) == sorted(list(range(5)) * 2)
    for b in batches:
        np.testing.assert_array_equal(b["labels"][0], _scene(500 + int(b["index"][0]), GRID)[0])
    again = scene_bank.SceneList(500, 5, GRID, "train", generator=counting_generator)  # same process: kept
    assert again.scenes is scenes.scenes
    assert generated() == [500, 501, 502, 503, 504]  # once per seed, although 2 epochs were read by 2 threads


def test_concurrent_callers_share_one_generation(generated):
    results = []
    threads = [
        threading.Thread(
            target=lambda: results.append(scene_bank.synthetic_scenes(700, 3, GRID, generator=counting_generator))
        )
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(r is results[0] for r in results)
    assert generated() == [700, 701, 702]


def test_bad_count():
    with pytest.raises(ValueError, match="count"):
        scene_bank.synthetic_scenes(0, 0, GRID)


def test_generator_with_instances_keeps_the_lidar_repr():
    from voxdet_jax.data.synthetic import frame_instances, generate_scene

    grid = (32, 32, 16)
    plain = scene_bank.SceneList(7, 1, grid, generator=scene_bank.generate)
    inst = scene_bank.SceneList(7, 1, grid, generator=scene_bank.generate_with_instances)
    assert repr(plain) == "synthetic_scenes(seed=7, count=1, grid=(32, 32, 16))"  # what saved states hold
    assert repr(inst) == "synthetic_scenes(seed=7, count=1, grid=(32, 32, 16), generator=generate_with_instances)"
    assert set(plain(0)) == {"labels", "points"} and set(inst(0)) == {"labels", "points", "instances"}
    np.testing.assert_array_equal(inst(0)["labels"], plain(0)["labels"])
    np.testing.assert_array_equal(inst(0)["instances"], frame_instances(generate_scene(7, grid_shape=grid)))
