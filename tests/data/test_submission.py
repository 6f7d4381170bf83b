"""Predictions as raw uint16 ids and the CodaLab zip (directory entries, exact file set, sizes)."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data import submission as sub
from voxdet_jax.data.labels import SEMANTIC_KITTI

SMALL = (8, 8, 4)


def test_prediction_round_trip_full_grid(tmp_path):
    rng = np.random.default_rng(0)
    pred = rng.integers(0, 20, size=(256, 256, 32)).astype(np.uint8)
    path = sub.write_prediction(tmp_path, 11, 5, pred)
    assert path == tmp_path / "sequences" / "11" / "predictions" / "000005.label"
    assert path.stat().st_size == 2 * 256 * 256 * 32
    raw = np.fromfile(path, "<u2").reshape(256, 256, 32)
    np.testing.assert_array_equal(raw, np.asarray(SEMANTIC_KITTI.learning_map_inv)[pred])
    assert raw[pred == 1].min() == 10  # car is written as raw 10, never as raw 1 (outlier)
    np.testing.assert_array_equal(sub.read_prediction(path), pred)
    np.testing.assert_array_equal(sub.read_prediction(path, None), raw)


def test_prediction_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="255"):
        sub.write_prediction(tmp_path, 11, 0, np.full(SMALL, 255, np.uint8), grid_shape=SMALL)
    with pytest.raises(ValueError, match="prediction: expected shape"):
        sub.write_prediction(tmp_path, 11, 0, np.zeros((4, 4, 4), np.uint8), grid_shape=SMALL)
    assert not (tmp_path / "sequences").exists()


def _dataset(root, seqs=("11", "12"), frames=(0, 5)):
    layout = sk.SemanticKittiLayout(root, grid_shape=SMALL)
    for s in seqs:
        for f in frames:
            sk.write_bitfile(layout.voxel_path(s, f, "bin"), np.ones(SMALL))
    return layout


def test_submission_zip_entries_and_validation(tmp_path):
    data = tmp_path / "dataset"
    _dataset(data)
    pred = tmp_path / "pred"
    rng = np.random.default_rng(1)
    for s in ("11", "12"):
        for f in (0, 5):
            sub.write_prediction(pred, s, f, rng.integers(0, 20, SMALL), grid_shape=SMALL)
    # a stray file that must not end up in the zip
    (pred / "sequences" / "11" / "predictions" / "notes.txt").write_text("x")
    z = sub.make_submission_zip(
        pred, tmp_path / "out" / "sub.zip", dataset_root=data, sequences=["11", "12"],
        description={"name": "voxdet-jax", "pdf url": "-", "code url": "-"},
    )  # fmt: skip
    with zipfile.ZipFile(z) as zf:
        names = [i.filename for i in zf.infolist()]
        desc = zf.read("description.txt").decode()
        sizes = {i.filename: i.file_size for i in zf.infolist()}
    assert names[:5] == ["sequences/", "sequences/11/", "sequences/11/predictions/", "sequences/12/",
                         "sequences/12/predictions/"]  # fmt: skip
    labels = sorted(n for n in names if n.endswith(".label"))
    assert labels == [f"sequences/{s}/predictions/{f}.label" for s in ("11", "12") for f in ("000000", "000005")]
    assert all(sizes[n] == 2 * 8 * 8 * 4 for n in labels)
    assert set(names) == {*names[:5], *labels, "description.txt"}
    assert "name: voxdet-jax" in desc
    assert sub.validate_submission_zip(z, data, sequences=["11", "12"]) == 4
    assert not list((tmp_path / "out").glob(".*tmp"))


def test_submission_missing_prediction_and_bad_zips(tmp_path):
    data = tmp_path / "dataset"
    _dataset(data)
    pred = tmp_path / "pred"
    sub.write_prediction(pred, "11", 0, np.zeros(SMALL, np.uint8), grid_shape=SMALL)
    with pytest.raises(ValueError, match=r"missing prediction .*000005\.label"):
        sub.make_submission_zip(pred, tmp_path / "s.zip", dataset_root=data, sequences=["11", "12"])
    assert not (tmp_path / "s.zip").exists()
    with pytest.raises(ValueError, match=r"\.zip"):
        sub.make_submission_zip(pred, tmp_path / "s.tar", sequences=["11"])
    # a zip without the directory entries is rejected, as by the official validator
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(bad, "w") as zf:
        zf.write(sub.prediction_path(pred, "11", 0), "sequences/11/predictions/000000.label")
    with pytest.raises(ValueError, match=r"directory entry 'sequences/' missing.*000005\.label' is missing"):
        sub.validate_submission_zip(bad, data, sequences=["11"])
    # a wrong-size label is named with both counts
    wrong = tmp_path / "wrong.zip"
    with zipfile.ZipFile(wrong, "w") as zf:
        for d in ("sequences/", "sequences/11/", "sequences/11/predictions/"):
            zf.writestr(zipfile.ZipInfo(d), b"")
        zf.writestr("sequences/11/predictions/000000.label", b"\0" * 10)
        zf.writestr("sequences/11/predictions/000005.label", b"\0" * 512)
        zf.writestr("sequences/11/predictions/000010.label", b"\0" * 512)
    with pytest.raises(ValueError, match=r"000000\.label' should have 256 labels, found 5.*unneeded.*000010"):
        sub.validate_submission_zip(wrong, data, sequences=["11"])


def test_synth_test_sequences_hold_no_ground_truth_and_their_zip_validates(tmp_path):
    """`synth` writes the test sequences 11..21 as the public test set has them (voxels/*.bin, velodyne): the
    official validator counts every entry of voxels/ as a needed prediction, so a .label/.invalid/.occluded
    there made it reject the zip ("unneeded predictions") while this validator accepted it."""
    from voxdet_jax.data.synthetic import write_sequences

    grid = (32, 32, 16)
    spec = ",".join(f"{s}:1" for s in sub.TEST_SEQUENCES) + ",08:1"
    write_sequences(tmp_path / "ds", spec, progress=False, grid_shape=grid, num_scan_positions=1, faults=True)
    seq = tmp_path / "ds" / "sequences"
    assert sorted(p.name for p in (seq / "11" / "voxels").iterdir()) == ["000000.bin"]
    assert (seq / "11" / "velodyne" / "000000.bin").stat().st_size > 0
    suffixes = {".bin", ".label", ".invalid", ".occluded", ".npz", ".inst"}
    assert {p.suffix for p in (seq / "08" / "voxels").iterdir()} == suffixes
    for s in sub.TEST_SEQUENCES:
        sub.write_prediction(tmp_path / "pred", s, 0, np.zeros(grid, np.uint8), grid_shape=grid)
    z = sub.make_submission_zip(tmp_path / "pred", tmp_path / "s.zip", dataset_root=tmp_path / "ds")
    assert sub.validate_submission_zip(z, tmp_path / "ds") == len(sub.TEST_SEQUENCES)
    # the same zip against a tree whose test sequences hold ground truth is rejected, as officially
    sk.SemanticKittiLayout(tmp_path / "ds", grid_shape=grid).write_frame(
        "11", 0, raw_label=np.zeros(grid, np.uint16), invalid=np.zeros(grid)
    )
    with pytest.raises(ValueError, match=r"unneeded predictions: 11 files for 13 needed names"):
        sub.validate_submission_zip(z, tmp_path / "ds")
    with pytest.raises(ValueError, match=r"11/voxels' holds 2 entries besides the \.bin files"):
        sub.make_submission_zip(tmp_path / "pred", tmp_path / "t.zip", dataset_root=tmp_path / "ds")
