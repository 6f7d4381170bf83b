"""VoxFormer encoder geometry (voxdet_jax.ops.voxformer): the buffers, the reference-point projection and the
visibility mask with the released view bug, against the official voxformer_head fixture's mids and a float64 NumPy
recomputation of the official maths (homogeneous 4x4 products, as torch writes them)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import load_fixture

from voxdet_jax.ops.voxformer import EPS, point_sampling, voxel_indices

CAM_KEYS = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")
CAMERA_FIXTURE = "../torch_official_camera/voxformer_head"  # next to the LiDAR fixtures; conftest's skip / CI rule


@pytest.fixture(scope="module")
def fx():
    return load_fixture(CAMERA_FIXTURE)


def _cfg(fx):
    cfg = fx["meta"]["head_cfg"]
    return cfg["point_cloud_range"], tuple(cfg["data_config"]["input_size"])


def np_point_sampling(ref, cams, pc_range, input_size, d_bound=(2.0, 58.0), depth_on_normalised=True):
    """float64 NumPy transcription of ``VoxFormerEncoder_DFA3D.point_sampling`` (D = 1), batch-major outputs."""
    rots, trans, intrins, post_rots, post_trans, bda = (np.asarray(c, np.float64) for c in cams)
    lo, hi = np.asarray(pc_range[:3]), np.asarray(pc_range[3:])
    p = np.asarray(ref, np.float64) * (hi - lo) + lo  # (Q, 3)
    B, N = trans.shape[:2]
    pts = np.zeros((B, N, len(p), 3))
    mask = np.zeros((B, N, len(p)), bool)
    for b in range(B):
        pb = (np.linalg.inv(bda[b]) @ np.c_[p, np.ones(len(p))].T).T[:, :3]
        for n in range(N):
            pc = (np.linalg.inv(rots[b, n]) @ (pb - trans[b, n]).T).T
            c = (intrins[b, n] @ np.c_[pc, np.ones(len(pc))].T).T
            d = c[:, 2]
            uv = c[:, :2] / np.maximum(d, EPS)[:, None]
            uv = (post_rots[b, n, :2, :2] @ uv.T).T + post_trans[b, n, :2]
            u, v = uv[:, 0] / input_size[1], uv[:, 1] / input_size[0]
            dn = (d - d_bound[0]) / (d_bound[1] - d_bound[0])
            depth = dn if depth_on_normalised else d
            pts[b, n] = np.stack([u, v, dn], -1)
            mask[b, n] = (depth > EPS) & (u > EPS) & (u < 1 - EPS) & (v > EPS) & (v < 1 - EPS)
    return pts, mask


def test_buffers_match_official(fx):
    cfg = fx["meta"]["head_cfg"]
    vox_coords, ref_3d = voxel_indices((cfg["volume_h"], cfg["volume_w"], cfg["volume_z"]))
    np.testing.assert_array_equal(vox_coords, fx["sd/vox_coords"])
    np.testing.assert_array_equal(ref_3d, fx["sd/ref_3d"])
    assert vox_coords.dtype == np.int32 and ref_3d.dtype == np.float32
    # voxel order x*Y*Z + y*Z + z (a C-order flatten of the (X, Y, Z) grid), the centres in float32
    X, Y, Z = 3, 4, 2
    coords, ref = voxel_indices((X, Y, Z))
    for x, y, z in np.ndindex(X, Y, Z):
        i = x * Y * Z + y * Z + z
        assert tuple(coords[i]) == (x, y, z, i)
        np.testing.assert_array_equal(ref[i], np.float32([(x + 0.5) / X, (y + 0.5) / Y, (z + 0.5) / Z]))


def _rot(a, b, c):
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


def _batched_cams(fx, rng):
    """B = 2 samples x N = 2 cameras: [0, 0] is the fixture's camera, the others the same camera moved (rotation,
    translation, another crop), sample 1 with a bda rotation + y flip."""
    cams = [np.tile(fx[f"in/cam/{k}"].astype(np.float64), (2, 2, 1, 1)[: fx[f"in/cam/{k}"].ndim]) for k in CAM_KEYS[:5]]
    cams.append(np.tile(fx["in/cam/bda"].astype(np.float64), (2, 1, 1)))
    rots, trans, _, _, post_trans, bda = cams
    for b, n in ((0, 1), (1, 0), (1, 1)):
        rots[b, n] = _rot(*(0.05 * rng.standard_normal(3))) @ rots[b, n]
        trans[b, n] += 0.3 * rng.standard_normal(3)
        post_trans[b, n, 1] -= 4.0 * (n + 1)
    bda[1, :3, :3] = _rot(0.3, 0, 0) @ np.diag([1, -1, 1])
    return [np.ascontiguousarray(c, np.float32) for c in cams]


@jax.jit
def _both_fidelities(ref, *cams):
    kw = dict(pc_range=(0.0, -6.4, -1.6, 12.8, 6.4, 1.6), input_size=(88, 320))  # the fixture's head config
    pts, official = point_sampling(ref, *cams, **kw)
    return pts, official, point_sampling(ref, *cams, **kw, fidelity="paper")[1]


def test_projection_and_mask(fx):
    """One batched call (B = 2, N = 2) of the fixture's proposal queries: [0, 0] against the fixture's
    mid/reference_points_cam (N, B, Q, 1, 3) and mid/bev_mask (N, B, Q, 1); everything against the NumPy
    transcription, for both fidelities."""
    pc_range, input_size = _cfg(fx)
    assert (tuple(pc_range), input_size) == ((0.0, -6.4, -1.6, 12.8, 6.4, 1.6), (88, 320))
    ref = fx["sd/ref_3d"][fx["mid/unmasked_idx"]]
    cams = _batched_cams(fx, np.random.default_rng(0))
    pts, mask, paper = (np.asarray(a) for a in _both_fidelities(ref, *cams))
    assert pts.shape == (2, 2, 528, 3) and pts.dtype == np.float32 and mask.shape == (2, 2, 528)
    assert mask.dtype == paper.dtype == np.bool_
    want = fx["mid/reference_points_cam"][0, 0, :, 0]
    np.testing.assert_allclose(pts[0, 0], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(mask[0, 0], fx["mid/bev_mask"][0, 0, :, 0])
    meta = fx["meta"]
    assert int(mask[0, 0].sum()) == meta["n_visible"] == 327
    # behaviour 1: the view bug drops the queries with 1e-5 < d <= 2.00056 m that the metric test would keep
    assert int(paper[0, 0].sum()) == meta["n_visible_if_mask_used_raw_depth"] == 329
    dropped = paper & ~mask
    d_metric = pts[..., 2].astype(np.float64) * 56 + 2
    assert np.all((d_metric[dropped] > EPS) & (d_metric[dropped] <= 2.00056 + 1e-5))
    assert not np.any(mask & ~paper)
    for fidelity, got in (("official", mask), ("paper", paper)):
        want, want_mask = np_point_sampling(ref, cams, pc_range, input_size, depth_on_normalised=fidelity == "official")
        np.testing.assert_allclose(pts, want, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(got, want_mask, err_msg=fidelity)
    # every sample / camera sees some voxels and misses others; the moved cameras see different ones
    assert np.all((mask.sum(-1) > 0) & (mask.sum(-1) < 528))
    assert len({m.tobytes() for m in mask.reshape(4, -1)}) == 4


def test_bad_inputs(fx):
    ref = fx["sd/ref_3d"][:4]
    cams = [fx[f"in/cam/{k}"] for k in CAM_KEYS]
    kw = dict(pc_range=(0, -1, -1, 2, 1, 1), input_size=(8, 16))
    for i, name, bad in [
        (2, "intrins", np.zeros((1, 1, 3, 4), np.float32)),
        (0, "rots", np.zeros((1, 2, 3, 3), np.float32)),
        (5, "bda", np.zeros((2, 4, 4), np.float32)),
        (4, "post_trans", np.zeros((1, 1, 2), np.float32)),
    ]:
        args = list(cams)
        args[i] = bad
        with pytest.raises(ValueError, match=name):
            point_sampling(ref, *args, **kw)
    with pytest.raises(ValueError, match="ref_3d"):
        point_sampling(ref[:, :2], *cams, **kw)
    with pytest.raises(ValueError, match="fidelity"):
        point_sampling(ref, *cams, **kw, fidelity="bugfree")
    with pytest.raises(ValueError, match="pc_range"):
        point_sampling(ref, *cams, pc_range=(0, 1, 2), input_size=(8, 16))
    with pytest.raises(ValueError, match="volume_shape"):
        voxel_indices((4, 4))
