"""Instances from semantics + offsets (``voxdet_jax.ops.instances``) on constructed scenes with exact answers."""

from __future__ import annotations

import numpy as np
import pytest

from voxdet_jax import instance_metrics as im
from voxdet_jax.data.labels import SEMANTIC_KITTI
from voxdet_jax.ops import instances as inst
from voxdet_jax.ops import voxnt

THINGS = SEMANTIC_KITTI.thing_ids()
CAR, BICYCLE, PERSON, BICYCLIST, ROAD = 1, 2, 6, 7, 9
SHAPE = (32, 32, 8)


def _scene(boxes):
    """Labels on a road slab and GT instance ids from ``[(class, (x0, x1, y0, y1, z0, z1)), ...]``."""
    labels = np.zeros(SHAPE, np.uint8)
    labels[:, :, :2] = ROAD
    ids = np.zeros(SHAPE, np.int32)
    for n, (c, (x0, x1, y0, y1, z0, z1)) in enumerate(boxes, start=1):
        labels[x0:x1, y0:y1, z0:z1] = c
        ids[x0:x1, y0:y1, z0:z1] = n
    return labels, ids


def _outputs(labels, ids=None, stride=4):
    """Perfect logits and the VoxNT offsets at the anchors: released (``ids=None``) or instance-aware (runs also
    end between instances; written with a relabelling so that it does not depend on the op under test)."""
    key = labels.copy()
    if ids is not None:
        for n in np.unique(ids[ids > 0]):
            key[ids == n] = 100 + n
    logits = 10.0 * np.eye(20, dtype=np.float32)[labels[None]]
    offsets = np.asarray(voxnt.official_offsets(voxnt.run_lengths(key[None])))[:, ::stride, ::stride, ::stride]
    return logits, offsets


def _partition(ids):
    """The instance partition as a set of frozensets of flat voxel indices (independent of the numbering)."""
    return {frozenset(np.flatnonzero(ids.ravel() == k).tolist()) for k in np.unique(ids) if k}


def _pq(found, labels, ids):
    pred_sem = np.where(found.ids > 0, found.classes[np.maximum(found.ids, 1) - 1], labels)
    stats = im.panoptic_stats(pred_sem, found.ids, labels, ids, num_classes=20, thing_ids=THINGS)
    return im.panoptic_scores(stats, SEMANTIC_KITTI.class_names, THINGS)


SEPARATED = [(CAR, (2, 10, 3, 7, 2, 7)), (CAR, (20, 30, 2, 8, 2, 6)), (PERSON, (4, 6, 20, 22, 2, 8))]


def test_separated_objects_are_recovered_exactly_and_score_pq_one():
    labels, ids = _scene(SEPARATED)
    (found,) = inst.extract_instances(*_outputs(labels), thing_ids=THINGS)
    assert _partition(found.ids) == _partition(ids)
    assert sorted(found.classes.tolist()) == [CAR, CAR, PERSON]
    want = {tuple(float(v) for v in b) for _, b in SEPARATED}
    assert {tuple(b.tolist()) for b in found.boxes} == want
    assert found.sizes.sum() == np.count_nonzero(ids)
    assert np.all(np.diff(found.scores) <= 0) and np.all((found.scores > 0) & (found.scores <= 1))
    s = _pq(found, labels, ids)
    assert s["pq_things"] == pytest.approx(1.0) and s["rq_things"] == 1.0 and s["sq_things"] == pytest.approx(1.0)


def test_touching_same_class_objects_need_the_instance_aware_target():
    boxes = [(CAR, (2, 10, 3, 7, 2, 7)), (CAR, (10, 18, 3, 7, 2, 7))]
    labels, ids = _scene(boxes)
    # the released VoxNT runs go through both cars: one box, one instance (what the released target can express)
    (released,) = inst.extract_instances(*_outputs(labels), thing_ids=THINGS)
    assert len(released) == 1 and released.boxes[0].tolist() == [2, 18, 3, 7, 2, 7]
    # instance-aware runs stop between them: the anchor cell x 8..11 straddles both cars, its voxels x 10, 11
    # belong to the second car's box, not the first's
    (aware,) = inst.extract_instances(*_outputs(labels, ids), thing_ids=THINGS)
    assert _partition(aware.ids) == _partition(ids)
    # connected components cannot separate them either
    cc = inst.connected_components(labels, thing_ids=THINGS)
    assert len(cc) == 1


def test_nested_classes_stay_separate_instances():
    # a bicyclist standing inside the footprint of its bicycle: adjacent voxels, different classes
    labels, ids = _scene([(BICYCLE, (4, 12, 4, 8, 2, 5)), (BICYCLIST, (7, 9, 5, 7, 5, 8))])
    (found,) = inst.extract_instances(*_outputs(labels), thing_ids=THINGS)
    assert _partition(found.ids) == _partition(ids)
    assert sorted(found.classes.tolist()) == [BICYCLE, BICYCLIST]
    assert _pq(found, labels, ids)["pq_things"] == pytest.approx(1.0)


def test_an_object_between_anchors_comes_from_the_leftover_components():
    # a 1x1 person column at x = y = 2 holds no anchor (anchors every 4 voxels): found all the same, once
    labels, ids = _scene([(PERSON, (2, 3, 2, 3, 2, 8)), (CAR, (12, 20, 12, 16, 2, 7))])
    (found,) = inst.extract_instances(*_outputs(labels), thing_ids=THINGS)
    assert _partition(found.ids) == _partition(ids)


def test_a_leftover_strip_between_touching_objects_is_shared_by_nearest_voxel():
    # two touching cars of 160 voxels whose proposals are cut short (offsets halved): the voxels no box claims form
    # one strip across both cars, which is shared by nearest grouped voxel (140 / 180), not given whole to one car
    labels, ids = _scene([(CAR, (4, 12, 4, 8, 2, 7)), (CAR, (12, 20, 4, 8, 2, 7))])
    logits, offsets = _outputs(labels, ids)
    (found,) = inst.extract_instances(logits, offsets * 0.5, thing_ids=THINGS)
    assert len(found) == 2 and sorted(found.sizes.tolist()) == [140, 180]
    for k in (1, 2):
        gt = np.bincount(ids[found.ids == k]).argmax()
        both = np.count_nonzero((found.ids == k) & (ids == gt))
        assert both / np.count_nonzero((found.ids == k) | (ids == gt)) > 0.85


def test_corner_voxels_outside_every_box_join_the_object_they_touch():
    # an L-shaped car: the short leg holds no anchor and lies outside the long leg's boxes
    labels, ids = _scene([(CAR, (4, 14, 4, 8, 2, 7))])
    labels[13:15, 8:10, 2:7], ids[13:15, 8:10, 2:7] = CAR, 1
    (found,) = inst.extract_instances(*_outputs(labels), thing_ids=THINGS)
    assert len(found) == 1 and found.sizes[0] == np.count_nonzero(ids)
    assert found.boxes[0].tolist() == [4, 15, 4, 10, 2, 7]


@pytest.mark.parametrize("with_road", [False, True])
def test_empty_scenes_give_no_instances(with_road):
    labels = np.zeros(SHAPE, np.uint8)
    if with_road:
        labels[:, :, :2] = ROAD
    (found,) = inst.extract_instances(*_outputs(labels), thing_ids=THINGS)
    assert len(found) == 0 and not found.ids.any()
    assert found.boxes.shape == (0, 6) and found.scores.shape == (0,)
    assert len(inst.connected_components(labels, thing_ids=THINGS)) == 0


def test_batch_frames_are_independent_and_semantics_can_be_given():
    a, ids_a = _scene(SEPARATED)
    b, ids_b = _scene([(CAR, (2, 10, 3, 7, 2, 7))])
    la, oa = _outputs(a)
    lb, ob = _outputs(b)
    both = inst.extract_instances(np.concatenate([la, lb]), np.concatenate([oa, ob]), thing_ids=THINGS)
    assert [_partition(f.ids) for f in both] == [_partition(ids_a), _partition(ids_b)]
    # ground-truth semantics with uninformative logits: the same instances, scored by centerness alone
    (given,) = inst.extract_instances(np.zeros_like(la), oa, thing_ids=THINGS, semantics=a[None])
    assert _partition(given.ids) == _partition(ids_a)


def test_connected_components_are_26_connected_and_class_aware():
    labels = np.zeros((6, 6, 6), np.uint8)
    labels[0, 0, 0] = labels[1, 1, 1] = CAR  # diagonal neighbours: one component
    labels[4, 4, 4] = CAR
    labels[3, 3, 3] = PERSON  # touches both, other class: its own instance
    conf = np.full(labels.shape, 0.5, np.float32)
    conf[4, 4, 4] = 0.9
    cc = inst.connected_components(labels, thing_ids=THINGS, scores=conf)
    assert sorted(cc.sizes.tolist()) == [1, 1, 2]
    assert cc.scores.tolist() == pytest.approx([0.9, 0.5, 0.5])
    assert cc.classes[0] == CAR and cc.boxes[0].tolist() == [4, 5, 4, 5, 4, 5]


def test_proposals_and_centerness_follow_the_released_offsets():
    labels, _ = _scene([(CAR, (2, 10, 3, 7, 2, 7))])
    logits, offsets = _outputs(labels)
    p = inst.offset_proposals(logits, offsets)
    # anchor (4, 4, 4) (offset cell (1, 1, 1)): runs x+ 6, x- 3, y+ 3, y- 2, z+ 3, z- 3 -> box [2,10)x[3,7)x[2,7)
    np.testing.assert_allclose(np.asarray(p["boxes"][0, 1, 1, 1]), [2, 10, 3, 7, 2, 7], atol=1e-4)
    assert int(p["classes"][0, 1, 1, 1]) == CAR
    want = ((3 / 6) * (2 / 3) * 1.0) ** (1 / 3)
    assert float(p["centerness"][0, 1, 1, 1]) == pytest.approx(want, rel=1e-5)
    assert float(inst.centerness(np.array([2, 2, 5, 5, 1, 1]))) == pytest.approx(1.0)
    assert float(inst.centerness(np.array([0, 2, 5, 5, 1, 1]))) == 0.0


def test_group_proposals_nms_groups_nested_boxes_not_touching_ones():
    boxes = np.array([[0, 8, 0, 4, 0, 4], [1, 7, 1, 3, 0, 4], [8, 16, 0, 4, 0, 4], [0, 8, 0, 4, 0, 4]], float)
    group, kept = inst.group_proposals(boxes, np.array([1, 1, 1, 2]), np.array([0.9, 0.5, 0.8, 0.7]))
    assert kept.tolist() == [0, 2, 3]
    assert group.tolist() == [0, 0, 1, 2]
    merged, mboxes, roots = inst.merge_groups(np.array([0, 1]), np.array([[0, 8, 0, 4, 0, 4], [2, 9, 0, 4, 0, 4]]),
                                              np.array([1, 1]))  # fmt: skip
    assert merged.tolist() == [0, 0] and roots.tolist() == [0] and mboxes[0].tolist() == [0, 9, 0, 4, 0, 4]
    # a cabin on a body (footprint inside, z ranges touching) merges; a car beside it (touching along x) does not
    stacked = np.array([[0, 8, 0, 4, 0, 3], [2, 6, 1, 3, 3, 5], [8, 16, 0, 4, 0, 3]], float)
    merged, _, roots = inst.merge_groups(np.arange(3), stacked, np.array([1, 1, 1]))
    assert merged.tolist() == [0, 0, 1] and roots.tolist() == [0, 2]


def test_boxes_to_metres():
    m = inst.boxes_to_metres(np.array([[0, 256, 0, 256, 0, 32]]), 0.2, (0.0, -25.6, -2.0))
    np.testing.assert_allclose(m, [[0, 51.2, -25.6, 25.6, -2.0, 4.4]])


@pytest.mark.parametrize(
    "logits_shape, offsets_shape, match",
    [
        ((1, 32, 32, 8), (1, 8, 8, 2, 6), "logits"),
        ((1, 32, 32, 8, 20), (1, 8, 8, 2, 5), "offsets"),
        ((1, 32, 32, 8, 20), (1, 6, 8, 2, 6), "must divide"),
        ((1, 32, 32, 8, 20), (2, 8, 8, 2, 6), "batch"),
    ],
)
def test_bad_shapes_are_named(logits_shape, offsets_shape, match):
    with pytest.raises(ValueError, match=match):
        inst.extract_instances(np.zeros(logits_shape, np.float32), np.zeros(offsets_shape, np.float32),
                               thing_ids=THINGS)  # fmt: skip


def test_bad_arguments_are_named():
    logits, offsets = _outputs(_scene([])[0])
    with pytest.raises(ValueError, match="thing_ids"):
        inst.extract_instances(logits, offsets, thing_ids=())
    with pytest.raises(ValueError, match="semantics"):
        inst.extract_instances(logits, offsets, thing_ids=THINGS, semantics=np.zeros((1, 4, 4, 4), np.int32))
    with pytest.raises(ValueError, match="overlap"):
        inst.extract_instances(logits, offsets, thing_ids=THINGS, overlap=0.0)
    with pytest.raises(ValueError, match="semantics"):
        inst.connected_components(np.zeros((4, 4), np.int32), thing_ids=THINGS)
    with pytest.raises(ValueError, match="logits: expected a floating"):
        inst.extract_instances(logits.astype(np.int32), offsets, thing_ids=THINGS)
