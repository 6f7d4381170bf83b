"""VoxFormer encoder geometry (voxdet_jax.ops.voxformer): the buffers, the reference-point projection and the
visibility mask with the released view bug, against the official voxformer_head fixture's mids and a float64 NumPy
recomputation of the official maths (homogeneous 4x4 products, as torch writes them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from conftest import fixtures_dir, in_ci

from voxdet_jax.ops.voxformer import EPS, image_grid, point_sampling, voxel_indices

CAM_KEYS = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")
_point_sampling = jax.jit(point_sampling, static_argnames=("pc_range", "input_size", "d_bound", "fidelity"))


def load_camera_fixture(name: str) -> dict:
    """``torch_official_camera/NAME.npz`` (next to ``torch_official/``) as a dict; skip, or fail under CI."""
    import json

    path = fixtures_dir().parent / "torch_official_camera" / f"{name}.npz"
    if not path.exists():
        (pytest.fail if in_ci() else pytest.skip)(f"official camera fixture {path} not found")
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out.pop("meta_json")))
    return out


@pytest.fixture(scope="module")
def fx():
    return load_camera_fixture("voxformer_head")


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
        if bda.shape[-1] == 4:
            pb = (np.linalg.inv(bda[b]) @ np.c_[p, np.ones(len(p))].T).T[:, :3]
        else:
            pb = (np.linalg.inv(bda[b]) @ p.T).T
        for n in range(N):
            pc = (np.linalg.inv(rots[b, n]) @ (pb - trans[b, n]).T).T
            if intrins.shape[-1] == 4:
                c = (intrins[b, n] @ np.c_[pc, np.ones(len(pc))].T).T
            else:
                c = (intrins[b, n] @ pc.T).T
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
    # voxel order x*Y*Z + y*Z + z (a C-order flatten of the (X, Y, Z) grid)
    X, Y, Z = 3, 4, 2
    coords, ref = voxel_indices((X, Y, Z))
    for x, y, z in np.ndindex(X, Y, Z):
        i = x * Y * Z + y * Z + z
        assert tuple(coords[i]) == (x, y, z, i)
        np.testing.assert_array_equal(ref[i], np.float32([(x + 0.5) / X, (y + 0.5) / Y, (z + 0.5) / Z]))
    # the fixture's buffers are rounded to the bf16 grid like every parameter (README conventions)
    grid = image_grid(tuple(cfg["data_config"]["input_size"]))
    np.testing.assert_array_equal(grid.astype(ml_dtypes.bfloat16).astype(np.float32), fx["sd/image_grid"])
    assert grid.shape == (1, 2, 88, 320) and grid[0, 0, 5, 7] == 7 and grid[0, 1, 5, 7] == 5


def test_projection_and_mask_vs_fixture(fx):
    """mid/reference_points_cam (N, B, Q, 1, 3) and mid/bev_mask (N, B, Q, 1) of the proposal queries."""
    pc_range, input_size = _cfg(fx)
    idx = fx["mid/unmasked_idx"]
    cams = [fx[f"in/cam/{k}"] for k in CAM_KEYS]
    ref = fx["sd/ref_3d"][idx]
    run = _point_sampling
    pts, mask = run(ref, *cams, pc_range=tuple(pc_range), input_size=input_size)
    want = np.moveaxis(fx["mid/reference_points_cam"][:, :, :, 0], 0, 1)  # -> (B, N, Q, 3)
    np.testing.assert_allclose(np.asarray(pts), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(mask), np.moveaxis(fx["mid/bev_mask"][..., 0], 0, 1))
    meta = fx["meta"]
    assert int(mask.sum()) == meta["n_visible"] == 327
    # behaviour 1: the view bug drops the queries with 1e-5 < d <= 2.00056 m that the metric test would keep
    _, paper = run(ref, *cams, pc_range=tuple(pc_range), input_size=input_size, fidelity="paper")
    assert int(paper.sum()) == meta["n_visible_if_mask_used_raw_depth"] == 329
    dropped = np.asarray(paper & ~mask)
    d_metric = np.asarray(pts)[..., 2] * 56 + 2
    assert dropped.sum() == 2 and np.all((d_metric[dropped] > EPS) & (d_metric[dropped] <= 2.00056 + 1e-5))
    ref_np, mask_np = np_point_sampling(ref, cams, pc_range, input_size)
    np.testing.assert_allclose(np.asarray(pts), ref_np, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(mask), mask_np)


def _random_cams(rng, B, N, homogeneous=True):
    def rot(a, b, c):
        ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
        rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
        ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
        rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
        return rz @ ry @ rx

    cam2lidar = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float64)  # camera z forward = lidar x
    rots = np.stack([[rot(*(0.05 * rng.standard_normal(3))) @ cam2lidar for _ in range(N)] for _ in range(B)])
    trans = 0.3 * rng.standard_normal((B, N, 3))
    K = np.array([[60.0, 0, 40, 4.5], [0, 60.0, 12, -0.1], [0, 0, 1, 0.004], [0, 0, 0, 1]])
    intrins = np.broadcast_to(K, (B, N, 4, 4)) if homogeneous else np.broadcast_to(K[:3, :3], (B, N, 3, 3))
    post_rots = np.broadcast_to(np.diag([0.9, 0.9, 1.0]), (B, N, 3, 3)).copy()
    post_trans = np.zeros((B, N, 3))
    post_trans[..., 1] = -2.0
    bda = np.stack([np.eye(4) for _ in range(B)])
    bda[:, :3, :3] = np.stack([rot(0.3 * rng.standard_normal(), 0, 0) @ np.diag([1, -1, 1]) for _ in range(B)])
    if not homogeneous:
        bda = bda[:, :3, :3]
    return [np.ascontiguousarray(c, np.float32) for c in (rots, trans, intrins, post_rots, post_trans, bda)]


@pytest.mark.parametrize("homogeneous", [True, False])
def test_numpy_reference_batched(homogeneous):
    """B = 2, N = 2 with a bda flip/rotation and 3x3 or 4x4 matrices: batch-major outputs, both fidelities."""
    rng = np.random.default_rng(0)
    _, ref = voxel_indices((6, 5, 3))
    cams = _random_cams(rng, 2, 2, homogeneous)
    pc_range, size = (0.0, -4.0, -1.0, 8.0, 4.0, 1.5), (24, 80)
    for fidelity in ("official", "paper"):
        pts, mask = _point_sampling(ref, *cams, pc_range=pc_range, input_size=size, fidelity=fidelity)
        want, want_mask = np_point_sampling(ref, cams, pc_range, size, depth_on_normalised=fidelity == "official")
        assert pts.shape == (2, 2, 90, 3) and mask.shape == (2, 2, 90) and mask.dtype == jnp.bool_
        np.testing.assert_allclose(np.asarray(pts), want, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(mask), want_mask)
    assert 0 < mask.sum() < mask.size  # some voxels in view, some not
    # a per-sample (B, Q, 3) ref gives the same as the shared (Q, 3) one
    pts2, _ = _point_sampling(jnp.broadcast_to(ref, (2, *ref.shape)), *cams, pc_range=pc_range, input_size=size)
    np.testing.assert_array_equal(np.asarray(pts2), np.asarray(pts))


def test_bad_inputs():
    _, ref = voxel_indices((2, 2, 2))
    cams = _random_cams(np.random.default_rng(1), 1, 1)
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
