"""``voxdet-jax voxnt``: written offsets equal the op's, statistics are right, bad input exits 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from voxdet_jax.cli import main
from voxdet_jax.ops import voxnt


def _labels(shape=(12, 10, 6), seed=0):
    rng = np.random.default_rng(seed)
    lab = np.zeros(shape, np.uint8)
    lab[..., :2] = 9
    for i in range(6):
        x0, y0, z0 = (int(rng.integers(0, s - 2)) for s in shape)
        lab[x0 : x0 + 4, y0 : y0 + 3, z0 : z0 + 2] = (1, 255, 10)[i % 3]
    return lab


def test_writes_offsets_from_labels_file(tmp_path, capsys):
    lab = _labels()
    src, out = tmp_path / "lab.npy", tmp_path / "sub" / "off.npy"
    np.save(src, lab.astype(np.int32))
    assert main(["voxnt", "--labels", str(src), "--out", str(out)]) == 0
    got = np.load(out)
    want = np.asarray(voxnt.official_offsets(voxnt.run_lengths(lab[None])))[0]
    assert got.dtype == np.float32 and got.shape == lab.shape + (6,)
    np.testing.assert_array_equal(got, want)
    text = capsys.readouterr().out
    assert "car" in text and "ignore" in text and "road" in text
    assert not list(out.parent.glob(".*tmp"))  # atomic write left no temporary behind


def test_batched_input_and_json_statistics(tmp_path, capsys):
    lab = np.stack([_labels(seed=1), _labels(seed=2)])
    src, out = tmp_path / "lab.npy", tmp_path / "off.npy"
    np.save(src, lab)
    assert main(["voxnt", "--labels", str(src), "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    rl = voxnt.run_lengths(lab)
    np.testing.assert_array_equal(np.load(out), np.asarray(voxnt.official_offsets(rl)))
    assert rep["offsets_shape"] == [2, 12, 10, 6, 6]
    scales = np.asarray(voxnt.instance_scales(rl))
    by_id = {r["id"]: r for r in rep["classes"]}
    assert set(by_id) == set(np.unique(lab).tolist())
    for c, r in by_id.items():
        sel = scales[lab == c]
        assert r["voxels"] == sel.shape[0]
        for i, ax in enumerate("xyz"):
            assert r["scale"][ax]["median"] == pytest.approx(float(np.median(sel[:, i])))
            assert r["scale"][ax]["p5"] == pytest.approx(float(np.percentile(sel[:, i], 5)))
            assert r["scale"][ax]["p95"] == pytest.approx(float(np.percentile(sel[:, i], 95)))
    assert by_id[255]["name"] == "ignore" and by_id[1]["name"] == "car"


def test_demo_scene_writes_nothing_without_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["voxnt", "--grid", "32,32,16", "--seed", "3"]) == 0
    assert list(tmp_path.iterdir()) == []  # no 50 MB voxnt_offsets.npy dropped into the current folder
    assert "not written (give --out FILE.npy" in capsys.readouterr().out
    assert main(["voxnt", "--grid", "32,32,16", "--seed", "3", "--out", "off.npy"]) == 0
    off = np.load(tmp_path / "off.npy")
    assert off.shape == (32, 32, 16, 6) and off.dtype == np.float32
    from voxdet_jax.data.synthetic import generate_scene

    lab = generate_scene(3, grid_shape=(32, 32, 16)).labels
    np.testing.assert_array_equal(off, np.asarray(voxnt.official_offsets(voxnt.run_lengths(lab[None])))[0])
    assert "instance scale" in capsys.readouterr().out


@pytest.mark.parametrize(
    "content,match",
    [
        (b"not a numpy file", "not a readable .npy"),
        (np.zeros((4, 4), np.uint8), "shape (4, 4)"),
        (np.zeros((2, 2, 2), np.float32), "dtype float32"),
        (np.full((2, 2, 2), 300, np.int32), "max 300"),
    ],
)
def test_bad_input_exits_2(tmp_path, capsys, content, match):
    src, out = tmp_path / "bad.npy", tmp_path / "off.npy"
    if isinstance(content, bytes):
        src.write_bytes(content)
    else:
        np.save(src, content)
    assert main(["voxnt", "--labels", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "voxdet-jax voxnt: error:" in err and match in err
    assert not out.exists()


def test_missing_file_exits_2(tmp_path, capsys):
    assert main(["voxnt", "--labels", str(tmp_path / "nope.npy"), "--out", str(tmp_path / "o.npy")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_reads_a_semantickitti_voxel_label_file(tmp_path, capsys):
    from voxdet_jax.data import semantickitti as sk

    grid = (12, 10, 6)
    raw = np.zeros(grid, np.uint16)
    raw[..., :2] = 40  # road (raw 40 -> learning id 9)
    raw[2:6, 3:6, 2:4] = 10  # car (raw 10 -> 1)
    src = sk.write_label(tmp_path / "000000.label", raw)
    out = tmp_path / "off.npy"
    assert main(["voxnt", "--labels", str(src), "--grid", "12,10,6", "--out", str(out)]) == 0
    lab = sk.make_target(raw, None)
    np.testing.assert_array_equal(np.load(out), np.asarray(voxnt.official_offsets(voxnt.run_lengths(lab[None])))[0])
    assert "car" in capsys.readouterr().out
    # a .label of another grid: one line naming --labels, not numpy's pickle message
    assert main(["voxnt", "--labels", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("voxdet-jax voxnt: error: --labels") and "pickle" not in err and err.count("\n") == 1
