"""Camera inputs (voxdet_jax.data.camera, spec §2.1 / §2.8 / §7): the released resize / crop arithmetic on the
official image sizes, the image / depth path against an independent PIL reference, the camera parameters against
the official fixture and torch, the colour jitter, the LiDAR-projected depth targets, and the camera pipeline
(sources, batches, exact resumption of the jitter)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image, ImageEnhance

from tests.conftest import fixtures_dir, in_ci, torch_or_skip
from voxdet_jax.data import camera as C
from voxdet_jax.data import kitti360 as k360
from voxdet_jax.data import pipeline as P
from voxdet_jax.data import semantickitti as sk

# KITTI odometry sequence 00 (calib.txt): what the official fixtures' cameras were built from
P2_SEQ00 = np.array([[718.856, 0.0, 607.1928, 45.38225], [0.0, 718.856, 185.2157, -0.1130887],
                     [0.0, 0.0, 1.0, 0.003779761], [0, 0, 0, 1]])  # fmt: skip
TR_SEQ00 = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0, 0, 0, 1],
])  # fmt: skip
MEAN, STD = np.array(C.IMAGENET_MEAN), np.array(C.IMAGENET_STD)
BLACK = (0 - MEAN) / STD  # a black pixel after normalisation


def _grey(h: int, w: int, value: int = 200) -> np.ndarray:
    return np.full((h, w, 3), value, np.uint8)


# ------------------------------------------------------------------------------------------- the §2.1 arithmetic


@pytest.mark.parametrize(
    ("w0", "h0", "dims", "crop_h"),
    [(1241, 376, (1279, 387), 3), (1242, 375, (1280, 386), 2), (1226, 370, (1280, 386), 2)],
    ids=["seq00-02", "seq03", "seq04-21"],
)
def test_released_resize_and_crop_on_the_three_semantickitti_sizes(w0, h0, dims, crop_h):
    aug = C.sample_augmentation(h0, w0, C.INPUT_SIZE_SEMANTICKITTI, train=False)
    assert aug.resize == 1280.0 / w0 and aug.resize_dims == dims and aug.crop == (0, crop_h, 1280, crop_h + 384)
    assert C.sample_augmentation(h0, w0, C.INPUT_SIZE_SEMANTICKITTI, train=True) == aug  # crop_w = 0 in both
    out = C.camera_inputs(_grey(h0, w0), np.full((h0, w0), 10.0, np.float32), P2_SEQ00, TR_SEQ00,
                          C.INPUT_SIZE_SEMANTICKITTI, train=False)  # fmt: skip
    assert out["img"].shape == (384, 1280, 3) and out["img"].dtype == np.float32
    assert out["stereo_depth"].shape == (384, 1280) and out["stereo_depth"].dtype == np.float32
    np.testing.assert_array_equal(out["post_rots"][0], np.diag(np.float32([aug.resize, aug.resize, 1])))
    np.testing.assert_array_equal(out["post_trans"][0], [0, -crop_h, 0])
    assert not np.signbit(out["post_trans"][0, 0])  # +0.0 as torch's 0 - crop, not -0.0
    np.testing.assert_array_equal(out["bda"], np.eye(4))
    np.testing.assert_array_equal(out["intrins"][0], P2_SEQ00.astype(np.float32))
    inside = np.s_[:, : dims[0]]
    np.testing.assert_allclose(out["img"][inside], np.broadcast_to((200 / 255 - MEAN) / STD, (384, dims[0], 3)),
                               atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(out["stereo_depth"][inside], 10.0, rtol=1e-6)
    if dims[0] == 1279:  # int(1241 * (1280 / 1241)) == 1279: the last column is black, its depth 0
        np.testing.assert_allclose(out["img"][:, 1279], np.broadcast_to(BLACK, (384, 3)), atol=1e-6)
        assert (out["stereo_depth"][:, 1279] == 0).all()


def test_kitti360_pads_eight_black_rows_on_top():
    img = np.random.default_rng(0).integers(0, 256, (376, 1408, 3), dtype=np.uint8)
    depth = np.random.default_rng(1).uniform(2, 60, (376, 1408)).astype(np.float32)
    aug = C.sample_augmentation(376, 1408, C.INPUT_SIZE_KITTI360, train=False)
    assert aug.resize == 1.0 and aug.resize_dims == (1408, 376) and aug.crop == (0, -8, 1408, 376)
    out = C.camera_inputs(img, depth, k360.P2, np.linalg.inv(k360.CAM2VELO), C.INPUT_SIZE_KITTI360, train=False)
    assert out["img"].shape == (384, 1408, 3)
    np.testing.assert_array_equal(out["post_trans"][0], [0, 8, 0])
    np.testing.assert_array_equal(out["post_rots"][0], np.eye(3))
    np.testing.assert_allclose(out["img"][:8], np.broadcast_to(BLACK, (8, 1408, 3)), atol=1e-6)
    np.testing.assert_array_equal(out["img"][8:], C.normalize_image(img))  # resize 1.0 is the identity
    assert (out["stereo_depth"][:8] == 0).all()
    np.testing.assert_array_equal(out["stereo_depth"][8:], depth)


def test_camera_parameters_match_the_official_fixture_and_its_cams_meta():
    path = fixtures_dir().parent / "torch_official_camera" / "voxdet_camera_e2e.npz"
    if not path.exists():
        (pytest.fail if in_ci() else pytest.skip)(f"official fixture {path} not found")
    with np.load(path, allow_pickle=False) as z:  # lazily: only the camera entries
        meta = json.loads(str(z["meta_json"]))
        cam = {k: z[f"in/cam/{k}"] for k in ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")}
    for c in meta["cams"]:
        w0, h0 = c["image_wh"]
        aug = C.sample_augmentation(h0, w0, (96, 320), train=True)
        assert aug.resize == c["resize"] and list(aug.resize_dims) == c["resize_dims"] and aug.crop[1] == c["crop_h"]
    got = C.camera_parameters(P2_SEQ00, TR_SEQ00, C.sample_augmentation(376, 1241, (96, 320), train=True))
    for k in ("intrins", "post_rots", "post_trans"):
        np.testing.assert_array_equal(got[k], cam[k][0], err_msg=k)
    np.testing.assert_array_equal(got["bda"], cam["bda"][0])
    for k in ("rots", "trans"):  # float32 inverses: LAPACK of NumPy vs torch, equal to rounding
        np.testing.assert_allclose(got[k], cam[k][0], rtol=0, atol=2e-7, err_msg=k)


def test_cam2lidar_is_the_float32_inverse_torch_takes():
    torch = torch_or_skip()
    for tr in (TR_SEQ00, np.linalg.inv(k360.CAM2VELO)):
        got = C.camera_parameters(P2_SEQ00, tr, C.sample_augmentation(376, 1241, (96, 320), train=False))
        want = torch.Tensor(tr).inverse().numpy()
        np.testing.assert_allclose(got["rots"][0], want[:3, :3], rtol=0, atol=2e-7)
        np.testing.assert_allclose(got["trans"][0], want[:3, 3], rtol=0, atol=2e-7)


def test_image_and_depth_equal_an_independent_pil_reference(tmp_path):
    """A SemanticKITTI tree in tmp_path, read back through the reader, against PIL + NumPy written out here."""
    rng = np.random.default_rng(3)
    h0, w0, size = 96, 311, (48, 160)  # r = 160 / 311, resize_dims (159, 49) or (160, 49): crop_h = 1
    image = rng.integers(0, 256, (h0, w0, 3), dtype=np.uint8)
    depth = rng.uniform(0, 80, (h0, w0)).astype(np.float32)
    layout = sk.SemanticKittiLayout(tmp_path)
    layout.image_path("00", 5).parent.mkdir(parents=True)
    Image.fromarray(image).save(layout.image_path("00", 5))
    layout.stereo_depth_path("00", 5).parent.mkdir(parents=True)
    np.save(layout.stereo_depth_path("00", 5), depth)
    sk.write_calib(layout.calib_path("00"), {k: P2_SEQ00 if k == "P2" else TR_SEQ00 for k in sk.CALIB_KEYS})
    assert layout.stereo_depth_path("00", 5) == tmp_path / "depth" / "sequences" / "00" / "000005.npy"
    frame = C.read_semantickitti_frame(layout, "00", 5)
    np.testing.assert_array_equal(frame["image"], image)
    np.testing.assert_allclose(frame["Tr"], TR_SEQ00, rtol=1e-12)
    out = C.camera_inputs(frame["image"], frame["stereo_depth_raw"], frame["P2"], frame["Tr"], size, train=False)

    r = 160 / 311
    dims, crop_h = (int(311 * r), int(96 * r)), int(96 * r) - 48
    box = (0, crop_h, 160, crop_h + 48)
    ref = Image.open(layout.image_path("00", 5)).convert("RGB").resize(dims, Image.BICUBIC).crop(box)
    ref = (np.asarray(ref, np.float64) / 255 - MEAN) / STD
    np.testing.assert_allclose(out["img"], ref, rtol=0, atol=2e-6)
    ref_d = np.asarray(
        Image.fromarray(np.load(layout.stereo_depth_path("00", 5))).resize(dims, Image.BICUBIC).crop(box)
    )
    np.testing.assert_array_equal(out["stereo_depth"], ref_d)
    np.testing.assert_array_equal(out["post_trans"][0], [0, -crop_h, 0])


# -------------------------------------------------------------------------------------------------- colour jitter


def test_color_jitter_draws_in_range_random_order_seeded_and_train_only():
    draws = [C.sample_color_jitter(np.random.default_rng(s)) for s in range(40)]
    for order, factors in draws:
        assert sorted(order) == [0, 1, 2] and all(0.6 <= f <= 1.4 for f in factors)
    assert len({order for order, _ in draws}) >= 4  # the order is drawn, not fixed
    assert C.sample_color_jitter(np.random.default_rng(7)) == draws[7]
    assert C.sample_color_jitter(np.random.default_rng(0), (0.4, 0.0, 0.4))[1][1] is None  # strength 0: op off

    img = np.random.default_rng(1).integers(0, 256, (30, 100, 3), dtype=np.uint8)
    depth = np.ones((30, 100), np.float32)
    size = (16, 48)
    test = C.camera_inputs(img, depth, P2_SEQ00, TR_SEQ00, size, train=False, jitter_rng=np.random.default_rng(0))
    aug = C.sample_augmentation(30, 100, size, train=False)
    np.testing.assert_array_equal(test["img"], C.normalize_image(C.transform_image(img, aug)))  # no jitter in test
    a = C.camera_inputs(img, depth, P2_SEQ00, TR_SEQ00, size, train=True, jitter_rng=np.random.default_rng(5))
    b = C.camera_inputs(img, depth, P2_SEQ00, TR_SEQ00, size, train=True, jitter_rng=np.random.default_rng(5))
    c = C.camera_inputs(img, depth, P2_SEQ00, TR_SEQ00, size, train=True, jitter_rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a["img"], b["img"])
    assert not np.array_equal(a["img"], c["img"]) and not np.array_equal(a["img"], test["img"])
    np.testing.assert_array_equal(a["stereo_depth"], test["stereo_depth"])  # the depth is never jittered
    # the jitter is torchvision's PIL path: ImageEnhance Brightness / Contrast / Color in the drawn order
    order, factors = C.sample_color_jitter(np.random.default_rng(5))
    ref = C.transform_image(img, aug)
    for i in order:
        ref = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)[i](ref).enhance(factors[i])
    np.testing.assert_array_equal(a["img"], C.normalize_image(ref))
    with pytest.raises(ValueError, match="jitter_rng"):
        C.camera_inputs(img, depth, P2_SEQ00, TR_SEQ00, size, train=True)


# ------------------------------------------------------------------------------------- LiDAR-projected targets


def _official_scatter(uvd: np.ndarray, labels: np.ndarray, h: int, w: int):
    """CreateDepthFromLiDAR's fill: valid points sorted by depth descending, written in that order (last wins)."""
    depth, sem = np.zeros((h, w)), np.full((h, w), 255)
    ok = (uvd[:, 0] >= 0) & (uvd[:, 1] >= 0) & (uvd[:, 0] <= w - 1) & (uvd[:, 1] <= h - 1) & (uvd[:, 2] > 0)
    for i in np.flatnonzero(ok)[np.argsort(-uvd[ok, 2], kind="stable")]:
        r, c = int(np.round(uvd[i, 1])), int(np.round(uvd[i, 0]))
        depth[r, c], sem[r, c] = uvd[i, 2], labels[i]
    return depth, sem


def test_lidar_depth_targets_on_hand_made_points():
    # KITTI axes: camera = (-y, -z, x) of the velodyne frame; a 100x40 camera with f = 100 at (50, 20)
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)
    p2 = np.array([[100, 0, 50, 0], [0, 100, 20, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
    img, depth = _grey(40, 100), np.zeros((40, 100), np.float32)
    cam = C.camera_inputs(img, depth, p2, tr, (20, 50), train=False)  # r = 0.5, crop_h = 0
    args = [cam[k] for k in ("rots", "trans", "intrins", "post_rots", "post_trans")]
    pts = np.array([
        [10, 0, 0, 0.1],     # straight ahead: raw (50, 20) -> pixel (u, v) = (25, 10), depth 10
        [20, 0, 0, 0.1],     # same pixel, further: the nearer one wins
        [8, -0.8, 0.4, 0.1],  # raw (60, 15) -> (30, 7.5) -> row round(7.5) = 8 (half to even), depth 8
        [-10, 0, 0, 0.1],    # behind the camera
        [10, 10, 0, 0.1],    # left of the image
    ], np.float32)  # fmt: skip
    labels = np.array([1, 9, 13, 5, 6], np.uint8)
    gt_d, gt_s = C.lidar_depth_targets(pts, labels, *args, (20, 50))
    assert gt_d.shape == gt_s.shape == (20, 50) and gt_d.dtype == np.float32 and gt_s.dtype == np.uint8
    assert np.count_nonzero(gt_d) == 2 and np.count_nonzero(gt_s != 255) == 2
    assert gt_d[10, 25] == pytest.approx(10) and gt_s[10, 25] == 1
    assert gt_d[8, 30] == pytest.approx(8) and gt_s[8, 30] == 13
    _, none = C.lidar_depth_targets(pts, None, *args, (20, 50))
    assert (none == 255).all()

    # many random points, several per pixel: the same maps as the official sort-and-scatter
    rng = np.random.default_rng(0)
    n = 3000
    pts = np.column_stack([rng.uniform(-5, 40, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n), rng.random(n)])
    labels = rng.integers(0, 20, n).astype(np.uint8)
    gt_d, gt_s = C.lidar_depth_targets(pts.astype(np.float32), labels, *args, (20, 50))
    cam_pts = (pts[:, :3].astype(np.float32) - args[1][0]) @ np.linalg.inv(args[0][0]).T
    hom = np.column_stack([cam_pts, np.ones(n)]) @ args[2][0].T
    uvd = np.column_stack([hom[:, :2] / hom[:, 2:3] * 0.5, hom[:, 2]])
    ref_d, ref_s = _official_scatter(uvd, labels, 20, 50)
    assert np.count_nonzero(ref_d) > 50
    np.testing.assert_allclose(gt_d, ref_d, rtol=1e-5)
    np.testing.assert_array_equal(gt_s, ref_s)


def test_point_labels_use_the_learning_map_as_is():
    raw = np.array([0, 1, 10, 52, 99, 252, 60, 81])
    np.testing.assert_array_equal(C.point_labels_to_learning(raw), [0, 0, 1, 0, 0, 1, 9, 19])
    with pytest.raises(ValueError, match=r"f\.label.*raw ids \[2\]"):
        C.point_labels_to_learning(np.array([10, 2]), source="f.label")


# ---------------------------------------------------------------------------------------------------- pipeline

SMALL = (16, 16, 8)
SMALL_PCR = (0.0, -25.6, -2.0, 3.2, -22.4, -0.4)


def camera_scene(index: int) -> dict:
    """A deterministic raw camera record (module level: picklable)."""
    rng = np.random.default_rng(50 + index)
    return {
        "labels": rng.choice(np.array([0, 1, 9, 255], np.uint8), size=SMALL),
        "points": np.column_stack([rng.uniform(2, 30, (200, 3)) * [1, 0.3, 0.05], rng.random(200)]).astype(np.float32),
        "point_labels": rng.integers(0, 20, 200).astype(np.uint8),
        "image": rng.integers(0, 256, (37, 124, 3), dtype=np.uint8),
        "stereo_depth_raw": rng.uniform(0, 50, (37, 124)).astype(np.float32),
        "P2": P2_SEQ00 * [[0.1], [0.1], [1], [1]],
        "Tr": TR_SEQ00,
    }


def camera_config(**kw) -> P.PipelineConfig:
    base = dict(batch_size=2, point_cloud_range=SMALL_PCR, occ_size=SMALL, seed=3, read_threads=1,
                prefetch_buffer_size=2, camera_input_size=(16, 48), color_jitter=True)  # fmt: skip
    return P.PipelineConfig(**{**base, **kw})


def test_camera_pipeline_batches_and_resumes_the_jitter_exactly():
    src = P.GeneratorSource(camera_scene, 6, name="camera")
    pipe = P.InputPipeline(src, camera_config(depth_targets=True))
    first = next(pipe)
    assert set(first) == set(P.CAMERA_BATCH_KEYS) | set(P.DEPTH_TARGET_KEYS)
    shapes = {"img": (2, 16, 48, 3), "rots": (2, 1, 3, 3), "trans": (2, 1, 3), "intrins": (2, 1, 4, 4),
              "post_rots": (2, 1, 3, 3), "post_trans": (2, 1, 3), "bda": (2, 4, 4), "stereo_depth": (2, 16, 48),
              "gt_depths": (2, 16, 48), "gt_semantics": (2, 16, 48), "labels": (2, *SMALL)}  # fmt: skip
    assert {k: first[k].shape for k in shapes} == shapes
    assert first["img"].dtype == np.float32 and first["gt_semantics"].dtype == np.uint8
    state = pipe.iterator_state()
    after = [next(pipe) for _ in range(2)]
    again = P.InputPipeline(src, camera_config(depth_targets=True))
    again.restore(json.loads(json.dumps(state)))
    for a, b in zip(after, [next(again) for _ in range(2)], strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # the jitter is on (train) and comes from the per-record rng: a test pipeline gives other, unjittered images
    plain = next(P.InputPipeline(src, camera_config(color_jitter=False)))
    assert set(plain) == set(P.CAMERA_BATCH_KEYS)
    assert not np.array_equal(plain["img"], first["img"])
    np.testing.assert_array_equal(plain["stereo_depth"], first["stereo_depth"])


def test_camera_config_checks_and_old_states_restore():
    with pytest.raises(ValueError, match="color_jitter: needs camera_input_size"):
        P.PipelineConfig(color_jitter=True)
    with pytest.raises(ValueError, match="flip_y"):
        camera_config(flip_y=True)
    with pytest.raises(ValueError, match="input_size"):
        camera_config(camera_input_size=(16, 0))
    assert camera_config(camera_input_size=[16, 48]).camera_input_size == (16, 48)
    saved = {k: v for k, v in P._config_json(P.PipelineConfig()).items() if k not in P._ADDED_FIELDS}
    assert P._with_added_keys(saved) == P._config_json(P.PipelineConfig())
    lidar_only = P.GeneratorSource(lambda i: {"labels": np.zeros(SMALL, np.uint8)}, 2, name="nocam")
    with pytest.raises(ValueError, match="raw camera fields"):
        next(P.InputPipeline(lidar_only, camera_config(color_jitter=False)))


def _camera_tree(root, *, calib=True, image=True, image_hw=(37, 124)):
    layout = sk.SemanticKittiLayout(root, grid_shape=SMALL)
    rec = camera_scene(0)
    layout.write_frame("08", 0, raw_label=np.zeros(SMALL, np.uint16), invalid=np.zeros(SMALL),
                       occupancy=np.zeros(SMALL), points=rec["points"])  # fmt: skip
    sk.write_point_labels(layout.point_label_path("08", 0), np.full(200, 252))
    if calib:
        sk.write_calib(layout.calib_path("08"), {k: rec["P2"] if k == "P2" else rec["Tr"] for k in sk.CALIB_KEYS})
    if image:
        layout.image_path("08", 0).parent.mkdir(parents=True)
        Image.fromarray(rec["image"][: image_hw[0], : image_hw[1]]).save(layout.image_path("08", 0))
    layout.stereo_depth_path("08", 0).parent.mkdir(parents=True)
    np.save(layout.stereo_depth_path("08", 0), rec["stereo_depth_raw"])
    return layout, rec


def test_semantickitti_camera_source_records_and_frame_named_errors(tmp_path):
    layout, rec = _camera_tree(tmp_path / "ok")
    src = P.SemanticKittiCameraSource(layout.root, ["08"], grid_shape=SMALL, with_points=True)
    r = src[0]
    assert {"image", "stereo_depth_raw", "P2", "Tr", "points", "point_labels", "labels"} <= set(r)
    np.testing.assert_array_equal(r["image"], rec["image"])
    assert (r["point_labels"] == 1).all() and len(r["point_labels"]) == len(r["points"]) == 200  # raw 252 -> car
    batch = next(P.InputPipeline(src, camera_config(batch_size=1, depth_targets=True)))
    assert batch["img"].shape == (1, 16, 48, 3) and "points" not in batch
    assert set(np.unique(batch["gt_semantics"])) <= {1, 255}
    assert "SemanticKittiCameraSource" in repr(src) and "points=True" in repr(src)
    no_pts = P.SemanticKittiCameraSource(layout.root, ["08"], grid_shape=SMALL)
    assert "points" not in no_pts[0] and "point_labels" not in no_pts[0]

    missing, _ = _camera_tree(tmp_path / "missing", image=False)
    with pytest.raises(FileNotFoundError, match=r"image_2/000000\.png.*frame 08/000000"):
        P.SemanticKittiCameraSource(missing.root, ["08"], grid_shape=SMALL)
    other, _ = _camera_tree(tmp_path / "other", image_hw=(36, 124))
    with pytest.raises(ValueError, match=r"000000\.npy.*frame 08/000000.*\(36, 124\), got \(37, 124\)"):
        P.SemanticKittiCameraSource(other.root, ["08"], grid_shape=SMALL)[0]


def test_truncated_png_is_refused_even_when_pil_would_decode_it(tmp_path):
    path = tmp_path / "000000.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)).save(path)
    np.testing.assert_array_equal(C.read_image(path).shape, (6, 8, 3))
    path.write_bytes(path.read_bytes()[:-12])  # without IEND: PIL alone reads it
    with pytest.raises(ValueError, match=r"000000\.png' \(frame 08/000000\) is truncated.*no PNG end chunk"):
        C.read_image(path, frame="08/000000")


def test_kitti360_camera_source_pads_the_top_rows(tmp_path):
    """A KITTI-360 tree at 1/8 scale: a 47x176 image at input (48, 176) gets 1 black row on top (8 at 376x1408)."""
    layout = k360.Kitti360Layout(tmp_path, grid_shape=SMALL)
    drive = k360.drive_name(9)
    sk.write_label(layout.voxel_path(drive, 0, "label"), np.zeros(SMALL, np.uint16))
    sk.write_bitfile(layout.voxel_path(drive, 0, "invalid"), np.zeros(SMALL))
    sk.write_bitfile(layout.voxel_path(drive, 0, "bin"), np.zeros(SMALL))
    image = np.random.default_rng(0).integers(0, 256, (47, 176, 3), dtype=np.uint8)
    layout.image_path(drive, 0).parent.mkdir(parents=True)
    Image.fromarray(image).save(layout.image_path(drive, 0))
    with pytest.raises(FileNotFoundError, match=r"stereo depth file .*sequences/2013_05_28_drive_0009_sync/000000"):
        P.Kitti360CameraSource(tmp_path, [9], grid_shape=SMALL)
    layout.stereo_depth_path(drive, 0).parent.mkdir(parents=True)
    np.save(layout.stereo_depth_path(drive, 0), np.full((47, 176), 5.0, np.float32))
    src = P.Kitti360CameraSource(tmp_path, [9], grid_shape=SMALL)
    rec = src[0]
    np.testing.assert_array_equal(rec["P2"], k360.P2)
    np.testing.assert_allclose(rec["Tr"] @ k360.CAM2VELO, np.eye(4), atol=1e-12)
    assert rec["Tr"][3].tolist() == [0, 0, 0, 1] and rec["sequence"] == 9
    batch = next(P.InputPipeline(src, camera_config(batch_size=1, color_jitter=False, camera_input_size=(48, 176))))
    np.testing.assert_array_equal(batch["post_trans"][0, 0], [0, 1, 0])
    np.testing.assert_allclose(batch["img"][0, 0], np.broadcast_to(BLACK, (176, 3)), atol=1e-6)
    np.testing.assert_array_equal(batch["img"][0, 1:], C.normalize_image(image)[:47])
    assert (batch["stereo_depth"][0, 0] == 0).all() and (batch["stereo_depth"][0, 1:] == 5).all()
