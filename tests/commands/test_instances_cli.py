"""``voxdet-jax instances``: the files it writes (``.inst`` ids at the file grid, the JSON boxes), their agreement
with each other, the scores of a split with ground-truth instances, and its mistakes.

One real run (the previous release's 16x16x8 work directory on a 32x32x16 frame with two objects: one compile of
the forward); the ``components`` run reuses that run's model outputs instead of compiling again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from voxdet_jax.cli import main
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.labels import SEMANTIC_KITTI

ASSET = Path(__file__).resolve().parents[1] / "assets" / "previous_release" / "workdir"
GRID = (32, 32, 16)  # its file grid: 16x16x8 labels, label_downsample 2
KEYS = {"frame", "sequence", "grid", "voxel_size", "origin", "method", "instances"}
ROW_KEYS = {"id", "class", "class_name", "score", "voxels", "box_voxels", "box_metres"}


def _dataset(root: Path) -> Path:
    """Frame 08/000000: road, a car and a person, with their ground-truth ``.inst`` ids (2-voxel aligned: the
    model's 16x16x8 grid holds them exactly)."""
    inv = SEMANTIC_KITTI.learning_map_inv
    raw = np.zeros(GRID, np.uint16)
    ids = np.zeros(GRID, np.uint16)
    raw[:, :, 0:2] = inv[9]
    raw[4:10, 4:8, 2:4], ids[4:10, 4:8, 2:4] = inv[1], 1
    raw[12:16, 20:24, 2:6], ids[12:16, 20:24, 2:6] = inv[6], 2
    pts = np.random.default_rng(0).uniform([0, -25, -2, 0], [51, 25, 4, 1], (400, 4)).astype(np.float32)
    layout = sk.SemanticKittiLayout(root, grid_shape=GRID)
    layout.write_frame("08", 0, raw_label=raw, invalid=np.zeros(GRID), occupancy=np.zeros(GRID), points=pts)
    sk.write_instances(layout.voxel_path("08", 0, "inst"), ids)
    return root


@pytest.fixture(scope="module")
def offsets_run(tmp_path_factory):
    """``instances --method offsets`` on the frame (scored: it has ground truth), its outputs recorded."""
    from voxdet_jax.train import loop

    tmp = tmp_path_factory.mktemp("instances")
    shutil.copytree(ASSET, tmp / "wd")
    data = _dataset(tmp / "ds")
    seen = []
    real = loop.frame_outputs

    def recording(*a, **k):
        cfg, frames = real(*a, **k)
        return cfg, (seen.append(f) or f for f in frames)

    argv = ["instances", "--ckpt", str(tmp / "wd"), "--data", str(data), "--split", "08", "--out", str(tmp / "out")]
    with pytest.MonkeyPatch.context() as mp, pytest.warns(Warning):  # the asset has no checksums (unverified)
        mp.setattr(loop, "frame_outputs", recording)
        assert main(argv) == 0
    return tmp, argv, seen


def _check_frame(folder: Path, method: str, things=SEMANTIC_KITTI.thing_ids()) -> dict:
    doc = json.loads((folder / "000000.json").read_text())
    assert set(doc) == KEYS and doc["grid"] == list(GRID) and doc["method"] == method
    assert (doc["frame"], doc["sequence"]) == ("000000", "08")
    assert doc["voxel_size"] == pytest.approx([1.6, 1.6, 0.4]) and doc["origin"] == [0.0, -25.6, -2.0]
    ids = sk.read_instances(folder / "000000.inst", GRID)
    rows = doc["instances"]
    assert sorted(np.unique(ids[ids > 0]).tolist()) == [r["id"] for r in rows] == list(range(1, len(rows) + 1))
    for r in rows:
        assert set(r) == ROW_KEYS and 0 <= r["score"] <= 1
        assert r["class"] in things and r["class_name"] == SEMANTIC_KITTI.class_names[r["class"]]
        where = np.argwhere(ids == r["id"])
        assert len(where) == r["voxels"] and r["voxels"] % 8 == 0  # model-grid voxels repeated 2x2x2
        x0, x1, y0, y1, z0, z1 = r["box_voxels"]  # the tight, half-open extent of its voxels
        assert [x0, y0, z0] == where.min(0).tolist() and [x1, y1, z1] == (where.max(0) + 1).tolist()
        want = np.array(r["box_voxels"]) * np.repeat(doc["voxel_size"], 2) + np.repeat(doc["origin"], 2)
        np.testing.assert_allclose(r["box_metres"], want, atol=1e-5)
    return doc


def test_offsets_run_writes_instances_boxes_and_scores(offsets_run, capsys):
    tmp, _, seen = offsets_run
    out = tmp / "out"
    assert len(seen) == 1 and seen[0].logits.shape == (16, 16, 8, 20) and seen[0].offsets.shape == (4, 4, 2, 6)
    _check_frame(out / "sequences" / "08" / "instances", "offsets")
    scores = json.loads((out / "instances_metrics.json").read_text())
    for k in ("pq", "sq", "rq", "pq_dagger", "pq_things", "pq_stuff", "ap25", "ap50"):
        assert 0 <= scores[k] <= 1, k
    assert scores["method"] == "offsets" and scores["frames"] == 1 and scores["grid"] == list(GRID)
    assert scores["thing_ids"] == list(SEMANTIC_KITTI.thing_ids())


def test_components_method_on_the_same_outputs(offsets_run, tmp_path, monkeypatch, capsys):
    """The baseline on the recorded outputs: the instances are the class-aware connected components of the
    upsampled argmax (no compile: the forward is replaced by the first run's outputs)."""
    from scipy import ndimage

    from voxdet_jax.train import loop

    tmp, argv, seen = offsets_run
    cfg = loop.workdir_config(tmp / "wd", {"root": str(tmp / "ds"), "val_split": "08"})
    monkeypatch.setattr(loop, "frame_outputs", lambda *a, **k: (cfg, iter(seen)))
    out = tmp_path / "out"
    argv = [*argv[:-1], str(out), "--method", "components", "--optional-things"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "components: PQ" in text and "AP50" in text
    things = SEMANTIC_KITTI.thing_ids(optional=True)
    doc = _check_frame(out / "sequences" / "08" / "instances", "components", things)
    ids = sk.read_instances(out / "sequences" / "08" / "instances" / "000000.inst", GRID)
    sem = np.argmax(seen[0].logits, -1).repeat(2, 0).repeat(2, 1).repeat(2, 2)
    want = sum(ndimage.label(sem == c, np.ones((3, 3, 3)))[1] for c in things)
    assert len(doc["instances"]) == want
    for r in doc["instances"]:
        assert (sem[ids == r["id"]] == r["class"]).all()
    assert json.loads((out / "instances_metrics.json").read_text())["thing_ids"] == list(things)


def test_bad_method_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["instances", "--ckpt", str(tmp_path), "--out", str(tmp_path / "o"), "--method", "meanshift"])
    assert e.value.code == 2 and "--method: invalid choice: 'meanshift'" in capsys.readouterr().err


def test_perfect_semantics_score_one(offsets_run, tmp_path, monkeypatch, capsys):
    """Logits that are the target itself: the baseline finds the two objects exactly, PQ = SQ = RQ = 1 and box
    AP = 1 at both thresholds (the scoring reads the files and the boxes at the file grid)."""
    import dataclasses

    from voxdet_jax.train import loop

    tmp, argv, seen = offsets_run
    cfg = loop.workdir_config(tmp / "wd", {"root": str(tmp / "ds"), "val_split": "08"})
    target = sk.SemanticKittiLayout(tmp / "ds", grid_shape=GRID).load_target("08", 0)[::2, ::2, ::2]
    perfect = dataclasses.replace(seen[0], logits=10.0 * np.eye(20, dtype=np.float32)[target])
    monkeypatch.setattr(loop, "frame_outputs", lambda *a, **k: (cfg, iter([perfect])))
    out = tmp_path / "out"
    assert main([*argv[:-1], str(out), "--method", "components"]) == 0
    doc = _check_frame(out / "sequences" / "08" / "instances", "components")
    got = sorted((r["class_name"], r["box_voxels"]) for r in doc["instances"])
    assert got == [("car", [4, 10, 4, 8, 2, 4]), ("person", [12, 16, 20, 24, 2, 6])]
    scores = json.loads((out / "instances_metrics.json").read_text())
    for k in ("pq", "sq", "rq", "pq_dagger", "pq_things", "pq_stuff", "ap25", "ap50", "ap50_car", "ap50_person"):
        assert scores[k] == pytest.approx(1.0), k
    assert "components: PQ 100.00" in capsys.readouterr().out


def test_builtin_synthetic_scenes_are_scored_against_their_generator(offsets_run, tmp_path, monkeypatch):
    """Without a data root the scenes' own objects are the ground truth (generate_with_instances, the
    validation seed): logits that are the scene at the model's grid find its things."""
    import dataclasses

    from voxdet_jax.data.lidar import downsample_labels
    from voxdet_jax.data.scene_bank import generate_with_instances
    from voxdet_jax.train import loop
    from voxdet_jax.train.data import VAL_SEED_OFFSET

    tmp, _, seen = offsets_run
    cfg = loop.workdir_config(tmp / "wd")
    assert cfg.data.root is None
    scene = generate_with_instances(cfg.data.seed + VAL_SEED_OFFSET, GRID)
    down = downsample_labels(scene["labels"], 2)  # what the model's 16x16x8 grid can hold
    down = np.where(down == 255, 0, down)
    frame = dataclasses.replace(seen[0], logits=10.0 * np.eye(20, dtype=np.float32)[down])
    monkeypatch.setattr(loop, "frame_outputs", lambda *a, **k: (cfg, iter([frame])))
    out = tmp_path / "out"
    assert main(["instances", "--ckpt", str(tmp / "wd"), "--out", str(out), "--method", "components"]) == 0
    scores = json.loads((out / "instances_metrics.json").read_text())
    # the scene's things are found (boxes overlap); their 1-voxel shells, doubled by the 2x grid, reach IoU ~0.5
    assert scores["n_ap_classes"] >= 1 and scores["n_things"] >= 1 and scores["ap25"] > 0.5
