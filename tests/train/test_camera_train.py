"""The camera detector through the same commands as VoxDet-L: ``train`` on a synthetic camera tree written in the
official layout (``voxdet-jax synth --camera``: images, stereo depth, calibration), ``evaluate``, ``predict
--submission`` of the test sequences (the project's validator accepts the zip), the data checks before JAX, and
the depth pretraining's steps (traced, with its LiDAR depth and segmentation targets from the same tree).

The smallest camera model (preset ``tiny_camera_smoke``), 2 train steps: what is checked here is the
plumbing (batches, shardings, checkpoints, files); that the preset learns is ``tiny_camera_synthetic``'s job
(README, ``experiments/results``), and the numbers against torch are in ``tests/porting/test_parity_cli.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from voxdet_jax.cli import main
from voxdet_jax.data.submission import TEST_SEQUENCES

GRID = (32, 32, 16)  # the tree's grid: 16x16x8 labels with label_downsample 2
IMAGE_SIZE = (320, 97)  # rendered small (the transform resizes every image to the model's 64x96 anyway)


def _overrides(root) -> list[str]:
    sets = [
        "model.point_cloud_range=(0, -3.2, -2, 6.4, 3.2, 1.2)",  # the synthetic world of a 32x32x16 grid
        "data.label_downsample=2", "data.batch_size=2", "data.val_split=08", "train.steps=2",
        "train.eval_every=2", "train.checkpoint_every=2",
    ]  # fmt: skip
    return [a for s in sets for a in ("--set", s)] + ["--data", str(root)]


@pytest.fixture(scope="module")
def camera_tree(tmp_path_factory):
    from voxdet_jax.data.synthetic import write_sequences

    root = tmp_path_factory.mktemp("camera") / "kitti"
    spec = ",".join(["00:2", "08:1", *(f"{s}:1" for s in TEST_SEQUENCES)])
    write_sequences(root, spec, seed=0, progress=False, camera=True, image_size=IMAGE_SIZE, grid_shape=GRID)
    return root


@pytest.fixture(scope="module")
def camera_run(camera_tree, tmp_path_factory):
    work = tmp_path_factory.mktemp("camera_run") / "wd"
    argv = ["train", "--preset", "tiny_camera_smoke", *_overrides(camera_tree), "--workdir", str(work)]
    assert main([*argv, "--no-progress"]) == 0
    return work


def test_train_evaluate_and_predict_a_submission(camera_run, camera_tree, tmp_path, capsys):
    from voxdet_jax.data.submission import validate_submission_zip

    metrics = json.loads((camera_run / "metrics.json").read_text())
    assert {"start", "end", "baseline_stereo_majority"} <= set(metrics), metrics
    assert metrics["end"]["grid"] == list(GRID) and metrics["steps"] == 2
    assert 0 <= metrics["baseline_stereo_majority"]["completion_iou"] <= 1
    capsys.readouterr()
    assert main(["evaluate", "--ckpt", str(camera_run), "--which", "latest", "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert {k: scores[k] for k in metrics["end"]} == metrics["end"]  # the last validation is the latest checkpoint's

    out = tmp_path / "pred"
    argv = ["predict", "--ckpt", str(camera_run), "--which", "latest", "--out", str(out),
            "--split", ",".join(TEST_SEQUENCES), "--submission"]  # fmt: skip
    assert main(argv) == 0
    assert "warning" not in capsys.readouterr().err
    labels = sorted(out.glob("sequences/*/predictions/000000.label"))
    assert len(labels) == len(TEST_SEQUENCES)
    assert np.fromfile(labels[0], "<u2").size == np.prod(GRID)  # upsampled to the tree's grid
    assert validate_submission_zip(out / "submission.zip", camera_tree) == len(TEST_SEQUENCES)


def test_missing_camera_files_are_named_before_anything_runs(camera_tree, tmp_path, capsys):
    """The camera model needs images and stereo depth, not velodyne scans: a missing one fails at the data check
    (no JAX import, no work directory)."""
    image = camera_tree / "sequences" / "08" / "image_2" / "000000.png"
    depth = camera_tree / "depth" / "sequences" / "08" / "000000.npy"
    for path, what in ((image, "image"), (depth, "stereo depth")):
        moved = path.with_suffix(".moved")
        path.rename(moved)
        try:
            argv = ["train", "--preset", "tiny_camera_smoke", *_overrides(camera_tree)]
            assert main([*argv, "--workdir", str(tmp_path / "wd")]) == 2
            err = capsys.readouterr().err
            assert f"frame 08/000000: {what}" in err and str(path) in err, err
            assert not (tmp_path / "wd").exists()
        finally:
            moved.rename(path)


def test_depth_pretraining_steps_trace_on_the_camera_tree(camera_tree):
    """``tiny_depth_pretrain_synthetic`` on the same tree: batches carry the LiDAR depth / segmentation targets
    (from velodyne and labels/*.label), and its train and eval steps trace (lowered, not compiled: the compile is
    the camera model's front end again)."""
    from voxdet_jax.configs import apply_overrides, get_experiment
    from voxdet_jax.train import data as data_lib
    from voxdet_jax.train.loop import build_run
    from voxdet_jax.train.step import DEPTH_PRETRAIN_BATCH_KEYS, put_batch

    smoke = get_experiment("tiny_camera_smoke").model
    front = [f"model.{k}={getattr(smoke, k)!r}" for k in ("input_size", "img_layers", "aspp_dropout", "channels")]
    cfg = apply_overrides(get_experiment("tiny_depth_pretrain_synthetic"), front + [
        "model.label_shape=(16, 16, 8)", "model.point_cloud_range=(0, -3.2, -2, 6.4, 3.2, 1.2)",
        "data.label_downsample=2", "data.batch_size=2", "data.val_split=08", f"data.root={camera_tree}",
    ])  # fmt: skip
    batch = next(data_lib.train_iterator(cfg))
    assert set(DEPTH_PRETRAIN_BATCH_KEYS) <= set(batch)
    assert batch["gt_depths"].shape == (2, 64, 96) and (batch["gt_depths"] > 0).any()
    assert ((batch["gt_semantics"] != 255) == (batch["gt_depths"] > 0)).all()
    run = build_run(cfg)
    dev = put_batch(batch, run.mesh)
    assert set(dev) == set(DEPTH_PRETRAIN_BATCH_KEYS)
    out_tree = run.train_step.lower(run.state, dev).out_info[1]
    assert set(out_tree) == {"loss_depth", "loss_voxel_ce", "loss", "grad_norm"}
    cm_info, pred_info = run.eval_step.lower(run.state, dev).out_info
    assert cm_info.shape == (20, 20) and pred_info.shape == (2, 64, 96)
