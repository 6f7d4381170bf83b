"""Label audit: instance scales against a NumPy reference of the official loop, the abnormal-label flags, the
report over a tiny synthetic tree with injected faults, the CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from voxdet_jax import audit
from voxdet_jax.data import synthetic as syn
from voxdet_jax.data.labels import IGNORE

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from _voxnt_reference import sequential_run_lengths  # noqa: E402  (the released loop, ported to NumPy)


def _scales_ref(lab):
    rl = sequential_run_lengths(lab[None])[0]
    return rl[..., 0::2] + rl[..., 1::2]


def _isolated_ref(lab, num_classes=20):
    X, Y, Z = lab.shape
    out = np.zeros(lab.shape, bool)
    for i in range(X):
        for j in range(Y):
            for k in range(Z):
                c = lab[i, j, k]
                if c == 0 or c >= num_classes:
                    continue
                blk = lab[max(0, i - 1) : i + 2, max(0, j - 1) : j + 2, max(0, k - 1) : k + 2]
                out[i, j, k] = (blk == c).sum() == 1
    return out


SHAPE = (128, 128, 32)  # the tiny tree's grid: run_lengths (JAX) compiles once per shape, so use only this one


def test_instance_scales_match_official_loop():
    rng = np.random.default_rng(0)
    lab = rng.choice(np.array([0, 1, 1, 1, 9, IGNORE], np.uint8), size=SHAPE)
    np.testing.assert_array_equal(audit.instance_scales(lab), _scales_ref(lab))
    # a lone voxel has scale 2 on every axis (run length + 1)
    one = np.zeros(SHAPE, np.uint8)
    one[1, 1, 1] = 5
    np.testing.assert_array_equal(audit.instance_scales(one)[1, 1, 1], [2, 2, 2])


def test_isolated_mask_matches_brute_force():
    rng = np.random.default_rng(1)
    small = (10, 9, 6)
    lab = np.where(rng.random(small) < 0.15, rng.integers(1, 5, small), 0).astype(np.uint8)
    lab[rng.random(lab.shape) < 0.05] = IGNORE
    ref = _isolated_ref(lab)
    assert ref.sum() > 5
    np.testing.assert_array_equal(audit.isolated_mask(lab), ref)
    # pruning candidates by VoxNT scale 2 on all axes gives the same answer
    big = np.zeros(SHAPE, np.uint8)
    big[:10, :9, :6] = lab
    big[50:60, 50:59, 10:16] = lab
    want = audit.isolated_mask(big)
    np.testing.assert_array_equal(want[:10, :9, :6], ref)
    np.testing.assert_array_equal(audit.isolated_mask(big, audit.instance_scales(big)), want)
    # diagonal neighbours count (26-connectivity), 6-neighbour criterion is weaker
    d = np.zeros(SHAPE, np.uint8)
    d[1, 1, 1] = d[2, 2, 2] = 3
    flags = audit.abnormal_masks(d)
    assert not flags["isolated"].any() and flags["isolated_axis"].sum() == 2


def test_overlong_car_threshold_is_strict():
    lab = np.zeros(SHAPE, np.uint8)
    lab[0:30, 1, 1] = 1  # run of 30 -> scale 31 > 30: filtered (official use_gt_refine)
    lab[0:29, 4, 1] = 1  # run of 29 -> scale 30: kept
    lab[0:35, 2, 2] = 4  # a long truck is not a car
    f = audit.abnormal_masks(lab)["overlong_car"]
    assert f[0:30, 1, 1].all() and not f[:, 4].any() and not f[:, 2].any()
    f2 = audit.abnormal_masks(lab, car_max=29)["overlong_car"]
    assert f2[0:29, 4, 1].all()


def test_histogram_summary_numbers():
    lab = np.zeros(SHAPE, np.uint8)
    lab[1:4, 1, 1] = 1  # a 3-voxel car run along x: l_x = 4, l_y = l_z = 2
    h = audit.ScaleHistogram()
    h.add(lab, audit.instance_scales(lab))
    s = h.summary([f"c{i}" for i in range(20)])
    assert set(s) == {"c1"}
    assert s["c1"]["x"] == {"count": 3, "mean": 4.0, "median": 4, "p5": 4, "p95": 4, "max": 4}
    assert s["c1"]["y"]["max"] == 2 and s["c1"]["z"]["mean"] == 2.0


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    out = tmp_path_factory.mktemp("audit") / "tree"
    syn.write_sequences(out, "00:2", seed=2, faults=True, progress=False, grid_shape=(128, 128, 32))
    return out


def test_audit_tree_against_injected_faults(tree, tmp_path):
    res = audit.audit_tree(tree, grid_shape=(128, 128, 32))
    assert [r["frame"] for r in res["frames"]] == ["000000", "000005"]
    fs = res["fault_scores"]
    # every injected isolated voxel is flagged (by construction it has no same-class 26-neighbour)
    assert fs["isolated_vs_isolated"]["recall"] == 1.0
    assert fs["overlong_car_vs_smear"]["recall"] > 0.5 and fs["overlong_car_vs_smear"]["precision"] > 0.5
    # on the annotation itself (no invalid -> 255 speckle) the isolated flag is precise as well
    res2 = audit.audit_tree(tree, grid_shape=(128, 128, 32), apply_invalid=False)
    assert res2["fault_scores"]["isolated_vs_isolated"]["precision"] > 0.9
    assert res2["fault_scores"]["isolated_vs_isolated"]["recall"] == 1.0
    # per-frame counts add up to the totals
    for k in ("isolated", "overlong_car"):
        assert res["totals"][k] == sum(r[k] for r in res["frames"])
    print(audit.format_report(res))
    paths = audit.write_report(res, tmp_path / "rep")
    js = json.loads(paths["instance_scales_json"].read_text())
    assert "car" in js["summary"] and len(js["histograms"]["road"]["x"]) == 259
    # road runs are long along x (the street), cars ~ 4-5 m
    assert js["summary"]["road"]["x"]["median"] > js["summary"]["car"]["x"]["median"]
    assert paths["instance_scales_png"].read_bytes()[:4] == b"\x89PNG"
    abn = json.loads(paths["abnormal_labels_json"].read_text())
    assert abn["totals"] == res["totals"]


def test_cli_audit(tree, tmp_path, capsys):
    from voxdet_jax.cli import main

    # the CLI reads the full grid by default; a 128-grid tree is then a size error naming the file
    assert main(["audit-labels", str(tree), "--out", str(tmp_path / "a"), "--no-progress"]) == 2
    assert ".label" in capsys.readouterr().err
    args = ["audit-labels", str(tree), "--grid", "128,128,32", "--out", str(tmp_path / "b"), "--no-progress"]
    assert main(args + ["--max-frames", "1"]) == 0
    out = capsys.readouterr().out
    assert "isolated_vs_isolated: precision" in out and (tmp_path / "b" / "instance_scales.png").exists()
    assert json.loads((tmp_path / "b" / "abnormal_labels.json").read_text())["frames"][0]["frame"] == "000000"
    assert main(["audit-labels", str(tmp_path / "missing")]) == 2
