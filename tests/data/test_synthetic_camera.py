"""The synthetic camera: geometry (depth back-projects onto the scene), determinism, the stereo-like depth, the
camera tree and its files, the camera scene generator and the CLI flags."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from PIL import Image

from voxdet_jax.data import scene_bank
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data import synthetic as syn
from voxdet_jax.data import synthetic_camera as cam
from voxdet_jax.data.labels import IGNORE, learning_to_raw

GRID = (64, 64, 16)  # 12.8 m ahead, +-6.4 m
SIZE = (320, 97)  # (W, H): KITTI's field of view at about a quarter of its resolution
FAST = {"grid_shape": GRID, "num_scan_positions": 2}


@pytest.fixture(scope="module")
def scene():
    return syn.generate_scene(21, **FAST)


@pytest.fixture(scope="module")
def frame(scene):
    return cam.render_camera(scene, image_size=SIZE, rng=cam.camera_rng(scene.seed))


def _back_project(depth: np.ndarray, P2: np.ndarray, Tr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels with depth > 0 -> velodyne points: solve ``(P2 @ Tr)[:3] @ [p, 1] = depth * [u, v, 1]``."""
    v, u = np.nonzero(depth > 0)
    d = depth[v, u].astype(np.float64)
    M = (P2 @ Tr)[:3]
    rhs = np.stack([u * d, v * d, d]) - M[:, 3:]
    return np.linalg.solve(M[:, :3], rhs).T, np.stack([v, u], axis=1)


def _distance_to_occupied(points: np.ndarray, occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (voxels) from each point to the nearest occupied voxel among the 27 around it, and that voxel."""
    g = (points - cam.grid_origin(occupied.shape)) / syn.VOXEL_SIZE
    base = np.floor(g).astype(np.int64)
    best = np.full(len(g), np.inf)
    best_idx = np.zeros_like(base)
    for off in np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3):
        idx = base + off
        inside = np.all((idx >= 0) & (idx < occupied.shape), axis=1)
        occ = np.zeros(len(g), bool)
        occ[inside] = occupied[tuple(idx[inside].T)]
        dist = np.linalg.norm(np.maximum(np.maximum(idx - g, g - (idx + 1)), 0.0), axis=1)
        better = occ & (dist < best)
        best[better] = dist[better]
        best_idx[better] = idx[better]
    return best, best_idx


def test_frame_fields_and_determinism(scene, frame):
    W, H = SIZE
    assert frame["image"].dtype == np.uint8 and frame["image"].shape == (H, W, 3)
    for k in ("depth", "stereo_depth_raw"):
        assert frame[k].dtype == np.float32 and frame[k].shape == (H, W)
    assert frame["semantics"].dtype == np.uint8 and frame["semantics"].shape == (H, W)
    calib = cam.camera_calib(SIZE)
    for k in ("P2", "Tr"):
        assert frame[k].dtype == np.float64 and frame[k].shape == (4, 4)
        np.testing.assert_array_equal(frame[k][:3], calib[k])
        np.testing.assert_array_equal(frame[k][3], [0, 0, 0, 1])
    again = cam.render_camera(scene, image_size=SIZE, rng=cam.camera_rng(scene.seed))
    for k in frame:
        np.testing.assert_array_equal(again[k], frame[k])
    other = cam.render_camera(scene, image_size=SIZE, rng=cam.camera_rng(scene.seed + 1))
    np.testing.assert_array_equal(other["depth"], frame["depth"])  # the geometry is the scene's
    assert not np.array_equal(other["image"], frame["image"])  # the rig (sun, noise, colours) is the rng's
    # KITTI's native size renders with exactly the calibration the LiDAR tree writes
    native = cam.camera_calib()
    for k, v in syn.calib_matrices().items():
        np.testing.assert_array_equal(native[k], v)
    # sky at the top, ground at the bottom
    assert (frame["depth"][0] == 0).mean() > 0.5 and (frame["depth"][-1] > 0).all()


def test_depth_back_projects_onto_the_occupied_voxel_it_sees(scene, frame):
    pts, vu = _back_project(frame["depth"], frame["P2"], frame["Tr"])
    assert len(pts) > 0.3 * frame["depth"].size  # the 64 x 64 x 16 grid ends 12.8 m ahead and 1.2 m up
    dist, idx = _distance_to_occupied(pts, scene.labels_clean != 0)
    assert dist.max() < 0.5  # within half a voxel of an occupied voxel, everywhere...
    assert np.quantile(dist, 0.99) < 1e-3  # ...and on its face (the ray's entry point)
    # the pixel's class is that voxel's
    exact = dist < 1e-3
    sem = frame["semantics"][vu[exact, 0], vu[exact, 1]]
    assert (sem == scene.labels_clean[tuple(idx[exact].T)]).mean() > 0.97  # a few rays graze two voxels at once
    assert (frame["semantics"][frame["depth"] == 0] == IGNORE).all()


def test_wall_at_a_known_distance():
    labels = np.zeros(GRID, np.uint8)
    labels[40:, :, :] = syn.BUILDING  # a wall whose face is at velodyne x = 8.0 m
    out = cam.render_camera(labels, image_size=(64, 24), rng=np.random.default_rng(0))
    Tr = out["Tr"]
    # depth = camera-2 z of the face: x_velo - 0.292 (Tr) + P2[2, 3] / 1 (camera 2's offset along the axis)
    expect = (Tr @ [8.0, 0.0, 0.0, 1.0])[2] + out["P2"][2, 3]
    hit = out["depth"] > 0
    assert hit.mean() > 0.5
    np.testing.assert_allclose(out["depth"][hit], expect, rtol=1e-6)
    assert (out["semantics"][hit] == syn.BUILDING).all()
    with pytest.raises(ValueError, match="scene"):
        cam.render_camera(labels.astype(np.float32), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="image_size"):
        cam.render_camera(labels, image_size=(64,), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        cam.render_camera(labels, rng=0)


def test_stereo_error_grows_with_distance_and_has_holes():
    f, b, sigma = 718.856, 0.54, cam.STEREO_SIGMA_DISP
    depth = np.repeat(np.linspace(2.0, 70.0, 400)[:, None], 600, axis=1)  # rows of constant depth
    depth[:20] = 0.0  # sky
    est = cam.stereo_like_depth(depth, focal=f, baseline=b, rng=np.random.default_rng(1))
    assert est.dtype == np.float32 and est.shape == depth.shape
    assert (est[:17] == 0).all() and (est[20:] == 0).any()  # holes in the sky (but 2 fattened rows) and in blobs
    assert (est[17:20] > 0).any()  # foreground fattening across the depth edge
    spread = []
    for lo, hi in ((6, 9), (15, 20), (30, 38), (50, 60)):
        band = (depth >= lo) & (depth < hi) & (est > 0)
        band[:26] = False  # the rows next to the sky are smoothed across the edge (flying pixels)
        err = est[band] - depth[band]
        model = np.sqrt((np.mean(depth[band] ** 2) * sigma / (f * b)) ** 2 + cam.STEREO_DEPTH_FLOOR**2)
        assert 0.5 * model < err.std() < 2.0 * model, (lo, hi, err.std(), model)
        assert abs(np.median(err)) < 0.5 * model
        spread.append(err.std())
    assert spread == sorted(spread) and spread[-1] > 20 * spread[0]
    far = cam.stereo_like_depth(np.full((40, 60), 100.0), focal=f, baseline=b, rng=np.random.default_rng(2))
    assert (far == 0).mean() > 0.5  # beyond STEREO_MAX_DEPTH: no estimate


def test_rendered_stereo_depth_tracks_the_truth(frame):
    depth, est = frame["depth"], frame["stereo_depth_raw"]
    both = (depth > 0) & (est > 0)
    assert both.sum() > 0.9 * (depth > 0).sum() and ((depth > 0) & (est == 0)).any()
    rel = np.abs(est[both] - depth[both]) / depth[both]
    assert np.median(rel) < 0.02


def test_write_sequences_camera_tree(tmp_path, scene):
    out = tmp_path / "tree"
    info = syn.write_sequences(out, "00:1,11:1", seed=5, progress=False, camera=True, image_size=SIZE, **FAST)
    assert info["frames"] == 2 and info["seconds_per_render"] > 0
    lay = sk.SemanticKittiLayout(out, grid_shape=GRID)
    W, H = SIZE
    for seq in ("00", "11"):
        sc = syn.generate_scene(syn.frame_seed(5, seq, 0), **FAST)
        expect = cam.render_camera(sc, image_size=SIZE, rng=cam.camera_rng(sc.seed))
        with Image.open(lay.sequence_dir(seq) / "image_2" / "000000.png") as im:
            assert im.mode == "RGB" and im.size == (W, H)
            np.testing.assert_array_equal(np.asarray(im), expect["image"])
        depth = np.load(out / "depth" / "sequences" / seq / "000000.npy")
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        np.testing.assert_array_equal(depth, expect["stereo_depth_raw"])
        calib = lay.load_calib(seq)
        np.testing.assert_allclose(calib["P2"], expect["P2"], rtol=1e-9)
        np.testing.assert_array_equal(lay.load_points(seq, 0), sc.points)  # the LiDAR files are unchanged
        np.testing.assert_array_equal(lay.load_input_occupancy(seq, 0).astype(bool), sc.occupancy)
    # per-point labels (labelled sequences only): raw semantic ids and instance ids, one per point
    raw = np.fromfile(lay.point_label_path("00", 0), np.uint32)
    sc = syn.generate_scene(syn.frame_seed(5, "00", 0), **FAST)
    assert raw.shape == (len(sc.points),)
    np.testing.assert_array_equal(raw & 0xFFFF, learning_to_raw(sc.point_labels))
    np.testing.assert_array_equal(raw >> 16, cam.point_instances(sc))
    assert (raw >> 16).any()
    assert not lay.point_label_path("11", 0).exists() and not lay.voxel_path("11", 0, "label").exists()
    with pytest.raises(ValueError, match="image_size"):
        syn.write_sequences(tmp_path / "bad", "00:1", progress=False, camera=True, image_size=(0, 5), **FAST)
    assert not (tmp_path / "bad").exists()


def test_camera_generator_and_scene_list():
    grid = (32, 32, 16)
    gen = functools.partial(scene_bank.generate_camera, image_size=SIZE)
    scenes = scene_bank.SceneList(3, 1, grid, generator=gen)
    assert repr(scenes) == (
        "synthetic_scenes(seed=3, count=1, grid=(32, 32, 16), generator=generate_camera(image_size=(320, 97)))"
    )
    rec = scenes(0)
    assert set(rec) == {"labels", "points", "point_labels", "image", "stereo_depth_raw", "P2", "Tr"}
    assert rec is not scenes(0)  # a fresh dict per read
    sc = syn.generate_scene(3, grid_shape=grid)
    for k in ("labels", "points", "point_labels"):
        np.testing.assert_array_equal(rec[k], getattr(sc, k))
    expect = cam.render_camera(sc, image_size=SIZE, rng=cam.camera_rng(3))
    for k in ("image", "stereo_depth_raw", "P2", "Tr"):
        np.testing.assert_array_equal(rec[k], expect[k])
    again = scene_bank.SceneList(3, 1, grid, generator=functools.partial(scene_bank.generate_camera, image_size=SIZE))
    assert again.scenes is scenes.scenes  # an equal partial finds the scenes generated once
    # the LiDAR generator's repr is the one saved iterator states hold
    lidar = scene_bank.SceneList(3, 1, (16, 16, 16))
    assert repr(lidar) == "synthetic_scenes(seed=3, count=1, grid=(16, 16, 16))"
    assert set(lidar(0)) == {"labels", "points"}


def test_cli_camera_flags(tmp_path, monkeypatch, capsys):
    from voxdet_jax.cli import main

    calls = []
    monkeypatch.setattr(syn, "write_sequences", lambda *a, **k: calls.append((a, k)) or {"frames": 1})
    assert main(["synth", "--out", str(tmp_path / "a"), "--sequences", "08:1", "--camera", "--image-size",
                 "1226x370", "--no-progress"]) == 0  # fmt: skip
    assert calls[-1][1]["camera"] is True and calls[-1][1]["image_size"] == (1226, 370)
    assert main(["synth", "--out", str(tmp_path / "b"), "--camera", "--no-progress"]) == 0
    assert calls[-1][1]["camera"] is True and calls[-1][1]["image_size"] == (1241, 376)
    assert main(["synth", "--out", str(tmp_path / "c"), "--no-progress"]) == 0
    assert calls[-1][1]["camera"] is False
    assert main(["synth", "--out", str(tmp_path / "d"), "--camera", "--image-size", "1241by376"]) == 2
    assert "--image-size" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "e"), "--image-size", "320x96"]) == 2
    assert "--camera" in capsys.readouterr().err
    assert len(calls) == 3
