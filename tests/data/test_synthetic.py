"""Synthetic street scenes: classes, sizes, LiDAR geometry, invalid / occluded, faults, determinism, the tree."""

from __future__ import annotations

import time

import numpy as np
import pytest

from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data import synthetic as syn
from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI

SEEDS = (0, 1, 2)
SMALL = (128, 128, 32)


@pytest.fixture(scope="module")
def scenes():
    out = []
    for s in SEEDS:
        t0 = time.perf_counter()
        sc = syn.generate_scene(s, faults=True)
        dt = time.perf_counter() - t0
        print(f"generate_scene({s}, faults=True) on {sc.grid_shape}: {dt:.2f} s, {len(sc.points)} points")
        out.append(sc)
    return out


def _voxel_of(points, origin=(0.0, -25.6, -2.0)):
    return np.floor((points[:, :3].astype(np.float64) - np.asarray(origin)) / syn.VOXEL_SIZE).astype(int)


def test_shapes_and_dtypes(scenes):
    sc = scenes[0]
    assert sc.labels.shape == sc.labels_clean.shape == (256, 256, 32)
    for a in (sc.labels, sc.labels_clean, sc.labels_annotated):
        assert a.dtype == np.uint8
    for a in (sc.invalid, sc.occluded, sc.occupancy, *sc.fault_masks.values()):
        assert a.dtype == bool and a.shape == (256, 256, 32)
    assert sc.points.dtype == np.float32 and sc.points.ndim == 2 and sc.points.shape[1] == 4
    assert sc.labels_clean.max() < 20
    assert sc.instances.dtype == np.int32
    # shipped labels = annotation with invalid -> 255 (preprocessing rule)
    np.testing.assert_array_equal(sc.labels, np.where(sc.invalid, IGNORE, sc.labels_annotated))


def test_every_class_present(scenes):
    present = np.zeros(20, bool)
    visible = np.zeros(20, bool)
    for sc in scenes:
        present[np.unique(sc.labels_clean)] = True
        u = np.unique(sc.labels)
        visible[u[u < 20]] = True
    missing = [SEMANTIC_KITTI.class_names[c] for c in range(1, 20) if not present[c]]
    assert not missing, f"classes absent from seeds {SEEDS}: {missing}"
    not_visible = [SEMANTIC_KITTI.class_names[c] for c in range(1, 20) if not visible[c]]
    assert not not_visible, f"classes never observed (all invalid): {not_visible}"


def _components(mask):
    ndimage = pytest.importorskip("scipy.ndimage")
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    return lab, n


def _extents(ii, jj, kk):
    """(length, width, height) in metres: horizontal PCA extents + vertical extent, voxel-inclusive."""
    xy = np.stack([ii, jj], 1).astype(float)
    xy -= xy.mean(0)
    _, vecs = np.linalg.eigh(np.cov(xy.T) + 1e-9 * np.eye(2))
    proj = xy @ vecs
    ext = proj.max(0) - proj.min(0) + 1.0
    return max(ext) * 0.2, min(ext) * 0.2, (kk.max() - kk.min() + 1) * 0.2


def test_car_sizes_realistic(scenes):
    sizes = []
    for sc in scenes:
        lab, n = _components(sc.labels_clean == syn.CAR)
        X, Y, _ = lab.shape
        for c in range(1, n + 1):
            ii, jj, kk = np.nonzero(lab == c)
            if ii.min() == 0 or jj.min() == 0 or ii.max() == X - 1 or jj.max() == Y - 1:
                continue  # cut by the grid border
            sizes.append(_extents(ii, jj, kk))
    sizes = np.array(sizes)
    print(f"{len(sizes)} cars, median L/W/H {np.median(sizes, 0).round(2)}, min {sizes.min(0)}, max {sizes.max(0)}")
    assert len(sizes) >= 10
    L, W, H = sizes.T
    assert np.all((L > 3.6) & (L < 5.6)), L
    assert np.all((W > 1.4) & (W < 2.5)), W
    assert np.all((H >= 1.2) & (H <= 1.8)), H
    assert 4.0 < np.median(L) < 5.2 and 1.6 < np.median(W) < 2.2


def test_other_thing_sizes(scenes):
    """Trucks longer than cars, people ~1.6-1.9 m tall and thin, poles taller than people."""
    for sc in scenes:
        for cls, (lo, hi), (hlo, hhi) in (
            (syn.TRUCK, (5.5, 9.8), (2.6, 3.8)),
            (syn.PERSON, (0.2, 1.0), (1.4, 2.0)),
        ):
            ids = np.unique(sc.instances[sc.labels_clean == cls])
            for i in ids[ids > 0]:
                m = (sc.instances == i) & (sc.labels_clean == cls)
                ii, jj, kk = np.nonzero(m)
                X, Y, _ = m.shape
                if ii.min() == 0 or jj.min() == 0 or ii.max() == X - 1 or jj.max() == Y - 1:
                    continue
                L, _, H = _extents(ii, jj, kk)
                assert lo <= L <= hi and hlo <= H <= hhi, (cls, L, H)


def test_vehicles_on_road_people_on_sidewalk(scenes):
    for sc in scenes:
        lab = sc.labels_clean
        for cls, allowed in ((syn.CAR, {syn.ROAD, syn.PARKING, syn.OTHER_GROUND}),
                             (syn.PERSON, {syn.SIDEWALK, syn.TERRAIN, syn.OTHER_GROUND})):  # fmt: skip
            m = lab == cls
            cols = m.any(2)
            kb = np.argmax(m, axis=2)  # lowest voxel of the class per column
            ii, jj = np.nonzero(cols)
            under = []
            for i, j in zip(ii, jj, strict=True):  # first non-empty voxel below (cars have ground clearance)
                below = lab[i, j, : kb[i, j]]
                nz = np.flatnonzero(below)
                under.append(below[nz[-1]] if nz.size else 0)
            frac = np.isin(under, list(allowed) + [cls]).mean()
            assert frac > 0.9, (cls, frac)


def test_points_inside_occupied_voxels(scenes):
    for sc in scenes:
        v = _voxel_of(sc.points)
        X, Y, Z = sc.grid_shape
        assert np.all((v >= 0) & (v < [X, Y, Z]))
        assert sc.occupancy[v[:, 0], v[:, 1], v[:, 2]].all()
        assert (sc.labels_clean[v[:, 0], v[:, 1], v[:, 2]] != 0).all()
        # per-point labels: the class of the (true) voxel each point hit
        assert sc.point_labels.dtype == np.uint8 and sc.point_labels.shape == (len(sc.points),)
        np.testing.assert_array_equal(sc.point_labels, sc.labels_clean[v[:, 0], v[:, 1], v[:, 2]])
        assert not sc.invalid[v[:, 0], v[:, 1], v[:, 2]].any()
        # occupancy is exactly the set of voxels with points
        occ = np.zeros(sc.grid_shape, bool)
        occ[v[:, 0], v[:, 1], v[:, 2]] = True
        np.testing.assert_array_equal(occ, sc.occupancy)
        rem = sc.points[:, 3]
        assert rem.min() >= 0 and rem.max() <= 1
        # near the surface: each hit voxel has a 6-neighbour seen as free space from the sensor
        free = ~sc.occluded
        pad = np.pad(free, 1)
        nb = np.zeros(len(v), bool)
        for a in range(3):
            for s in (-1, 1):
                o = v + 1
                o[:, a] += s
                nb |= pad[o[:, 0], o[:, 1], o[:, 2]]
        assert nb.mean() > 0.99
        # range: sensor at the origin, HDL-64 FOV
        r = np.linalg.norm(sc.points[:, :3], axis=1)
        el = np.degrees(np.arcsin(sc.points[:, 2] / r))
        assert el.max() < 2.5 and el.min() > -25.5


def test_invalid_and_occluded_plausible(scenes):
    for sc in scenes:
        # never observed from any position -> certainly not seen (as free) from the first one
        assert not (sc.invalid & ~sc.occluded).any()
        # most occluded space is invalid (underground, inside and behind objects, out of the FOV)
        assert sc.invalid.sum() / sc.occluded.sum() > 0.6
        # voxels with points are occluded (by themselves) but observed
        assert sc.occluded[sc.occupancy].all()
        # ground right in front of the sensor is observed, underground is not
        assert not sc.invalid[10:40, 120:136, 1].all()
        assert sc.invalid[:, :, 0].mean() > 0.95
        # most invalid voxels are hidden from the sensor position itself, and the other positions see more
        assert 0.5 < sc.invalid.mean() < 0.9


def test_more_scan_positions_observe_more():
    a = syn.generate_scene(7, grid_shape=SMALL, num_scan_positions=1)
    b = syn.generate_scene(7, grid_shape=SMALL, num_scan_positions=8)
    np.testing.assert_array_equal(a.labels_clean, b.labels_clean)
    # one position: invalid is exactly "occluded from the sensor and not hit by it"
    np.testing.assert_array_equal(a.invalid, a.occluded & ~a.occupancy)
    assert b.invalid.sum() < a.invalid.sum()
    assert not (b.invalid & ~a.invalid).any()


def test_determinism_by_seed():
    a = syn.generate_scene(11, grid_shape=SMALL, faults=True)
    b = syn.generate_scene(11, grid_shape=SMALL, faults=True)
    c = syn.generate_scene(12, grid_shape=SMALL, faults=True)
    for f in ("labels", "labels_clean", "invalid", "occluded", "occupancy", "points", "instances"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for k in a.fault_masks:
        np.testing.assert_array_equal(a.fault_masks[k], b.fault_masks[k])
    assert not np.array_equal(a.labels_clean, c.labels_clean)


def test_fault_masks_consistent(scenes):
    for sc in scenes:
        smear, iso = sc.fault_masks["smear"], sc.fault_masks["isolated"]
        assert smear.any() and iso.any()
        assert not (smear & iso).any()
        anyf = smear | iso
        # annotation differs from the truth exactly on the fault voxels
        np.testing.assert_array_equal(sc.labels_annotated != sc.labels_clean, anyf)
        assert (sc.labels_annotated[smear] == syn.CAR).all() and (sc.labels_clean[smear] == 0).all()
        # faults were observed: they reach the training target
        assert not sc.invalid[anyf].any()
        assert (sc.labels[anyf] == sc.labels_annotated[anyf]).all()
        # isolated voxels have no same-class 26-neighbour
        pad = np.pad(sc.labels_annotated.astype(int), 1, constant_values=-1)
        for i, j, k in zip(*np.nonzero(iso), strict=True):
            block = pad[i : i + 3, j : j + 3, k : k + 3]
            assert (block == sc.labels_annotated[i, j, k]).sum() == 1
        # smears are long: along the lane they exceed the 6 m car filter
        ii, jj, _ = np.nonzero(smear)
        assert max(ii.max() - ii.min(), jj.max() - jj.min()) * 0.2 > 5.0


def test_no_faults():
    sc = syn.generate_scene(3, grid_shape=SMALL, faults=False)
    np.testing.assert_array_equal(sc.labels_annotated, sc.labels_clean)
    assert not any(m.any() for m in sc.fault_masks.values())


def test_bad_arguments():
    with pytest.raises(ValueError, match="grid_shape"):
        syn.generate_scene(0, grid_shape=(64, 64, 8))
    with pytest.raises(ValueError, match="num_scan_positions"):
        syn.generate_scene(0, num_scan_positions=0)
    with pytest.raises(ValueError, match="sequences"):
        syn.parse_sequence_spec("00-8")
    assert syn.parse_sequence_spec("0:3, 08:2") == [("00", 3), ("08", 2)]


def test_write_sequences_tree(tmp_path):
    out = tmp_path / "tree"
    info = syn.write_sequences(out, "00:2,08:1", seed=4, faults=True, progress=False, grid_shape=SMALL)
    assert info["frames"] == 3
    lay = sk.SemanticKittiLayout(out, grid_shape=SMALL)
    assert lay.sequences() == ["00", "08"]
    assert lay.frames("00") == ["000000", "000005"] and lay.frames("08") == ["000000"]
    sc = syn.generate_scene(syn.frame_seed(4, "00", 1), grid_shape=SMALL, faults=True)
    np.testing.assert_array_equal(lay.load_target("00", "000005"), sc.labels)
    raw = lay.load_raw_label("00", "000005")
    assert set(np.unique(raw).tolist()) <= set(SEMANTIC_KITTI.learning_map_inv)  # raw ids, not learning ids
    np.testing.assert_array_equal(lay.load_input_occupancy("00", 5).astype(bool), sc.occupancy)
    np.testing.assert_array_equal(lay.load_occluded("00", 5).astype(bool), sc.occluded)
    np.testing.assert_array_equal(lay.load_points("00", 5), sc.points)
    assert lay.voxel_path("00", 5, "label").stat().st_size == 2 * np.prod(SMALL)
    assert lay.load_poses("00").shape == (6, 4, 4)
    calib = lay.load_calib("08")
    assert calib["P2"].shape == (4, 4)
    np.testing.assert_array_equal(lay.load_instances("00", 5), syn.frame_instances(sc))
    masks = syn.load_fault_masks(lay.voxel_path("00", 5, "faults.npz"))
    for k in syn.FAULT_NAMES:
        np.testing.assert_array_equal(masks[k], sc.fault_masks[k])
    # atomic: an existing tree is not overwritten by default, and nothing half-written is left behind
    with pytest.raises(FileExistsError):
        syn.write_sequences(out, "00:1", progress=False, grid_shape=SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tree"]


def test_frame_instances_are_one_class_each_on_things_only(scenes):
    things = SEMANTIC_KITTI.thing_ids(optional=True)
    for sc in scenes:
        inst = syn.frame_instances(sc)
        lab = sc.labels_annotated
        ids = np.unique(inst[inst > 0])
        assert inst.dtype == np.int32 and ids.tolist() == list(range(1, len(ids) + 1))
        assert np.isin(lab[inst > 0], things).all()
        assert not inst[sc.fault_masks["smear"] | sc.fault_masks["isolated"]].any()
        # every id is one class and one object of the scene; every thing voxel of the truth has an id
        pairs = np.unique(np.stack([inst[inst > 0], lab[inst > 0], sc.instances[inst > 0]]), axis=1)
        assert pairs.shape[1] == len(ids)
        truth = np.isin(lab, things) & (lab == sc.labels_clean) & (sc.instances > 0)
        np.testing.assert_array_equal(inst > 0, truth)
    # a rider and its bicycle share an object id in the scene but are two instances here
    sc = next(s for s in scenes if (s.labels_clean == syn.BICYCLIST).any())
    obj = int(np.bincount(sc.instances[sc.labels_clean == syn.BICYCLIST]).argmax())
    split = syn.frame_instances(sc)[sc.instances == obj]
    assert len(np.unique(split[split > 0])) == 2


def test_save_frame_writes_no_instances_without_ground_truth(tmp_path, scenes):
    lay = sk.SemanticKittiLayout(tmp_path, grid_shape=scenes[0].grid_shape)
    syn.save_frame(lay, "11", "000000", scenes[0], False, ground_truth=False)
    assert lay.voxel_path("11", 0, "bin").is_file() and not lay.voxel_path("11", 0, "inst").exists()


def test_cli_synth(tmp_path, capsys):
    from voxdet_jax.cli import main

    out = tmp_path / "cli"
    assert main(["synth", "--out", str(out), "--sequences", "08:1", "--seed", "3", "--no-progress"]) == 0
    lay = sk.SemanticKittiLayout(out)
    assert lay.frames("08") == ["000000"]
    target = lay.load_target("08", 0)  # the real readers load it (sizes checked by them)
    assert target.shape == (256, 256, 32) and (target == IGNORE).any() and (target == syn.ROAD).any()
    assert len(lay.load_points("08", 0)) > 10_000
    assert main(["synth", "--out", str(out), "--sequences", "bad"]) == 2
    assert "sequences" in capsys.readouterr().err
