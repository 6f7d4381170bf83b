"""The stereo depth one-hot (official ``GeometryDepth_Net.get_downsampled_gt_depth``) against the official fixture
``torch_official_camera/depth_net.npz`` (sub-case ``stereo/``: the hand-set patch minima, exact) and a NumPy loop."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture

from voxdet_jax.ops.depth import depth_bins, downsampled_depth_one_hot, downsampled_depth_values


def _stereo_fixture() -> dict[str, np.ndarray]:
    """conftest's ``load_fixture`` (skip / CI-fail rule) for ``torch_official_camera/`` next to the LiDAR fixtures."""
    return load_fixture("../torch_official_camera/depth_net")


def _loop_reference(depth: np.ndarray, downsample: int, dbound) -> np.ndarray:
    """Patch by patch, as the released code reads (float32 arithmetic)."""
    start, _, step = dbound
    d = depth_bins(dbound)
    b, h, w = depth.shape
    out = np.zeros((b, h // downsample, w // downsample, d), np.float32)
    for n in range(b):
        for i in range(h // downsample):
            for j in range(w // downsample):
                patch = depth[n, i * downsample : (i + 1) * downsample, j * downsample : (j + 1) * downsample]
                nz = patch[patch != 0]
                m = np.float32(nz.min()) if nz.size else np.float32(1e5)
                t = (m - np.float32(start - step / 2)) / np.float32(step)
                if 0 <= t < d + 1 and int(t) >= 1:
                    out[n, i, j, int(t) - 1] = 1
    return out


def test_official_fixture_exact():
    fx = _stereo_fixture()
    depth = jnp.asarray(fx["stereo/in/stereo_depth"][:, 0])
    t = jax.jit(downsampled_depth_values)(depth)
    np.testing.assert_array_equal(np.asarray(t), fx["stereo/out/gt_depths_vals_D112"])
    one_hot = jax.jit(downsampled_depth_one_hot)(depth)
    assert one_hot.shape == (2, 8, 12, 112) and one_hot.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(one_hot).reshape(-1, 112), fx["stereo/out/one_hot_D112"])
    # the encoder sub-case's input: the same rule with dbound (2, 58, 7), D = 8
    d8 = jax.jit(functools.partial(downsampled_depth_one_hot, dbound=(2.0, 58.0, 7.0)))(depth)
    np.testing.assert_array_equal(np.moveaxis(np.asarray(d8), -1, 1), fx["stereo/in/volume_D8"])
    np.testing.assert_array_equal(np.asarray(one_hot), _loop_reference(np.asarray(depth), 8, (2.0, 58.0, 0.5)))


def test_bin_edges():
    """One value per 2x2 patch: the rule's edges (2.25 -> bin 0, < 2.25 and >= 58.25 -> no bin)."""
    vals = np.array([2.25, 2.2499, 2.75, 57.75, 58.2499, 58.25, 1.0, 0.0], np.float32)
    depth = np.zeros((1, 2, 2 * len(vals)), np.float32)
    depth[0, 1, 1::2] = vals  # one non-zero pixel per patch (the zeros must be ignored by the minimum)
    depth[0, 0, 0] = 3.0  # and a larger depth in the first patch: the minimum wins
    one_hot = np.asarray(jax.jit(functools.partial(downsampled_depth_one_hot, downsample=2))(depth))
    bins = [int(np.argmax(r)) if r.any() else None for r in one_hot[0, 0]]
    assert bins == [0, None, 1, 111, 111, None, None, None]
    np.testing.assert_array_equal(one_hot, _loop_reference(depth, 2, (2.0, 58.0, 0.5)))
    assert depth_bins((2.0, 58.0, 0.5)) == 112 and depth_bins((2.0, 58.0, 7.0)) == 8


def test_batch_and_random():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.0, 70.0, (3, 16, 24)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    depth[1, :8, :8] = 0.0
    got = np.asarray(jax.jit(jax.vmap(lambda d: downsampled_depth_one_hot(d[None])[0]))(depth))
    np.testing.assert_array_equal(got, _loop_reference(depth, 8, (2.0, 58.0, 0.5)))
    assert not got[1, 0, 0].any()


def test_bad_input():
    with pytest.raises(ValueError, match="depth must have H and W that are multiples of downsample=8"):
        downsampled_depth_one_hot(jnp.zeros((1, 60, 96)))
    with pytest.raises(ValueError, match=r"depth must have shape \(B, H, W\)"):
        downsampled_depth_one_hot(jnp.zeros((1, 1, 64, 96)))
    with pytest.raises(ValueError, match="floating-point"):
        downsampled_depth_values(jnp.zeros((1, 8, 8), jnp.int32))
    with pytest.raises(ValueError, match="dbound"):
        downsampled_depth_one_hot(jnp.zeros((1, 8, 8)), dbound=(2.0, 58.0))
    with pytest.raises(ValueError, match="downsample"):
        downsampled_depth_one_hot(jnp.zeros((1, 8, 8)), downsample=0)
