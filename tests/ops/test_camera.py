"""camera_mlp_input: the official ``get_mlp_input`` vector (``depth_net.npz`` sub-case ``mlp/``, exact), its 3x3
and bda-less branches against a NumPy port of the official code, jit/vmap, and bad shapes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxdet_jax.ops.camera import camera_mlp_channels, camera_mlp_input

# the camera fixtures sit next to the LiDAR ones (conftest's loader, same skip / CI-fail rule)
CAMERA = "../torch_official_camera/"
NAMES = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")


def _official_numpy(rots, trans, intrins, post_rots, post_trans, bda=None):
    rot, tran, intrin, post_rot, post_tran = rots, trans, intrins, post_rots, post_trans
    """Line-by-line NumPy port of ``GeometryDepth_Net.get_mlp_input``."""
    B, N = rot.shape[:2]
    if bda is None:
        bda = np.broadcast_to(np.eye(3, dtype=rot.dtype), (B, 3, 3))
    bda = np.repeat(bda[:, None], N, axis=1)
    cols = [intrin[:, :, 0, 0], intrin[:, :, 1, 1], intrin[:, :, 0, 2], intrin[:, :, 1, 2]]
    if intrin.shape[-1] == 4:
        cols += [intrin[:, :, 0, 3], intrin[:, :, 1, 3], intrin[:, :, 2, 3]]
    cols += [post_rot[:, :, 0, 0], post_rot[:, :, 0, 1], post_tran[:, :, 0]]
    cols += [post_rot[:, :, 1, 0], post_rot[:, :, 1, 1], post_tran[:, :, 1]]
    cols += [bda[:, :, 0, 0], bda[:, :, 0, 1], bda[:, :, 1, 0], bda[:, :, 1, 1], bda[:, :, 2, 2]]
    out = np.stack(cols, axis=-1)
    if intrin.shape[-1] == 4 and bda.shape[-1] == 4:
        out = np.concatenate([out, bda[:, :, :3, -1]], axis=2)
    s2e = np.concatenate([rot, tran.reshape(B, N, 3, 1)], axis=-1).reshape(B, N, -1)
    return np.concatenate([out, s2e], axis=-1)


def _random_cams(rng, B=2, N=3, k=(4, 4), bda=(4, 4)):
    shapes = dict(rots=(B, N, 3, 3), trans=(B, N, 3), intrins=(B, N, *k), post_rots=(B, N, 3, 3), post_trans=(B, N, 3))
    cams = {n: rng.normal(size=s).astype(np.float32) for n, s in shapes.items()}
    cams["bda"] = None if bda is None else rng.normal(size=(B, *bda)).astype(np.float32)
    return cams


def test_official_fixture_exact(official):
    fx = official(CAMERA + "depth_net")
    cams = {n: fx[f"mlp/in/cam/{n}"] for n in NAMES}
    got = np.asarray(camera_mlp_input(**cams))
    want = fx["mlp/out/mlp_input"]
    assert got.shape == want.shape == (2, 1, 33)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(_official_numpy(**cams), want)  # the port the other branches are checked with


@pytest.mark.parametrize("k, bda, channels", [((4, 4), (4, 4), 33), ((3, 4), (3, 3), 30), ((3, 3), (4, 4), 27)])
def test_branches_against_official_port(k, bda, channels):
    cams = _random_cams(np.random.default_rng(0), k=k, bda=bda)
    got = np.asarray(camera_mlp_input(**cams))
    assert got.shape == (2, 3, channels) == (2, 3, camera_mlp_channels(k[-1], bda[-1]))
    np.testing.assert_array_equal(got, _official_numpy(**cams))


def test_bda_none_is_identity_and_jit_vmap():
    cams = _random_cams(np.random.default_rng(1), bda=None)
    got = camera_mlp_input(**cams)
    np.testing.assert_array_equal(np.asarray(got), _official_numpy(**cams))
    assert got.shape == (2, 3, 30)
    cams = _random_cams(np.random.default_rng(2))
    ref = camera_mlp_input(**cams)
    np.testing.assert_array_equal(np.asarray(jax.jit(camera_mlp_input)(**cams)), np.asarray(ref))
    per_sample = {n: jnp.asarray(v)[:, None] for n, v in cams.items()}  # vmap over a leading axis of size B
    vm = jax.vmap(camera_mlp_input)(*(per_sample[n] for n in NAMES))
    np.testing.assert_array_equal(np.asarray(vm[:, 0]), np.asarray(ref))


@pytest.mark.parametrize(
    "name, shape",
    [
        ("intrins", (2, 3, 2, 2)),
        ("intrins", (2, 3, 4)),
        ("intrins", (2, 1, 4, 4)),
        ("rots", (2, 3, 3)),
        ("trans", (2, 3, 4)),
        ("post_rots", (2, 3, 2, 3)),
        ("post_trans", (3, 3, 3)),
        ("bda", (2, 2, 2)),
        ("bda", (1, 4, 4)),
    ],
)
def test_bad_shapes(name, shape):
    cams = _random_cams(np.random.default_rng(3))
    cams[name] = np.zeros(shape, np.float32)
    with pytest.raises(ValueError, match=f"camera_mlp_input: {name} must have shape"):
        camera_mlp_input(**cams)


def test_integer_input_rejected():
    cams = _random_cams(np.random.default_rng(4))
    cams["intrins"] = cams["intrins"].astype(np.int32)
    with pytest.raises(ValueError, match="intrins must be floating point"):
        camera_mlp_input(**cams)
