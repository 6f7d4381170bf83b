"""The training loop end to end on a very small model: resume, best checkpoint, bf16, errors, CLI."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from tiny_run import TINY

from voxdet_jax.cli import main
from voxdet_jax.configs import apply_overrides, get_experiment
from voxdet_jax.train.loop import train


def tiny_cfg(*extra):
    return apply_overrides(get_experiment("tiny_synthetic"), TINY + list(extra))


def _log(workdir: Path, kind: str) -> list[dict]:
    lines = (workdir / "log.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def _params(workdir: Path):
    import jax

    from voxdet_jax.train.loop import restore_from_workdir

    run, meta, which = restore_from_workdir(workdir, "latest")
    assert which == "latest"
    return meta["step"], [np.asarray(x) for x in jax.tree.leaves(run.state.params)]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """One uninterrupted 4-step run, validated and checkpointed every step (shared by the tests below)."""
    cfg = tiny_cfg("train.steps=4", "train.eval_every=1", "train.checkpoint_every=1", "train.keep_checkpoints=2")
    work = tmp_path_factory.mktemp("full") / "run"
    report = train(cfg, work, progress=False, render=True)
    return cfg, work, report


def _records(workdir: Path) -> list[dict]:
    """``log.jsonl`` without its wall-clock fields."""
    lines = (workdir / "log.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(r).items() if k not in ("time", "steps_per_s")} for r in lines]


def test_resume_equals_uninterrupted_and_best_checkpoint(full_run, tmp_path, capsys):
    cfg, full, report = full_run
    split = tmp_path / "split"
    train(cfg, split, progress=False, render=False, stop_at=2)
    out = capsys.readouterr().out
    assert "compiling eval step ... done in" in out and "compiling train step ... done in" in out
    assert [r["step"] for r in _log(split, "train")] == [1, 2]
    # as if killed during step 3, after logging it and before its checkpoint: step 3 (and a torn line) is logged
    # but the run resumes from checkpoint 2
    step3 = [line for line in (full / "log.jsonl").read_text().splitlines() if json.loads(line)["step"] == 3]
    with open(split / "log.jsonl", "a") as f:
        f.write("\n".join(step3) + '\n{"step": 4, "kind": "tr')
    train(cfg, split, progress=True, render=False)
    # the progress line a person follows: steps/s, ETA, loss and the last validation, with its step
    line = [x for x in capsys.readouterr().err.replace("\r", "\n").splitlines() if x.strip()][-1]
    pattern = r"train: 100%.* 4/4 .*sps [\d.]+ \| eta 0:00 \| loss [\d.]+ \| val@4 IoU [\d.]+ mIoU [\d.]+"
    assert re.search(pattern, line), line

    # the resumed run's log reads like the uninterrupted run's: each step once, the same values
    full_log, split_log = _records(full), _records(split)
    assert [(r["step"], r["kind"]) for r in split_log] == [(r["step"], r["kind"]) for r in full_log]
    assert [(r["step"], r["kind"]) for r in split_log][:4] == [(0, "val"), (1, "train"), (1, "val"), (2, "train")]
    for a, b in zip(full_log, split_log, strict=True):
        assert a.keys() == b.keys()
        keys = [k for k in a if isinstance(a[k], float | int)]
        np.testing.assert_allclose([b[k] for k in keys], [a[k] for k in keys], rtol=1e-5, atol=1e-6, err_msg=str(a))
        assert {k: b[k] for k in a if k not in keys} == {k: a[k] for k in a if k not in keys}  # kind, grid
    # and so does its metrics.json: the step-0 and baseline scores of its first part are kept
    full_metrics, split_metrics = (json.loads((w / "metrics.json").read_text()) for w in (full, split))
    assert split_metrics.keys() == full_metrics.keys()
    for key in ("start", "baseline_lidar_majority"):
        got, want = split_metrics[key], full_metrics[key]
        assert got.pop("grid") == want.pop("grid")
        assert got == pytest.approx(want, nan_ok=True)
    step_a, pa = _params(full)
    step_b, pb = _params(split)
    assert step_a == step_b == 4
    for a, b in zip(pa, pb, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)

    # keep_checkpoints=2 latest, and the best by validation mIoU
    latest = sorted(int(p.name) for p in (full / "checkpoints" / "latest").iterdir() if p.name.isdigit())
    assert latest == [3, 4]
    vals = {r["step"]: r["miou"] for r in _log(full, "val") if r["step"] > 0}
    best = max(vals, key=lambda s: (vals[s], -s))
    best_dirs = [int(p.name) for p in (full / "checkpoints" / "best").iterdir() if p.name.isdigit()]
    assert vals[best_dirs[0]] == pytest.approx(vals[best]) and report["best_step"] == best_dirs[0]
    metrics = json.loads((full / "metrics.json").read_text())
    assert {"start", "end", "baseline_lidar_majority"} <= set(metrics)


def test_bfloat16_training_runs(tmp_path):
    cfg = tiny_cfg("train.steps=2", "train.eval_every=2", "train.checkpoint_every=2", "model.dtype=bfloat16")
    train(cfg, tmp_path / "bf16", progress=False, render=False)
    losses = [r["loss"] for r in _log(tmp_path / "bf16", "train")]
    assert len(losses) == 2 and all(np.isfinite(losses)) and losses[0] > 0


def official_scores(pred_raw: np.ndarray, target: np.ndarray) -> dict:
    """semantic-kitti-api ``evaluate_completion.py`` on one frame (spec semantickitti_format.md §2): raw ids of a
    prediction file through the remap LUT, the target's 255 (invalid baked in) masked, ``np.add.at``, ``iouEval``."""
    from voxdet_jax.data.labels import SEMANTIC_KITTI

    pred = SEMANTIC_KITTI.remap_lut[pred_raw].astype(np.int64)
    mask = target != 255
    conf = np.zeros((20, 20), np.int64)
    np.add.at(conf, (pred[mask], target[mask].astype(np.int64)), 1)
    eps = np.finfo(np.float32).eps
    tp = np.diag(conf)
    iou = tp / (tp + (conf.sum(1) - tp) + (conf.sum(0) - tp) + 1e-15)
    return {
        "completion_iou": np.sum(conf[1:, 1:]) / (np.sum(conf) - conf[0, 0]),
        "completion_precision": np.sum(conf[1:, 1:]) / (np.sum(conf[1:, :]) + eps),
        "completion_recall": np.sum(conf[1:, 1:]) / (np.sum(conf[:, 1:]) + eps),
        "miou": iou[1:].mean(),
        "iou_car": iou[1],
    }


def test_evaluate_and_predict_cli(full_run, tmp_path, capsys, monkeypatch):
    """``evaluate --json`` prints one JSON document; its scores (and metrics.json's) are the official rule applied
    to the files ``predict`` writes, at the dataset's grid (the model's 32x32x16 predictions upsampled 2x)."""
    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.data.scene_bank import generate
    from voxdet_jax.data.submission import read_prediction
    from voxdet_jax.train.data import VAL_SEED_OFFSET

    cfg, work, report = full_run
    assert (work / "predictions.png").stat().st_size > 1000
    assert main(["evaluate", "--ckpt", str(work), "--which", "latest", "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)  # stdout is exactly one JSON document
    assert scores["step"] == 4 and scores["which"] == "latest"
    grid = tuple(s * cfg.data.label_downsample for s in cfg.model.label_shape)
    assert grid == (64, 64, 32) and scores["grid"] == list(grid)
    end = report["end"]
    assert end["grid"] == list(grid) and json.loads((work / "metrics.json").read_text())["end"] == end
    assert {k: scores[k] for k in end} == end  # the last validation is the latest checkpoint's
    out = tmp_path / "pred"
    assert main(["predict", "--ckpt", str(work), "--which", "latest", "--out", str(out), "--submission"]) == 0
    err = capsys.readouterr().err
    assert "predict: 100%" in err  # the bar knows its total
    assert "warning: --submission" in err and "will reject submission.zip" in err  # 08 is not the test split
    files = sorted((out / "sequences" / "08" / "predictions").glob("*.label"))
    assert [f.name for f in files] == ["000000.label"]
    pred = read_prediction(files[0], SEMANTIC_KITTI, grid_shape=grid)
    assert pred.shape == grid and pred.max() < 20
    assert (out / "submission.zip").stat().st_size > 0
    target = generate(cfg.data.seed + VAL_SEED_OFFSET, grid)[0]  # the held-out scene at the dataset's grid
    official = official_scores(np.fromfile(files[0], "<u2").reshape(grid), target)
    assert 0 < official["completion_iou"] < 1
    assert {k: scores[k] for k in official} == {k: float(v) for k, v in official.items()}

    # the human report of the same scores (not computed again)
    monkeypatch.setattr("voxdet_jax.train.loop.evaluate", lambda *a, **k: scores)
    assert main(["evaluate", "--ckpt", str(work), "--which", "latest"]) == 0
    text = capsys.readouterr().out
    assert "official rule at the 64x64x32 label grid" in text
    for name, key in (("completion IoU", "completion_iou"), ("precision", "completion_precision"),
                      ("recall", "completion_recall"), ("mIoU", "miou"), ("car", "iou_car")):  # fmt: skip
        assert f"{name:>14s}  {100 * scores[key]:6.2f}" in text, (name, text)

    # the test sequences named explicitly, holding no ground truth (voxels/*.bin and velodyne only)
    from voxdet_jax.data.semantickitti import SemanticKittiLayout
    from voxdet_jax.data.submission import TEST_SEQUENCES, validate_submission_zip

    layout = SemanticKittiLayout(tmp_path / "test_set", grid_shape=grid)
    for s in TEST_SEQUENCES:
        layout.write_frame(s, 0, occupancy=np.zeros(grid), points=np.array([[3.0, 0.5, 0.0, 0.4]], np.float32))
    out = tmp_path / "pred_test"
    argv = ["predict", "--ckpt", str(work), "--which", "latest", "--data", str(layout.root), "--out", str(out),
            "--split", ",".join(TEST_SEQUENCES), "--submission"]  # fmt: skip
    assert main(argv) == 0
    assert "warning" not in capsys.readouterr().err
    assert len(list(out.glob("sequences/*/predictions/000000.label"))) == len(TEST_SEQUENCES)
    assert validate_submission_zip(out / "submission.zip", layout.root) == len(TEST_SEQUENCES)


def test_evaluate_refuses_a_corrupted_checkpoint(full_run, tmp_path, capsys):
    """4 KiB flipped inside the checkpoint's largest data file: a one-line error naming the step, not scores."""
    _, work, _ = full_run
    bad = tmp_path / "bad"
    shutil.copytree(work, bad, ignore=shutil.ignore_patterns("tb", "*.png"))
    step_dir = bad / "checkpoints" / "latest" / "4"
    f = max((p for p in (step_dir / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 4096] = bytes(b ^ 0xFF for b in data[mid : mid + 4096])
    f.write_bytes(bytes(data))
    assert main(["evaluate", "--ckpt", str(bad), "--which", "latest", "--json"]) == 2
    out = capsys.readouterr()
    assert "{" not in out.out  # no scores
    assert (
        f"voxdet-jax evaluate: error: checkpoint step 4 in '{step_dir}' is corrupt" in out.err.strip().splitlines()[-1]
    )


def test_incompatible_workdir_is_refused_without_writing(full_run):
    cfg, work, _ = full_run
    before = sorted(str(p.relative_to(work)) for p in work.rglob("*"))
    other = apply_overrides(cfg, ["model.channels=16", "model.head_channels=16"])
    with pytest.raises(ValueError, match="incompatible model config"):
        train(other, work, progress=False, render=False)
    assert sorted(str(p.relative_to(work)) for p in work.rglob("*")) == before


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["train", "--workdir", str(tmp_path / "a"), "--set", "train.nope=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key" in err[0]
    empty = tmp_path / "not_a_dataset"
    empty.mkdir()
    args = ["train", "--workdir", str(tmp_path / "b"), "--data", str(empty)] + sum((["--set", s] for s in TINY), [])
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sequences" in err[0]
    assert not (tmp_path / "b" / "checkpoints").exists()
    assert main(["evaluate", "--ckpt", str(tmp_path / "nothing")]) == 2
    assert "not a voxdet-jax work directory" in capsys.readouterr().err
