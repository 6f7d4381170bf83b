"""Label cache: equals the decoded targets, validated on open and against a frame list, atomic, picklable."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from voxdet_jax.data import cache as C
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.lidar import downsample_labels

SMALL = (8, 8, 4)


def _tree(root, frames=(0, 5, 10)):
    layout = sk.SemanticKittiLayout(root, grid_shape=SMALL)
    rng = np.random.default_rng(0)
    for f in frames:
        raw = rng.choice(np.array([0, 10, 40, 50, 1], np.uint16), size=SMALL)
        layout.write_frame("08", f, raw_label=raw, invalid=(rng.random(SMALL) < 0.2), occupancy=raw > 0)
    return layout


def test_cache_matches_targets_and_reopens(tmp_path):
    layout = _tree(tmp_path / "ds")
    frames = layout.frame_list("val")
    cache = C.build_label_cache(layout, tmp_path / "cache", frames)
    assert len(cache) == 3 and cache.shape == SMALL and cache.array.dtype == np.uint8
    for i, (s, f) in enumerate(frames):
        np.testing.assert_array_equal(cache[i], layout.load_target(s, f))
    np.testing.assert_array_equal(cache.get("08", "000005"), layout.load_target("08", 5))
    again = C.open_or_build_label_cache(layout, tmp_path / "cache", frames)
    np.testing.assert_array_equal(again.array, cache.array)
    # picklable for grain workers; the memmap is reopened lazily
    clone = pickle.loads(pickle.dumps(cache))
    np.testing.assert_array_equal(clone[2], cache[2])
    with pytest.raises(KeyError, match="000015"):
        cache.index_of("08", "000015")


def test_downsampled_cache(tmp_path):
    layout = _tree(tmp_path / "ds")
    frames = layout.frame_list("val")
    cache = C.build_label_cache(layout, tmp_path / "c2", frames, downsample=2)
    assert cache.shape == (4, 4, 2)
    np.testing.assert_array_equal(cache[1], downsample_labels(layout.load_target("08", 5), 2))
    with pytest.raises(ValueError, match="downsample 2 != expected 1"):
        C.open_or_build_label_cache(layout, tmp_path / "c2", frames, downsample=1)


def test_stale_and_corrupt_caches(tmp_path):
    layout = _tree(tmp_path / "ds")
    frames = layout.frame_list("val")
    C.build_label_cache(layout, tmp_path / "cache", frames[:2])
    with pytest.raises(ValueError, match=r"frame list differs.*000010"):
        C.open_or_build_label_cache(layout, tmp_path / "cache", frames)
    rebuilt = C.open_or_build_label_cache(layout, tmp_path / "cache", frames, rebuild_if_stale=True)
    assert len(rebuilt) == 3
    with pytest.raises(FileExistsError):
        C.build_label_cache(layout, tmp_path / "cache", frames)
    # truncated array
    arr = tmp_path / "cache" / "labels.npy"
    arr.write_bytes(arr.read_bytes()[:-10])
    with pytest.raises(ValueError, match=r"labels\.npy"):
        C.LabelCache(tmp_path / "cache")
    # index that disagrees with the array
    C.build_label_cache(layout, tmp_path / "cache", frames, overwrite=True)
    idx = json.loads((tmp_path / "cache" / "index.json").read_text())
    idx["frames"].append(["08", "000015"])
    (tmp_path / "cache" / "index.json").write_text(json.dumps(idx))
    with pytest.raises(ValueError, match=r"expected uint8 \(4, 8, 8, 4\)"):
        C.LabelCache(tmp_path / "cache")
    with pytest.raises(FileNotFoundError, match="index.json"):
        C.LabelCache(tmp_path / "nothing")


def test_failed_build_leaves_nothing(tmp_path):
    layout = _tree(tmp_path / "ds")
    frames = layout.frame_list("val") + [("08", "000099")]  # missing files
    with pytest.raises(FileNotFoundError, match="000099.label"):
        C.build_label_cache(layout, tmp_path / "cache", frames)
    assert not (tmp_path / "cache").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".cache")]
