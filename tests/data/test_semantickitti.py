"""SemanticKITTI readers/writers: bit order and C order from hand-built bytes, round trips, size errors."""

from __future__ import annotations

import numpy as np
import pytest

from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.labels import SEMANTIC_KITTI

N = 256 * 256 * 32


def flat(i, j, k):
    return (i * 256 + j) * 32 + k


def test_bitfile_from_hand_built_bytes(tmp_path):
    voxels = [(0, 0, 0), (0, 0, 7), (1, 2, 3), (255, 255, 31), (128, 10, 20)]
    buf = bytearray(N // 8)
    for v in voxels:
        n = flat(*v)
        buf[n // 8] |= 1 << (7 - n % 8)  # first voxel in the MOST significant bit
    assert buf[0] == 0x81 and buf[-1] == 0x01
    p = tmp_path / "000000.bin"
    p.write_bytes(bytes(buf))
    vol = sk.read_bitfile(p)
    assert vol.shape == (256, 256, 32) and vol.dtype == np.uint8
    assert int(vol.sum()) == len(voxels)
    for v in voxels:
        assert vol[v] == 1
    # the writer produces exactly these bytes
    out = tmp_path / "out.invalid"
    sk.write_bitfile(out, vol)
    assert out.read_bytes() == bytes(buf)


def test_label_from_hand_built_bytes(tmp_path):
    buf = bytearray(2 * N)
    entries = {(0, 0, 1): 0x0102, (3, 200, 31): 252, (255, 0, 0): 40}
    for v, val in entries.items():
        n = flat(*v)
        buf[2 * n] = val & 0xFF  # little endian
        buf[2 * n + 1] = val >> 8
    p = tmp_path / "000005.label"
    p.write_bytes(bytes(buf))
    lab = sk.read_label(p)
    assert lab.dtype == np.uint16 and lab.shape == (256, 256, 32)
    for v, val in entries.items():
        assert lab[v] == val
    assert int((lab != 0).sum()) == len(entries)
    sk.write_label(tmp_path / "rt.label", lab)
    assert (tmp_path / "rt.label").read_bytes() == bytes(buf)


def test_pack_unpack_round_trip_and_numpy_equivalence():
    rng = np.random.default_rng(0)
    vol = (rng.random((16, 8, 4)) < 0.3).astype(np.uint8)
    packed = sk.pack_bits(vol)
    assert packed.shape == (64,)
    np.testing.assert_array_equal(sk.unpack_bits(packed, (16, 8, 4)), vol)
    # reference unpack written like the api's (shifts per bit position)
    ref = np.zeros(packed.size * 8, np.uint8)
    for b in range(8):
        ref[b::8] = (packed >> (7 - b)) & 1
    np.testing.assert_array_equal(ref.reshape(16, 8, 4), vol)
    # values > 0 count as 1
    np.testing.assert_array_equal(sk.unpack_bits(sk.pack_bits(vol * 7), (16, 8, 4)), vol)
    with pytest.raises(ValueError, match="multiple of 8"):
        sk.pack_bits(np.zeros(7))


def test_truncated_and_wrong_size_files_name_file_and_size(tmp_path):
    p = tmp_path / "000000.bin"
    p.write_bytes(b"\0" * 1000)
    with pytest.raises(ValueError, match=r"000000\.bin.*truncated.*262144 bytes.*1000"):
        sk.read_bitfile(p)
    q = tmp_path / "000000.label"
    q.write_bytes(b"\0" * (2 * N + 2))
    with pytest.raises(ValueError, match=r"000000\.label.*too large.*4194304"):
        sk.read_label(q)
    with pytest.raises(FileNotFoundError, match="nope.invalid"):
        sk.read_bitfile(tmp_path / "nope.invalid")
    v = tmp_path / "v.bin"
    v.write_bytes(b"\0" * 17)
    with pytest.raises(ValueError, match=r"v\.bin.*multiple of 16"):
        sk.read_points(v)
    layout = sk.SemanticKittiLayout(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="voxels"):
        layout.frames("08")
    with pytest.raises(FileNotFoundError, match="sequences"):
        layout.frame_list("train")


def test_points_calib_poses_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(100, 4)).astype(np.float32)
    sk.write_points(tmp_path / "p.bin", pts)
    assert (tmp_path / "p.bin").stat().st_size == 100 * 16
    np.testing.assert_array_equal(sk.read_points(tmp_path / "p.bin"), pts)

    calib = {k: rng.normal(size=(3, 4)) for k in sk.CALIB_KEYS}
    sk.write_calib(tmp_path / "calib.txt", calib)
    # a blank line ends the reader (MonoScene/VoxDet behaviour); junk after it is ignored
    with open(tmp_path / "calib.txt", "a") as f:
        f.write("\nnot a calib line\n")
    got = sk.read_calib(tmp_path / "calib.txt")
    for k in sk.CALIB_KEYS:
        assert got[k].shape == (4, 4)
        np.testing.assert_allclose(got[k][:3], calib[k], rtol=1e-12)
        np.testing.assert_array_equal(got[k][3], [0, 0, 0, 1])
    (tmp_path / "bad.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match=r"bad\.txt.*12 numbers"):
        sk.read_calib(tmp_path / "bad.txt")

    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 1.5, 3.0]
    sk.write_poses(tmp_path / "poses.txt", poses)
    np.testing.assert_allclose(sk.read_poses(tmp_path / "poses.txt"), poses)
    tr = _pad(rng.normal(size=(3, 4)))
    np.testing.assert_allclose(sk.poses_in_velodyne(poses, tr)[1], np.linalg.inv(tr) @ poses[1] @ tr)


def _pad(m):
    out = np.eye(4)
    out[:3] = m
    return out


def test_point_labels(tmp_path):
    sem = np.array([10, 40, 252], np.uint16)
    inst = np.array([0, 3, 65535], np.uint16)
    sk.write_point_labels(tmp_path / "l.label", sem, inst)
    raw = np.fromfile(tmp_path / "l.label", "<u4")
    np.testing.assert_array_equal(raw, [10, (3 << 16) | 40, (65535 << 16) | 252])
    s, i = sk.read_point_labels(tmp_path / "l.label", num_points=3)
    np.testing.assert_array_equal(s, sem)
    np.testing.assert_array_equal(i, inst)
    with pytest.raises(ValueError, match="expected 16 bytes"):
        sk.read_point_labels(tmp_path / "l.label", num_points=4)


def test_layout_frames_targets(tmp_path):
    shape = (8, 8, 4)
    layout = sk.SemanticKittiLayout(tmp_path, grid_shape=shape)
    rng = np.random.default_rng(2)
    raws = {}
    for seq in ("00", "08"):
        for f in (0, 5, 10):
            raw = rng.choice(np.array([0, 1, 10, 40, 52, 252, 99, 81], np.uint16), size=shape)
            inv = (rng.random(shape) < 0.2).astype(np.uint8)
            layout.write_frame(seq, f, raw_label=raw, invalid=inv, occupancy=raw > 0, points=np.zeros((3, 4)))
            raws[(seq, f)] = (raw, inv)
    # a velodyne scan without SSC files is not a frame
    sk.write_points(layout.velodyne_path("08", 1), np.zeros((2, 4), np.float32))
    assert layout.frames("08") == ["000000", "000005", "000010"]
    assert layout.frame_list("val") == [("08", "000000"), ("08", "000005"), ("08", "000010")]
    assert layout.frame_list("train")[0] == ("00", "000000")
    assert layout.frame_list(["8"]) == layout.frame_list("val")
    raw, inv = raws[("08", 5)]
    tgt = layout.load_target("08", "000005")
    assert tgt.dtype == np.uint8
    expected = SEMANTIC_KITTI.remap_lut[raw]
    expected[inv == 1] = 255
    np.testing.assert_array_equal(tgt, expected)
    assert set(np.unique(tgt)) <= {0, 1, 9, 19, 255}
    np.testing.assert_array_equal(layout.load_input_occupancy("08", 5), (raw > 0).astype(np.uint8))
    with pytest.raises(ValueError, match="raw_label"):
        layout.write_frame("08", 15, raw_label=np.zeros((2, 2, 2), np.uint16))


def test_splits():
    assert sk.SPLITS["val"] == ("08",)
    assert len(sk.SPLITS["train"]) == 10 and "08" not in sk.SPLITS["train"]
    assert sk.SPLITS["test"] == tuple(f"{i}" for i in range(11, 22))


def test_instances_round_trip_and_errors(tmp_path):
    grid = (4, 6, 8)
    inst = np.zeros(grid, np.int32)
    inst[1, 2, 3], inst[3, 5, 7], inst[0, 0, 0] = 7, 65535, 1
    layout = sk.SemanticKittiLayout(tmp_path, grid_shape=grid)
    layout.write_frame("08", 5, instances=inst)
    path = layout.voxel_path("08", 5, "inst")
    data = path.read_bytes()
    assert len(data) == 2 * inst.size and data[:2] == b"\x01\x00"  # uint16 little-endian, .label's voxel order
    n = (1 * 6 + 2) * 8 + 3
    assert data[2 * n : 2 * n + 2] == (7).to_bytes(2, "little")
    got = layout.load_instances("08", 5)
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, inst)
    with pytest.raises(ValueError, match="fit uint16"):
        sk.write_instances(tmp_path / "x.inst", inst + 65535)
    with pytest.raises(ValueError, match="integer"):
        sk.write_instances(tmp_path / "x.inst", inst.astype(np.float32))
    with pytest.raises(ValueError, match=r"000005\.inst.*expected 768 bytes"):
        sk.read_instances(path, (4, 6, 16))
    with pytest.raises(FileNotFoundError, match="nope.inst"):
        sk.read_instances(tmp_path / "nope.inst", grid)
