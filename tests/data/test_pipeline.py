"""Input pipeline: batches, determinism, resumption, workers, SemanticKITTI trees with a cache, corrupted inputs,
and that the data layer runs without JAX."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxdet_jax.data import pipeline as P
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.lidar import downsample_instances, downsample_labels, mirror_y, preprocess_points

SMALL = (16, 16, 8)
# metric range of a 16x16x8 grid of 0.2 m voxels starting at the usual origin
SMALL_PCR = (0.0, -25.6, -2.0, 3.2, -22.4, -0.4)


def tiny_scene(index: int) -> dict:
    """A deterministic toy record (module level: picklable for grain workers)."""
    rng = np.random.default_rng(1000 + index)
    labels = rng.choice(np.array([0, 0, 1, 9, 255], np.uint8), size=SMALL)
    lo, hi = np.array(SMALL_PCR[:3]), np.array(SMALL_PCR[3:])
    n = 40 + 7 * index
    xyz = lo - 0.5 + rng.random((n, 3)) * (hi - lo + 1.0)  # some outside the range
    pts = np.concatenate([xyz, rng.random((n, 1))], axis=1).astype(np.float32)
    return {"labels": labels, "points": pts}


def tiny_scene_with_instances(index: int) -> dict:
    """:func:`tiny_scene` with instance ids on its class-1 voxels (one id per x half, so flips keep them)."""
    rec = tiny_scene(index)
    ids = np.where(np.arange(SMALL[1]) < SMALL[1] // 2, 1, 2 + index)[None, :, None]
    rec["instances"] = np.where(rec["labels"] == 1, np.broadcast_to(ids, SMALL), 0).astype(np.int32)
    return rec


def small_config(**kw):
    base = dict(batch_size=2, max_points=64, point_cloud_range=SMALL_PCR, occ_size=SMALL, seed=5, read_threads=1,
                prefetch_buffer_size=2)  # fmt: skip
    base.update(kw)
    return P.PipelineConfig(**base)


def take(pipe, n):
    return [next(pipe) for _ in range(n)]


def assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


# ---------------------------------------------------------------------------------------------------- batches


def test_batch_keys_shapes_and_values():
    src = P.GeneratorSource(tiny_scene, 6, name="tiny")
    pipe = P.InputPipeline(src, small_config(shuffle=False, num_epochs=1))
    batches = list(pipe)
    assert len(batches) == 3 == len(pipe)
    assert len(P.InputPipeline(src, small_config(shuffle=False, num_epochs=1, batch_size=4, drop_remainder=False))) == 2
    with pytest.raises(TypeError, match="no known length"):
        len(P.InputPipeline(src, small_config()))  # endless
    b = batches[0]
    assert set(b) == set(P.BATCH_KEYS)
    assert b["points"].shape == (2, 64, 6) and b["points"].dtype == np.float32
    assert b["grid_ind"].shape == (2, 64, 3) and b["grid_ind"].dtype == np.int32
    assert b["point_mask"].shape == (2, 64) and b["point_mask"].dtype == bool
    assert b["labels"].shape == (2, *SMALL) and b["labels"].dtype == np.uint8
    np.testing.assert_array_equal(b["index"], [0, 1])
    np.testing.assert_array_equal(b["sequence"], [-1, -1])
    # record 0 has fewer than 64 in-range points: identical to preprocess_points (no sampling involved)
    ref = preprocess_points(tiny_scene(0)["points"], max_points=64, point_cloud_range=SMALL_PCR, occ_size=SMALL)
    assert ref["point_mask"].sum() < 64
    for k in ("points", "grid_ind", "point_mask"):
        np.testing.assert_array_equal(b[k][0], ref[k])
    np.testing.assert_array_equal(b["labels"][1], tiny_scene(1)["labels"])
    assert b["grid_ind"].max() < 8  # coarse grid 8x8x4


def test_same_seed_same_batches_and_seed_changes_order():
    src = P.GeneratorSource(tiny_scene, 10, name="tiny")
    a = take(P.InputPipeline(src, small_config(max_points=16)), 6)
    b = take(P.InputPipeline(src, small_config(max_points=16)), 6)
    assert_batches_equal(a, b)
    c = take(P.InputPipeline(src, small_config(max_points=16, seed=6)), 6)
    assert not all(np.array_equal(x["index"], y["index"]) for x, y in zip(a, c, strict=True))
    # points are sampled (records hold more than 16 in-range points) and the sampling is seeded
    assert a[0]["point_mask"].all()
    # every epoch visits each record once
    idx = np.concatenate([x["index"] for x in a[:5]])
    assert sorted(idx.tolist()) == list(range(10))


def test_resume_from_saved_state_equals_uninterrupted(tmp_path):
    src = P.GeneratorSource(tiny_scene, 7, name="tiny")
    cfg = small_config(max_points=16)
    uninterrupted = take(P.InputPipeline(src, cfg), 9)
    pipe = P.InputPipeline(src, cfg)
    first = take(pipe, 4)
    state = pipe.iterator_state()
    pipe.save_state(tmp_path / "state.json")
    resumed = P.InputPipeline(src, cfg)
    resumed.restore(state)
    assert_batches_equal(first + take(resumed, 5), uninterrupted)
    from_file = P.InputPipeline(src, cfg)
    from_file.load_state(tmp_path / "state.json")
    assert_batches_equal(take(from_file, 5), uninterrupted[4:])
    with pytest.raises(ValueError, match="config"):
        P.InputPipeline(src, small_config(max_points=17)).restore(state)


def test_worker_processes_give_the_same_records():
    """With worker processes each worker batches its own records, so compare record by record."""
    src = P.GeneratorSource(tiny_scene, 8, name="tiny")
    ref = list(P.InputPipeline(src, small_config(max_points=16, num_epochs=1)))
    par = list(P.InputPipeline(src, small_config(max_points=16, num_epochs=1, worker_count=2)))
    assert len(ref) == len(par) == 4

    def by_index(batches):
        out = {}
        for b in batches:
            for r, i in enumerate(b["index"].tolist()):
                out[i] = {k: np.asarray(v[r]) for k, v in b.items()}
        return out

    a, b = by_index(ref), by_index(par)
    assert sorted(a) == sorted(b) == list(range(8))  # one epoch, every record once
    for i in a:
        for k in a[i]:
            np.testing.assert_array_equal(a[i][k], b[i][k], err_msg=f"record {i} {k}")


def test_downsample_on_host_and_labels_stay_unrefined():
    """Labels come out downsampled but unrefined: VoxNT and GT refinement happen on device (train step)."""
    src = P.GeneratorSource(tiny_scene, 2, name="tiny")
    small = (8, 8, 4)
    b = next(P.InputPipeline(src, small_config(occ_size=small, label_downsample=2, shuffle=False)))
    np.testing.assert_array_equal(b["labels"][0], downsample_labels(tiny_scene(0)["labels"], 2))
    assert set(b) == set(P.BATCH_KEYS)
    with pytest.raises(ValueError, match=r"expected occ_size \(8, 8, 4\)"):
        next(P.InputPipeline(src, small_config(occ_size=small, shuffle=False)))
    # validation keeps the labels at the source's grid too, for scoring there
    full = next(P.InputPipeline(src, small_config(occ_size=small, label_downsample=2, shuffle=False,
                                                  keep_full_labels=True)))  # fmt: skip
    assert set(full) == set(P.BATCH_KEYS) | {"labels_full"}
    np.testing.assert_array_equal(full["labels_full"][0], tiny_scene(0)["labels"])
    np.testing.assert_array_equal(full["labels"], b["labels"])


def test_flip_y_mirrors_about_half_the_records_the_same_way_every_run():
    src = P.GeneratorSource(tiny_scene, 24, name="tiny")
    cfg = small_config(batch_size=1, max_points=256, shuffle=False, num_epochs=1, flip_y=True)
    batches = list(P.InputPipeline(src, cfg))
    flipped = []
    for i, b in enumerate(batches):
        rec = tiny_scene(i)
        plain = preprocess_points(rec["points"], max_points=256, point_cloud_range=SMALL_PCR, occ_size=SMALL)
        labels, pts = mirror_y(rec["labels"], rec["points"], SMALL_PCR)
        mirrored = preprocess_points(pts, max_points=256, point_cloud_range=SMALL_PCR, occ_size=SMALL)
        is_flipped = np.array_equal(b["labels"][0], labels)
        if is_flipped:
            np.testing.assert_array_equal(b["points"][0], mirrored["points"])
        else:
            np.testing.assert_array_equal(b["labels"][0], rec["labels"])
            np.testing.assert_array_equal(b["points"][0], plain["points"])
        flipped.append(is_flipped)
    assert 6 <= sum(flipped) <= 18  # p = 1/2 per record
    assert_batches_equal(list(P.InputPipeline(src, cfg)), batches)
    unflipped = list(P.InputPipeline(src, small_config(batch_size=1, max_points=256, shuffle=False, num_epochs=1)))
    assert all(np.array_equal(b["labels"][0], tiny_scene(i)["labels"]) for i, b in enumerate(unflipped))


def test_instances_are_downsampled_and_flipped_with_the_labels_when_asked():
    src = P.GeneratorSource(tiny_scene_with_instances, 8, name="tiny_inst")
    small = (8, 8, 4)
    plain = next(P.InputPipeline(src, small_config(occ_size=small, label_downsample=2, shuffle=False)))
    assert set(plain) == set(P.BATCH_KEYS)  # not asked: dropped, the batches are unchanged
    cfg = small_config(occ_size=small, label_downsample=2, shuffle=False, num_epochs=1, batch_size=1, flip_y=True,
                       with_instances=True)  # fmt: skip
    flipped = 0
    for i, b in enumerate(P.InputPipeline(src, cfg)):
        assert b["instances"].dtype == np.int32 and b["instances"].shape == (1, *small)
        rec = tiny_scene_with_instances(i)
        lab, inst = rec["labels"], rec["instances"]
        if not np.array_equal(b["labels"][0], downsample_labels(lab, 2)):
            lab, inst = mirror_y(lab, None)[0], mirror_y(inst, None)[0]
            flipped += 1
        np.testing.assert_array_equal(b["labels"][0], downsample_labels(lab, 2))
        np.testing.assert_array_equal(b["instances"][0], downsample_instances(lab, inst, 2))
    assert 0 < flipped < 8
    with pytest.raises(ValueError, match=r"record \d+: with_instances needs the ground-truth instance ids"):
        next(P.InputPipeline(P.GeneratorSource(tiny_scene, 2, name="tiny"), small_config(with_instances=True)))


def test_state_of_an_earlier_release_restores():
    """States saved when the config still had the (unused) host-target fields restore; ones that used them fail."""
    src = P.GeneratorSource(tiny_scene, 7, name="tiny")
    cfg = small_config(max_points=16)
    pipe = P.InputPipeline(src, cfg)
    take(pipe, 2)
    state = pipe.iterator_state()
    old = dict(state, config=dict(state["config"], voxnt="off", gt_refine=False, car_class=1, car_scale_filter_max=30))
    resumed = P.InputPipeline(src, cfg)
    resumed.restore(old)
    assert_batches_equal(take(resumed, 2), take(pipe, 2))
    with pytest.raises(ValueError, match="host-side targets"):
        P.InputPipeline(src, cfg).restore(dict(state, config=dict(state["config"], voxnt="host")))
    # saved before keep_full_labels and flip_y existed
    before = dict(state, config={k: v for k, v in state["config"].items() if k not in ("keep_full_labels", "flip_y")})
    resumed = P.InputPipeline(src, cfg)
    resumed.restore(before)
    assert_batches_equal(take(resumed, 1), take(P.InputPipeline(src, cfg), 3)[2:])


def test_config_errors():
    with pytest.raises(ValueError, match="max_points"):
        P.PipelineConfig(max_points=0)
    with pytest.raises(ValueError, match="coarse_ratio"):
        P.PipelineConfig(occ_size=(15, 16, 8))


# ---------------------------------------------------------------------------------------------------- on disk


def _write_tree(root, frames=(0, 5, 10)):
    layout = sk.SemanticKittiLayout(root, grid_shape=SMALL)
    for f in frames:
        rec = tiny_scene(f)
        raw = np.asarray(sk._labels.SEMANTIC_KITTI.learning_map_inv)[np.where(rec["labels"] == 255, 0, rec["labels"])]
        layout.write_frame("08", f, raw_label=raw.astype(np.uint16), invalid=rec["labels"] == 255,
                           occupancy=rec["labels"] > 0, points=rec["points"])  # fmt: skip
    return layout


def test_semantickitti_source_with_and_without_cache(tmp_path):
    layout = _write_tree(tmp_path / "ds")
    src = P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL)
    cached = P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL, cache_dir=tmp_path / "cache")
    assert len(src) == 3 and (tmp_path / "cache" / "index.json").is_file()
    rec = src[1]
    np.testing.assert_array_equal(rec["labels"], layout.load_target("08", 5))
    np.testing.assert_array_equal(rec["labels"], tiny_scene(5)["labels"])  # round trip through the files
    np.testing.assert_array_equal(rec["points"], tiny_scene(5)["points"])
    assert int(rec["sequence"]) == 8 and int(rec["frame_id"]) == 5
    cfg = small_config(shuffle=False, num_epochs=1, batch_size=1)
    assert_batches_equal(list(P.InputPipeline(src, cfg)), list(P.InputPipeline(cached, cfg)))


def test_corrupted_inputs_raise_naming_the_file(tmp_path):
    layout = _write_tree(tmp_path / "ds")
    cfg = small_config(shuffle=False, num_epochs=1, batch_size=1)
    src = P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL)  # built while the files are good
    # truncated velodyne .bin: refused when read, and when a source is built (every frame checked by stat)
    vp = layout.velodyne_path("08", 5)
    vp.write_bytes(vp.read_bytes()[:-3])
    with pytest.raises(ValueError, match=r"000005\.bin.*multiple of 16"):
        list(P.InputPipeline(src, cfg))
    with pytest.raises(ValueError, match=r"000005\.bin.*multiple of 16"):
        P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL)
    # wrong-size .label
    lp = layout.voxel_path("08", 10, "label")
    lp.write_bytes(lp.read_bytes() + b"\0\0")
    with pytest.raises(ValueError, match=r"000010\.label.*expected 4096 bytes, found 4098"):
        src[2]
    # missing folder
    with pytest.raises(FileNotFoundError, match="sequences"):
        P.SemanticKittiSource(tmp_path / "nope", "val")
    with pytest.raises(FileNotFoundError, match=r"09.*voxels"):
        P.SemanticKittiSource(tmp_path / "ds", ["09"])


def test_nonfinite_points_are_dropped_and_counted_or_refused_naming_the_file(tmp_path):
    """One NaN remission used to reach the features (and turn the frame's prediction into class 0); NaN / inf
    points are dropped with a warning that names the file and counts them, or refused (``nonfinite_points``)."""
    layout = _write_tree(tmp_path / "ds")
    pts = tiny_scene(5)["points"].copy()
    inside = np.flatnonzero(np.all((pts[:, :3] > SMALL_PCR[:3]) & (pts[:, :3] < SMALL_PCR[3:]), axis=1))
    pts[inside[0], 3] = np.nan  # remission
    pts[inside[1], 0] = np.inf
    sk.write_points(layout.velodyne_path("08", 5), pts)
    cfg = small_config(shuffle=False, num_epochs=1, batch_size=1, max_points=128)
    src = P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL)
    with pytest.warns(UserWarning, match=rf"velodyne/000005\.bin: 2 of {len(pts)} points have a non-finite.*dropped"):
        batches = list(P.InputPipeline(src, cfg))
    b = batches[1]
    assert np.isfinite(b["points"]).all()
    clean = preprocess_points(np.delete(pts, inside[:2], axis=0), max_points=128, point_cloud_range=SMALL_PCR,
                              occ_size=SMALL)  # fmt: skip
    assert int(b["point_mask"].sum()) == len(inside) - 2 == int(clean["point_mask"].sum())
    np.testing.assert_array_equal(b["points"][0], clean["points"])
    refuse = P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL, nonfinite_points="error")
    with pytest.raises(ValueError, match=r"000005\.bin: 2 of .* non-finite"):
        list(P.InputPipeline(refuse, cfg))
    with pytest.raises(ValueError, match="nonfinite_points must be one of"):
        P.SemanticKittiSource(tmp_path / "ds", "val", grid_shape=SMALL, nonfinite_points="keep")
    # a generator's points are not read from a file: a NaN remission in range is refused, not propagated
    with pytest.raises(ValueError, match="1 of the .* non-finite remission"):
        preprocess_points(np.delete(pts, inside[1], axis=0), max_points=128, point_cloud_range=SMALL_PCR,
                          occ_size=SMALL)  # fmt: skip


def test_synthetic_tree_and_generator_agree(tmp_path):
    """A tree written by the synthetic writer reads back (through the official-format readers) to the same
    targets the in-memory generator yields."""
    from voxdet_jax.data.synthetic import frame_instances, frame_seed, generate_scene, write_sequences

    grid = (64, 64, 16)
    write_sequences(tmp_path / "tree", "08:2", seed=0, progress=False, grid_shape=grid, num_scan_positions=2)
    src = P.SemanticKittiSource(tmp_path / "tree", "val", grid_shape=grid)
    assert [f for _, f in src.frames] == ["000000", "000005"]
    scene = generate_scene(frame_seed(0, "08", 1), grid_shape=grid, num_scan_positions=2)
    np.testing.assert_array_equal(src[1]["labels"], scene.labels)
    np.testing.assert_array_equal(src[1]["points"], scene.points)
    gen = P.synthetic_source(2, seed=frame_seed(0, "08", 1), grid_shape=grid, num_scan_positions=2)
    np.testing.assert_array_equal(gen[0]["labels"], scene.labels)
    pcr = (0.0, -6.4, -2.0, 12.8, 6.4, 1.2)  # the 64x64x16 crop of the 0.2 m grid, sensor at (0, 32, 10)
    cfg = P.PipelineConfig(batch_size=2, max_points=2048, point_cloud_range=pcr, occ_size=grid, shuffle=False,
                           num_epochs=1, read_threads=1, prefetch_buffer_size=2)  # fmt: skip
    b = next(P.InputPipeline(src, cfg))
    assert b["point_mask"].all() and b["grid_ind"].max(axis=(0, 1)).tolist() <= [31, 31, 7]
    # the instance files read back to the generator's instances, through the same pipeline
    src_inst = P.SemanticKittiSource(tmp_path / "tree", "val", grid_shape=grid, with_instances=True)
    gen_inst = P.synthetic_source(1, seed=frame_seed(0, "08", 1), grid_shape=grid, num_scan_positions=2,
                                  with_instances=True)  # fmt: skip
    np.testing.assert_array_equal(src_inst[1]["instances"], frame_instances(scene))
    np.testing.assert_array_equal(gen_inst[0]["instances"], frame_instances(scene))
    assert "instances=True" in repr(src_inst) and "instances" not in repr(src)
    cfg_inst = P.PipelineConfig(**{**dataclasses.asdict(cfg), "with_instances": True, "batch_size": 1})
    b = list(P.InputPipeline(src_inst, cfg_inst))[1]
    np.testing.assert_array_equal(
        b["instances"][0], np.where(np.isin(scene.labels, (0, 255)), 0, frame_instances(scene))
    )
    assert b["instances"].any()


def test_kitti360_source(tmp_path):
    from voxdet_jax.data import kitti360 as k3

    grid = (8, 8, 4)
    layout = k3.Kitti360Layout(tmp_path, label_root=tmp_path / "labels", grid_shape=grid)
    drive = k3.drive_name(9)
    raw = np.zeros(grid, np.uint16)
    raw[0] = 52  # other-structure, kept by KITTI-360
    inv = np.zeros(grid, np.uint8)
    inv[0, 0, 0] = inv[7, 7, 3] = 1
    sk.write_label(layout.voxel_path(drive, 0, "label"), raw)
    layout.voxel_path(drive, 0, "invalid").write_bytes(inv.tobytes())
    sk.write_bitfile(layout.voxel_path(drive, 0, "bin"), raw > 0)
    sk.write_points(layout.velodyne_path(drive, 0), np.zeros((3, 4), np.float32))
    src = P.Kitti360Source(tmp_path, "test", grid_shape=grid, with_points=True)
    rec = src[0]
    np.testing.assert_array_equal(rec["labels"], k3.make_target(raw, inv))
    assert rec["labels"][0, 0, 0] == 17 and rec["labels"][7, 7, 3] == 255
    assert int(rec["sequence"]) == 9 and rec["points"].shape == (3, 4)
    (tmp_path / "labels" / drive).mkdir(parents=True)
    np.save(layout.preprocessed_path(drive, 0), np.full(grid, 7, np.float32))
    pre = P.Kitti360Source(tmp_path, "test", grid_shape=grid, label_root=tmp_path / "labels")
    assert (pre[0]["labels"] == 7).all() and "points" not in pre[0]
    with pytest.raises(ValueError, match="cache_dir"):
        P.Kitti360Source(tmp_path, "test", grid_shape=grid, label_root=tmp_path / "labels", cache_dir=tmp_path / "c")


_ORPHAN_SCRIPT = """
import time
import numpy as np
from voxdet_jax.data import pipeline as P

def scene(index):
    return {"labels": np.zeros((16, 16, 8), np.uint8), "points": np.zeros((8, 4), np.float32)}

cfg = P.PipelineConfig(batch_size=1, max_points=8, point_cloud_range=%r, occ_size=(16, 16, 8), worker_count=2,
                       read_threads=1, prefetch_buffer_size=1)
pipe = P.InputPipeline(P.GeneratorSource(scene, 4, name="zeros"), cfg)
next(pipe)
print("ready", flush=True)
time.sleep(600)
"""


def test_workers_exit_when_the_parent_is_killed(tmp_path):
    """``kill -9`` of a process iterating a pipeline with 2 workers: the workers (and multiprocessing's resource
    tracker, which exits once no process holds its pipe) are gone within seconds instead of running on."""
    import os
    import signal
    import subprocess
    import sys
    import time

    psutil = pytest.importorskip("psutil")
    (tmp_path / "jax").mkdir()  # no JAX in these processes (grain would load it): starts in ~1 s instead of ~7
    (tmp_path / "jax" / "__init__.py").write_text("raise ImportError('jax is blocked in this test')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), *sys.path]))

    def gone(p) -> bool:
        try:
            return p.status() == psutil.STATUS_ZOMBIE  # exited, not yet reaped by init
        except psutil.NoSuchProcess:
            return True

    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, "-c", _ORPHAN_SCRIPT % (SMALL_PCR,)], stdout=subprocess.PIPE,
                                stderr=err, env=env, text=True)  # fmt: skip
    children = []
    try:
        assert proc.stdout.readline().strip() == "ready", (tmp_path / "stderr.txt").read_text()
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 3, children  # 2 grain workers + the resource tracker
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while not all(map(gone, children)) and time.monotonic() < deadline:
            time.sleep(0.05)
        alive = [p.pid for p in children if not gone(p)]
        assert not alive, f"processes {alive} still run after their parent was killed"
    finally:
        proc.kill()
        proc.wait(10)
        for p in children:
            if not gone(p):
                p.kill()
