"""SSCBench-KITTI-360: maps through the target rule, invalid encodings, layout, preprocessed labels, calib."""

from __future__ import annotations

import numpy as np
import pytest

from voxdet_jax.data import kitti360 as k3
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.labels import KITTI360

SMALL = (8, 8, 4)
N = 8 * 8 * 4


def test_target_rule_clears_invalid_on_labelled_voxels():
    raw = np.zeros(SMALL, np.uint16)
    inv = np.zeros(SMALL, np.uint8)
    raw[0, 0, :] = [10, 52, 71, 0]  # car, other-structure (kept in KITTI-360), trunk (-> 255), empty
    inv[0, 0, :] = 1  # all four marked invalid
    raw[1, 0, 0] = 99
    t = k3.make_target(raw, inv)
    # labelled voxels lose their invalid flag (SSCBench); the empty invalid one becomes 255
    np.testing.assert_array_equal(t[0, 0], [1, 17, 255, 255])
    assert t[1, 0, 0] == 18 and t[2, 2, 2] == 0
    # SemanticKITTI rule for contrast: invalid wins everywhere
    np.testing.assert_array_equal(sk.make_target(raw, inv)[0, 0], [255, 255, 255, 255])
    ids = np.arange(19)
    raw_ids = np.asarray(KITTI360.learning_map_inv)[ids].astype(np.uint16).reshape(1, 1, 19)
    np.testing.assert_array_equal(k3.make_target(raw_ids, None)[0, 0], ids)


def test_voxel_mask_encodings(tmp_path):
    rng = np.random.default_rng(0)
    mask = (rng.random(SMALL) < 0.4).astype(np.uint8)
    (tmp_path / "a.invalid").write_bytes(mask.tobytes())  # one byte per voxel (SSCBench)
    sk.write_bitfile(tmp_path / "b.invalid", mask)  # bit-packed (SemanticKITTI)
    np.testing.assert_array_equal(k3.read_voxel_mask(tmp_path / "a.invalid", SMALL), mask)
    np.testing.assert_array_equal(k3.read_voxel_mask(tmp_path / "b.invalid", SMALL), mask)
    np.testing.assert_array_equal(k3.read_voxel_mask(tmp_path / "a.invalid", SMALL, encoding="bytes"), mask)
    with pytest.raises(ValueError, match=r"b\.invalid. \(bytes\): expected 256 bytes, found 32"):
        k3.read_voxel_mask(tmp_path / "b.invalid", SMALL, encoding="bytes")
    (tmp_path / "c.invalid").write_bytes(b"\0" * 100)
    with pytest.raises(ValueError, match=r"c\.invalid.*256 bytes.*32 bytes.*found 100"):
        k3.read_voxel_mask(tmp_path / "c.invalid", SMALL)


def test_layout_frames_targets_and_preprocessed(tmp_path):
    layout = k3.Kitti360Layout(tmp_path, label_root=tmp_path / "labels", grid_shape=SMALL)
    drive = k3.SPLITS["test"][0]
    assert drive == "2013_05_28_drive_0009_sync" == k3.drive_name(9)
    raw = np.zeros(SMALL, np.uint16)
    raw[0] = 40
    inv = np.zeros(SMALL, np.uint8)
    inv[0, 0, 0] = inv[5, 5, 1] = 1
    for f in (0, 5):
        sk.write_label(layout.voxel_path(drive, f, "label"), raw)
        layout.voxel_path(drive, f, "invalid").write_bytes(inv.tobytes())
        sk.write_bitfile(layout.voxel_path(drive, f, "bin"), raw > 0)
    assert layout.frames(9) == ["000000", "000005"]
    assert layout.frame_list("test") == [(drive, "000000"), (drive, "000005")]
    t = layout.load_target(drive, 5)
    assert t[0, 0, 0] == 7 and t[5, 5, 1] == 255 and t[3, 3, 3] == 0
    np.testing.assert_array_equal(layout.load_input_occupancy(drive, 0), (raw > 0).astype(np.uint8))
    assert layout.velodyne_path(drive, 5).name == "0000000005.bin"
    assert layout.image_path(drive, 5).parts[-3:] == ("image_00", "data_rect", "000005.png")

    p = layout.preprocessed_path(drive, 5)
    p.parent.mkdir(parents=True)
    np.save(p, t.astype(np.float32))
    np.testing.assert_array_equal(layout.load_preprocessed(drive, 5), t)
    np.save(p, np.full(SMALL, 20, np.float32))  # a nuScenes-style id (SSCBench issue #9)
    with pytest.raises(ValueError, match=r"values \[20\].*kitti360\.yaml"):
        layout.load_preprocessed(drive, 5)
    with pytest.raises(FileNotFoundError, match="0006_sync/voxels"):
        layout.frame_list("val")


def test_hard_coded_calibration():
    c = k3.calib()
    np.testing.assert_allclose(c["Tr"] @ k3.CAM2VELO, np.eye(4), atol=1e-12)
    baseline = c["P3"][0, 3] / -c["P3"][0, 0] - c["P2"][0, 3] / -c["P2"][0, 0]
    assert baseline == pytest.approx(0.5942, abs=1e-4)
    assert k3.P2[0, 0] == 552.554261 and k3.P2[1, 2] == 238.769549
    with pytest.raises(ValueError):
        k3.P2[0, 0] = 1.0
    assert k3.SPLITS["train"][-1] == "2013_05_28_drive_0010_sync" and len(k3.SPLITS["train"]) == 7
