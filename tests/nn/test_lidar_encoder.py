"""LidarEncoder: parity with the official fixture (eval: running stats + point gradients; train: batch stats over
the points + running-stat update), padded batches > 1 with a validity mask, scatter-max against NumPy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.lidar_encoder import LidarEncoder, scatter_max_dense
from voxdet_jax.porting.torch_state import export_torch_state_dict, load_torch_state_dict, state_dict_from_fixture


def _c2t(a):
    return np.transpose(np.asarray(a), (0, 4, 1, 2, 3))


def _encoder(fx):
    kw = fx["meta"]["kwargs"]
    m = LidarEncoder(kw["grid_size"], kw["in_channels"], kw["out_channels"], rngs=nnx.Rngs(0))
    load_torch_state_dict(m, state_dict_from_fixture(fx))
    return m


def test_released_param_count():
    assert count_params(LidarEncoder((128, 128, 16), 6, 128, rngs=nnx.Rngs(0))) == 75_596


def test_scatter_max_dense_numpy():
    rng = np.random.default_rng(0)
    b, p, c, g = 2, 50, 3, (4, 3, 2)
    f = rng.normal(size=(b, p, c)).astype(np.float32) - 1.0  # mostly negative: maxima stay negative
    gi = np.stack([rng.integers(0, s, size=(b, p)) for s in g], -1).astype(np.int32)
    gi[0, 0] = (4, 0, 0)  # outside: dropped
    mask = rng.random((b, p)) < 0.8
    want = np.zeros((b, *g, c), np.float32)
    seen = np.zeros((b, *g), bool)
    for i in range(b):
        for j in range(p):
            if not mask[i, j] or gi[i, j, 0] >= 4:
                continue
            idx = (i, *gi[i, j])
            want[idx] = f[i, j] if not seen[idx] else np.maximum(want[idx], f[i, j])
            seen[idx] = True
    got = jax.jit(scatter_max_dense, static_argnums=3)(jnp.asarray(f), jnp.asarray(gi), jnp.asarray(mask), g)
    np.testing.assert_array_equal(np.asarray(got), want)
    assert (want[seen] < 0).any()


def test_parity_official_eval_and_grad(official):
    fx = official("lidar_encoder")
    m = _encoder(fx)
    m.eval()
    pts = jnp.asarray(fx["in/points"][0])  # (1, P, 6)
    gi = jnp.asarray(fx["in/grid_ind"][None])  # (1, P, 3)
    with jax.default_matmul_precision("highest"):
        dense = m(pts, gi)
        gp = jax.grad(lambda p: jnp.sum(m(p, gi)))(pts)
    want = fx["out/dense_eval"]
    np.testing.assert_allclose(_c2t(dense), want, rtol=1e-4, atol=1e-5)
    occupied = np.any(want != 0, axis=1)
    assert (want.transpose(0, 2, 3, 4, 1)[occupied] < 0).any(), "fixture should hold negative cell maxima"
    np.testing.assert_allclose(np.asarray(gp)[None], fx["grad_eval/points"], rtol=1e-4, atol=1e-5)


def test_parity_official_train(official):
    fx = official("lidar_encoder")
    m = _encoder(fx)
    m.train()
    pts = jnp.asarray(fx["in/points"][0])
    gi = jnp.asarray(fx["in/grid_ind"][None])
    # pad with junk points that the mask must exclude from the BN statistics and from the max
    pad = 37
    pts_p = jnp.concatenate([pts, 50.0 + jnp.ones((1, pad, 6))], axis=1)
    gi_p = jnp.concatenate([gi, jnp.zeros((1, pad, 3), jnp.int32)], axis=1)
    mask = jnp.arange(pts_p.shape[1])[None] < pts.shape[1]
    with jax.default_matmul_precision("highest"):
        dense = m(pts_p, gi_p, mask)
    np.testing.assert_allclose(_c2t(dense), fx["out/dense_train"], rtol=1e-4, atol=1e-4)
    after = export_torch_state_dict(m)
    keys = [k for k in fx if k.startswith("sd_after_train/")]
    assert len(keys) == 8
    for k in keys:
        np.testing.assert_allclose(after[k.split("/", 1)[1]], fx[k], rtol=1e-4, atol=1e-5, err_msg=k)


def test_batch2_padded_matches_single(official):
    """Eval mode: each sample of a padded batch equals that sample run alone (batch 1, no padding)."""
    fx = official("lidar_encoder")
    m = _encoder(fx)
    m.eval()
    pts = np.asarray(fx["in/points"][0, 0])
    gi = np.asarray(fx["in/grid_ind"])
    a, b = 300, 170
    pts2 = np.zeros((2, a, 6), np.float32)
    gi2 = np.zeros((2, a, 3), np.int32)
    mask = np.zeros((2, a), bool)
    pts2[0], gi2[0], mask[0] = pts, gi, True
    pts2[1, :b], gi2[1, :b], mask[1, :b] = pts[::-1][:b], gi[::-1][:b], True
    pts2[1, b:] = 99.0  # padding junk
    with jax.default_matmul_precision("highest"):
        out = jax.jit(m.__call__)(jnp.asarray(pts2), jnp.asarray(gi2), jnp.asarray(mask))
        s0 = m(jnp.asarray(pts[None]), jnp.asarray(gi[None]))
        s1 = m(jnp.asarray(pts[::-1][:b][None]), jnp.asarray(gi[::-1][:b][None]))
    np.testing.assert_allclose(out[0], s0[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out[1], s1[0], rtol=1e-6, atol=1e-6)
    assert not np.allclose(out[0], out[1])


def test_errors():
    m = LidarEncoder((4, 4, 2), 6, 8, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="points"):
        m(jnp.zeros((1, 5, 4)), jnp.zeros((1, 5, 3), jnp.int32))
    with pytest.raises(ValueError, match="grid_ind"):
        m(jnp.zeros((1, 5, 6)), jnp.zeros((1, 4, 3), jnp.int32))
    with pytest.raises(ValueError, match="integer"):
        m(jnp.zeros((1, 5, 6)), jnp.zeros((1, 5, 3)))
    with pytest.raises(ValueError, match="point_mask"):
        m(jnp.zeros((1, 5, 6)), jnp.zeros((1, 5, 3), jnp.int32), jnp.ones((1, 4), bool))
