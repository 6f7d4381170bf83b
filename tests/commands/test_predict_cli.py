"""``voxdet-jax predict``: what it checks before the forward pass (no ground truth needed, a writable ``--out``,
whether ``--submission`` can pass the official validator), and the batches it predicts.

The forward pass itself is replaced by a recorder here (``voxdet_jax.train.loop.predict``); the end-to-end run of
a test split is in ``tests/train/test_train.py::test_evaluate_and_predict_cli``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from voxdet_jax.cli import main
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.submission import TEST_SEQUENCES

ASSET = Path(__file__).resolve().parents[1] / "assets" / "previous_release" / "workdir"
GRID = (32, 32, 16)  # its file grid: 16x16x8 labels, label_downsample 2


def _scans_only(root: Path, sequences, grid=GRID) -> Path:
    """Frames 000000 holding only voxels/*.bin and a velodyne scan (a test sequence: no ground truth)."""
    layout = sk.SemanticKittiLayout(root, grid_shape=grid)
    for s in sequences:
        layout.write_frame(s, 0, occupancy=np.zeros(grid), points=np.array([[5, 0, 0, 0.5]], np.float32))
    return root


@pytest.fixture
def recorded(monkeypatch):
    """Calls that reached ``voxdet_jax.train.loop.predict`` (the restore and forward pass), recorded, not run."""
    from voxdet_jax.train import loop

    calls = []
    monkeypatch.setattr(loop, "predict", lambda *a, **k: calls.append((a, k)))
    return calls


@pytest.fixture
def workdir(tmp_path):
    shutil.copytree(ASSET, tmp_path / "wd")
    return tmp_path / "wd"


@pytest.mark.parametrize("split", ["11", "08", "11,12"])
def test_a_split_without_ground_truth_is_predicted(tmp_path, workdir, recorded, capsys, split):
    """Explicitly named test (or val) sequences need no .label/.invalid: predict reads none."""
    data = _scans_only(tmp_path / "ds", ["08", "11", "12"])
    argv = ["predict", "--ckpt", str(workdir), "--data", str(data), "--split", split, "--out", str(tmp_path / "p")]
    assert main(argv) == 0, capsys.readouterr().err
    assert len(recorded) == 1 and recorded[0][1]["split"] == split


def test_prediction_batches_read_no_labels(tmp_path):
    from voxdet_jax.configs import ExperimentConfig
    from voxdet_jax.train import data as data_lib
    from voxdet_jax.train.workdir import read_config

    data = _scans_only(tmp_path / "ds", ["08", "11"])
    for split in ("08", "11", "test"):
        d = read_config(ASSET)
        d["data"].update(root=str(data), val_split=split)
        batches = list(data_lib.prediction_batches(ExperimentConfig.from_dict(d)))
        assert [int(b["sequence"][0]) for b in batches] == ([8] if split == "08" else [11])
        assert batches[0]["point_mask"].sum() == 1 and not batches[0]["labels"].any()


def test_submission_of_a_non_test_split_warns_before_the_forward_pass(tmp_path, workdir, recorded, capsys):
    data = _scans_only(tmp_path / "ds", ["08", "11"])
    out = str(tmp_path / "p")
    assert main(["predict", "--ckpt", str(workdir), "--out", out, "--submission"]) == 0  # synthetic scenes: 08
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "voxdet-jax predict: warning: --submission" in err[0]
    assert "will reject submission.zip" in err[0] and "missing 11, 12, 13" in err[0] and "not test: 08" in err[0]
    assert main(["predict", "--ckpt", str(workdir), "--data", str(data), "--split", "11", "--out", out,
                 "--submission"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert "will reject submission.zip" in err and "missing 12, 13" in err and "not test" not in err
    assert len(recorded) == 2  # warned, and still predicted: the zip is for local checks


def test_submission_of_the_test_split_does_not_warn(tmp_path, workdir, recorded, capsys):
    data = _scans_only(tmp_path / "ds", TEST_SEQUENCES)
    argv = ["predict", "--ckpt", str(workdir), "--data", str(data), "--split", "test", "--out", str(tmp_path / "p")]
    assert main([*argv, "--submission"]) == 0
    assert capsys.readouterr().err == "" and len(recorded) == 1
