"""VoxDet-L point preprocessing (vs live torch float32 arithmetic), LMSCNet label downsampling (vs loop), the
left-right mirror augmentation."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import torch_or_skip

from voxdet_jax.data.lidar import downsample_instances, downsample_labels, grid_geometry, mirror_y, preprocess_points

PCR = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)


def random_scan(n, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.array([-5, -35, -4, 0], np.float32)
    hi = np.array([60, 35, 6, 1], np.float32)
    return (lo + rng.random((n, 4)).astype(np.float32) * (hi - lo)).astype(np.float32)


def torch_reference(points):
    """The official LidarPointsPreProcess_SemanticKitti arithmetic, written with torch float32 tensors."""
    torch = torch_or_skip()
    pts = torch.from_numpy(points)
    pcr = torch.tensor(PCR, dtype=torch.float32)
    keep = (
        (pts[:, 0] > pcr[0]) & (pts[:, 0] < pcr[3]) & (pts[:, 1] > pcr[1]) & (pts[:, 1] < pcr[4])
        & (pts[:, 2] > pcr[2]) & (pts[:, 2] < pcr[5])
    )  # fmt: skip
    pts = pts[keep]
    occ = torch.tensor([256, 256, 32])
    grid_len = ((pcr[3:] - pcr[:3]) / occ) * 2
    min_bound = pcr[:3]
    ind = torch.floor((pts[:, :3] - min_bound) / grid_len).to(torch.int32)
    centre = (ind.to(torch.float32) + 0.5) * grid_len + min_bound
    feats = torch.cat([pts[:, :3] - centre, pts[:, :2], pts[:, 3:4]], dim=1)
    return feats.numpy(), ind.numpy(), grid_len.numpy()


def test_matches_torch_float32_arithmetic():
    scan = random_scan(5000)
    # add points exactly on the bounds and just inside them
    edge = np.array(
        [[0.0, 0, 0, 0.5], [51.2, 0, 0, 0.5], [np.nextafter(np.float32(51.2), np.float32(0)), 0, 0, 0.5],
         [10, -25.6, 0, 0.1], [10, np.nextafter(np.float32(25.6), np.float32(0)), 4.3999, 0.2],
         [10, 0, np.nextafter(np.float32(-2.0), np.float32(0)), 0.3]],
        np.float32,
    )  # fmt: skip
    scan = np.concatenate([scan, edge])
    feats, ind, grid_len = torch_reference(scan)
    out = preprocess_points(scan, max_points=None)
    _, gl, coarse = grid_geometry(PCR, (256, 256, 32), 2)
    np.testing.assert_array_equal(gl, grid_len)
    assert coarse == (128, 128, 16)
    np.testing.assert_array_equal(out["grid_ind"], ind)
    np.testing.assert_array_equal(out["points"], feats)  # bitwise: same float32 operations
    assert out["point_mask"].all()
    assert out["grid_ind"].max(0).tolist() == [127, 127, 15]
    assert out["grid_ind"].min() == 0


def test_feature_order_on_a_hand_point():
    pts = np.array([[0.1, -25.5, -1.9, 0.7], [100.0, 0, 0, 0.1]], np.float32)
    out = preprocess_points(pts, max_points=4)
    np.testing.assert_array_equal(out["grid_ind"][0], [0, 0, 0])
    np.testing.assert_allclose(out["points"][0], [-0.1, -0.1, -0.1, 0.1, -25.5, 0.7], atol=1e-5)
    np.testing.assert_array_equal(out["point_mask"], [True, False, False, False])
    assert not out["points"][1:].any() and not out["grid_ind"][1:].any()
    assert out["points"].dtype == np.float32 and out["grid_ind"].dtype == np.int32


def test_fixed_size_sampling_is_seeded_subset():
    scan = random_scan(3000, seed=3)
    full = preprocess_points(scan, max_points=None)
    n_in = full["points"].shape[0]
    a = preprocess_points(scan, max_points=1000, rng=np.random.default_rng(7))
    b = preprocess_points(scan, max_points=1000, rng=7)
    c = preprocess_points(scan, max_points=1000, rng=8)
    assert n_in > 1000 and a["points"].shape == (1000, 6) and a["point_mask"].all()
    np.testing.assert_array_equal(a["points"], b["points"])
    assert not np.array_equal(a["points"], c["points"])
    # every sampled row is one of the in-range rows, no duplicates
    rows = {r.tobytes() for r in full["points"]}
    assert all(r.tobytes() in rows for r in a["points"])
    assert len({r.tobytes() for r in a["points"]}) == 1000
    with pytest.raises(ValueError, match="rng"):
        preprocess_points(scan, max_points=10)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 4\)"):
        preprocess_points(scan[:, :3], max_points=10)


def test_small_preset_grid():
    scan = random_scan(4000, seed=4)
    out = preprocess_points(scan, max_points=None, occ_size=(128, 128, 16), coarse_ratio=2)
    _, gl, coarse = grid_geometry(PCR, (128, 128, 16), 2)
    np.testing.assert_allclose(gl, [0.8, 0.8, 0.8], rtol=1e-6)
    assert coarse == (64, 64, 8)
    assert out["grid_ind"].max(0).tolist() == [63, 63, 7]
    ref = preprocess_points(scan, max_points=None)
    np.testing.assert_array_equal(out["grid_ind"], ref["grid_ind"] // 2)
    with pytest.raises(ValueError, match="coarse_ratio"):
        grid_geometry(PCR, (128, 128, 15), 2)


def lmscnet_reference(label, ds):
    """LMSCNet _downsample_label, loop per block."""
    sx, sy, sz = (s // ds for s in label.shape)
    out = np.zeros((sx, sy, sz), np.uint8)
    empty_t = 0.95 * ds**3
    for x in range(sx):
        for y in range(sy):
            for z in range(sz):
                b = label[x * ds : (x + 1) * ds, y * ds : (y + 1) * ds, z * ds : (z + 1) * ds].flatten()
                c0, c255 = int((b == 0).sum()), int((b == 255).sum())
                if c0 + c255 > empty_t:
                    out[x, y, z] = 0 if c0 > c255 else 255
                else:
                    out[x, y, z] = np.argmax(np.bincount(b[(b > 0) & (b < 255)]))
    return out


@pytest.mark.parametrize("ds", [2, 4])
def test_downsample_labels_matches_lmscnet(ds):
    rng = np.random.default_rng(ds)
    shape = (16, 12, 8)
    lab = np.zeros(shape, np.uint8)
    u = rng.random(shape)
    lab[u < 0.3] = 255
    occ = u > 0.85
    lab[occ] = rng.integers(1, 20, size=int(occ.sum()))
    lab[:4, :4, :4] = 0  # fully empty blocks
    lab[4:8, :4, :4] = 255  # fully unknown blocks
    lab[8:10, :2, :2] = [[[0, 255], [255, 0]], [[0, 255], [255, 0]]]  # tie 0/255 -> 255
    lab[10:12, :2, :2] = [[[3, 5], [0, 0]], [[5, 3], [0, 0]]]  # tie 3/5 -> 3
    got = downsample_labels(lab, ds)
    np.testing.assert_array_equal(got, lmscnet_reference(lab, ds))
    assert got.dtype == np.uint8 and got.shape == tuple(s // ds for s in shape)
    if ds == 2:
        assert got[4, 0, 0] == 255 and got[5, 0, 0] == 3 and got[0, 0, 0] == 0 and got[2, 0, 0] == 255
    batched = downsample_labels(np.stack([lab, lab]), ds)
    assert batched.shape == (2, *got.shape)


def test_downsample_labels_errors():
    with pytest.raises(ValueError, match="factor"):
        downsample_labels(np.zeros((6, 6, 5), np.uint8), 2)
    with pytest.raises(ValueError, match="integer"):
        downsample_labels(np.zeros((4, 4, 4), np.float32), 2)


def _voxel_class(labels, points, pcr, voxel=0.2):
    idx = np.floor((points[:, :3] - np.asarray(pcr[:3], np.float32)) / np.float32(voxel)).astype(int)
    return labels[idx[:, 0], idx[:, 1], idx[:, 2]]


def test_mirror_keeps_every_synthetic_point_on_its_surface():
    """A synthetic scan's points lie in the occupied voxels they hit: mirrored, each still lies in a voxel of the
    class it hit, and the mirrored grid is the original read right to left."""
    from voxdet_jax.data.synthetic import generate_scene

    scene = generate_scene(3, grid_shape=(48, 64, 16), num_scan_positions=1)
    pcr = (0.0, -6.4, -2.0, 9.6, 6.4, 1.2)  # the grid's metric range (sensor at y = 0)
    pts = scene.points[np.all((scene.points[:, :3] > pcr[:3]) & (scene.points[:, :3] < pcr[3:]), axis=1)]
    hit = _voxel_class(scene.labels_clean, pts, pcr)
    assert len(pts) > 1000 and (hit > 0).all()
    labels, mirrored = mirror_y(scene.labels_clean, pts, pcr)
    np.testing.assert_array_equal(_voxel_class(labels, mirrored, pcr), hit)
    np.testing.assert_array_equal(labels[:, 63 - 5], scene.labels_clean[:, 5])
    np.testing.assert_array_equal(mirrored[:, 1], -pts[:, 1])
    np.testing.assert_array_equal(mirrored[:, [0, 2, 3]], pts[:, [0, 2, 3]])
    twice = mirror_y(labels, mirrored, pcr)
    np.testing.assert_array_equal(twice[0], scene.labels_clean)
    np.testing.assert_allclose(twice[1], pts, atol=1e-6)


def test_mirror_about_an_off_centre_range():
    """A y interval that is not centred on 0 (-25.6 .. -22.4): points reflect about its centre, -24.0."""
    pcr = (0.0, -25.6, -2.0, 3.2, -22.4, -0.4)
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 20, (16, 16, 8)).astype(np.uint8)
    cells = rng.integers(0, 16, (50, 3)) % np.array([16, 16, 8])
    pts = np.concatenate([np.asarray(pcr[:3]) + (cells + 0.25 + 0.5 * rng.random((50, 3))) * 0.2,
                          rng.random((50, 1))], axis=1).astype(np.float32)  # fmt: skip
    out_labels, out_pts = mirror_y(labels, pts, pcr)
    np.testing.assert_allclose(out_pts[:, 1], -48.0 - pts[:, 1], atol=1e-5)
    np.testing.assert_array_equal(_voxel_class(out_labels, out_pts, pcr), _voxel_class(labels, pts, pcr))
    assert mirror_y(labels, None, pcr)[1] is None
    with pytest.raises(ValueError, match="labels"):
        mirror_y(labels[0], pts, pcr)


def _downsample_instances_loop(labels, inst, f, down):
    """Block by block: the most frequent id among the voxels of the block's label (ties -> smallest id)."""
    out = np.zeros(down.shape, np.int32)
    for i, j, k in np.ndindex(*down.shape):
        c = down[i, j, k]
        lab = labels[i * f : (i + 1) * f, j * f : (j + 1) * f, k * f : (k + 1) * f].ravel()
        ids = inst[i * f : (i + 1) * f, j * f : (j + 1) * f, k * f : (k + 1) * f].ravel()
        if c in (0, 255) or not ids.any():
            continue
        vals, counts = np.unique(ids[lab == c], return_counts=True)
        out[i, j, k] = vals[np.argmax(counts)]  # unique sorts: the first maximum is the smallest id
    return out


@pytest.mark.parametrize(("f", "seed"), [(2, 0), (4, 1), (1, 2)])
def test_downsample_instances_matches_a_loop(f, seed):
    rng = np.random.default_rng(seed)
    shape = (8, 8, 8)
    labels = rng.choice(np.array([0, 0, 1, 1, 7, 9, 255], np.uint8), size=shape)
    inst = np.where(np.isin(labels, (1, 7)), rng.integers(0, 5, size=shape), 0).astype(np.int32)
    inst[labels == 255] = rng.integers(0, 5, size=int((labels == 255).sum()))  # ids on ignored voxels are dropped
    down = downsample_labels(labels, f)
    got = downsample_instances(labels, inst, f, down)
    assert got.dtype == np.int32 and got.shape == down.shape
    np.testing.assert_array_equal(got, _downsample_instances_loop(labels, inst, f, down))
    np.testing.assert_array_equal(downsample_instances(labels, inst, f), got)  # labels_down computed
    assert got.any() and not got[np.isin(down, (0, 9, 255))].any()


def test_downsample_instances_keeps_two_touching_cars_apart():
    labels = np.zeros((8, 2, 2), np.uint8)
    labels[:, :, :] = 1
    inst = np.repeat(np.array([1, 1, 1, 2, 2, 2, 2, 2], np.int32), 4).reshape(8, 2, 2)
    inst[2, 0, 0] = 2  # the block of x = 2, 3 now holds 3 voxels of car 1 and 5 of car 2
    np.testing.assert_array_equal(downsample_instances(labels, inst, 2)[:, 0, 0], [1, 2, 2, 2])
    with pytest.raises(ValueError, match="instances"):
        downsample_instances(labels, inst[:4], 2)
    with pytest.raises(ValueError, match="labels_down"):
        downsample_instances(labels, inst, 2, labels[:2])


def test_upsample_labels_repeats_every_voxel():
    from voxdet_jax.data.lidar import upsample_labels

    v = np.arange(8, dtype=np.uint8).reshape(2, 2, 2)
    up = upsample_labels(v, 2)
    assert up.shape == (4, 4, 4) and np.array_equal(up[::2, ::2, ::2], v) and np.array_equal(up[1::2, 1::2, 1::2], v)
    assert upsample_labels(v, 1) is v
    with pytest.raises(ValueError, match="factor"):
        upsample_labels(v, 0)
    with pytest.raises(ValueError, match="volume"):
        upsample_labels(v[0], 2)
