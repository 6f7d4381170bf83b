"""Panoptic quality (PaSCo's rules) and 3-D box AP on small hand-made frames, expected values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from voxdet_jax.instance_metrics import (
    BoxAPAccumulator,
    InstanceScorer,
    PanopticStats,
    average_precision,
    box_ap,
    box_iou_3d,
    boxes_from_instances,
    panoptic_scores,
    panoptic_stats,
)

# 0 empty, 1 car, 2 person (things), 3 road, 4 building (stuff)
NAMES = ("empty", "car", "person", "road", "building")
C, THINGS = len(NAMES), (1, 2)
SHAPE = (12, 6, 4)


def _scene():
    """Two cars (one at x 0..2, one at x 4..6), a person, a road slab, a building; 2 ignored voxels."""
    sem = np.zeros(SHAPE, np.int32)
    inst = np.zeros(SHAPE, np.int32)
    sem[:, :, 0] = 3  # road
    sem[0:2, 0:2, 1:3], inst[0:2, 0:2, 1:3] = 1, 1
    sem[4:6, 0:2, 1:3], inst[4:6, 0:2, 1:3] = 1, 2  # second car, not touching the first
    sem[8, 4, 1:3], inst[8, 4, 1:3] = 2, 3
    sem[10:12, 4:6, 1:4] = 4  # building
    sem[11, 0, 3] = 255
    sem[11, 1, 3] = 255
    return sem, inst


def _stats(ps, pi, gs, gi, **kw):
    return panoptic_stats(ps, pi, gs, gi, num_classes=C, thing_ids=THINGS, **kw)


def _line(n):
    """A frame whose GT is one car of ``n`` voxels along x at (y, z) = (0, 0)."""
    sem, inst = np.zeros((n + 2, 2, 2), np.int32), np.zeros((n + 2, 2, 2), np.int32)
    sem[:n, 0, 0], inst[:n, 0, 0] = 1, 7
    return sem, inst


def test_perfect_prediction_scores_one_and_absent_classes_are_left_out():
    gs, gi = _scene()
    pred_inst = gi * 5  # other ids, same partition
    st = _stats(gs.clip(0, 4), pred_inst, gs, gi)
    np.testing.assert_array_equal(st.tp, [0, 2, 1, 1, 1])
    assert st.fp.sum() == st.fn.sum() == 0
    s = panoptic_scores(st, NAMES, THINGS)
    for k in ("pq", "sq", "rq", "pq_dagger", "pq_things", "pq_stuff", "pq_car", "rq_road", "sq_building"):
        assert s[k] == pytest.approx(1.0), k
    assert (s["n_classes"], s["n_things"], s["n_stuff"]) == (4, 2, 2)
    # a class that never appears: no keys, not in the means
    st6 = panoptic_stats(gs.clip(0, 4), pred_inst, gs, gi, num_classes=6, thing_ids=THINGS)
    s6 = panoptic_scores(st6, (*NAMES, "pole"), THINGS)
    assert "pq_pole" not in s6 and "pq_empty" not in s6 and s6["pq"] == 1.0 and s6["n_classes"] == 4


def test_split_instance_one_tp_one_fp():
    gs, gi = _line(10)
    ps, pi = gs.copy(), gi.copy()
    pi[:6, 0, 0], pi[6:10, 0, 0] = 1, 2  # IoU 6/10 = 0.6 (match) and 4/10 (false positive)
    st = _stats(ps, pi, gs, gi)
    assert (st.tp[1], st.fp[1], st.fn[1]) == (1, 1, 0)
    s = panoptic_scores(st, NAMES, THINGS)
    assert s["sq_car"] == pytest.approx(0.6)
    assert s["rq_car"] == pytest.approx(1 / 1.5)
    assert s["pq_car"] == pytest.approx(0.6 / 1.5) == s["pq"] == s["pq_things"]
    assert s["n_stuff"] == 0 and s["pq_stuff"] == 0.0


def test_iou_exactly_half_is_not_a_match():
    gs, gi = _line(10)
    ps, pi = np.zeros_like(gs), np.zeros_like(gi)
    ps[:5, 0, 0], pi[:5, 0, 0] = 1, 3  # IoU 5/10
    st = _stats(ps, pi, gs, gi)
    assert (st.tp[1], st.fp[1], st.fn[1]) == (0, 1, 1)
    assert panoptic_scores(st, NAMES, THINGS)["pq"] == 0.0
    ps[5, 0, 0], pi[5, 0, 0] = 1, 3  # 6/10
    assert _stats(ps, pi, gs, gi).tp[1] == 1


def test_stuff_is_one_segment_per_class_and_low_overlap_is_not_a_false_positive():
    gs = np.zeros((10, 2, 1), np.int32)
    gs[:, 0, 0] = 3  # road, 10 voxels
    ps = np.zeros_like(gs)
    ps[:4, 0, 0] = 3  # 4 of them: IoU 0.4
    pi = np.arange(gs.size, dtype=np.int32).reshape(gs.shape)  # instance ids of stuff are not read
    st = _stats(ps, pi, gs, np.zeros_like(gs))
    # PaSCo: GT unmatched (FN), the overlapping prediction is not a FP; its IoU feeds PQ-dagger
    assert (st.tp[3], st.fp[3], st.fn[3]) == (0, 0, 1)
    assert (st.stuff_iou_sum[3], st.stuff_pairs[3]) == (pytest.approx(0.4), 1)
    s = panoptic_scores(st, NAMES, THINGS)
    assert s["pq_road"] == 0.0 and s["pq_dagger"] == pytest.approx(0.4)
    ps[:, 0, 0] = 3
    ps[0, 1, 0] = 3  # whole road + 1 spill: one segment, IoU 10/11
    s = panoptic_scores(_stats(ps, pi, gs, np.zeros_like(gs)), NAMES, THINGS)
    assert s["pq_road"] == pytest.approx(10 / 11) == s["pq_dagger"] == s["sq_stuff"]
    assert s["rq_road"] == 1.0


def test_ignored_voxels_and_gt_thing_voxels_without_id_are_cropped_from_both_sides():
    gs, gi = _line(10)
    gs[10:12, 0, 0] = 255  # the prediction spills into 2 ignored voxels ...
    gs[9, 0, 0], gi[9, 0, 0] = 1, 0  # ... and one GT car voxel has no instance id
    ps, pi = np.zeros_like(gs), np.zeros_like(gi)
    ps[:12, 0, 0], pi[:12, 0, 0] = 1, 1
    s = panoptic_scores(_stats(ps, pi, gs, gi), NAMES, THINGS)
    assert s["pq"] == pytest.approx(1.0)  # 9 evaluated voxels on each side
    # a prediction entirely in ignored voxels does not exist; one partly there is cropped to its evaluated part
    ps2, pi2 = ps.copy(), pi.copy()
    ps2[10:12, 1, 1], pi2[10:12, 1, 1] = 2, 4
    gs[10:12, 1, 1] = 255
    st = _stats(ps2, pi2, gs, gi)
    assert st.fp.sum() == 0 and st.tp[1] == 1
    gs[11, 1, 1] = 0
    st = _stats(ps2, pi2, gs, gi)
    assert st.fp[2] == 1  # its one evaluated voxel is a false positive (no 50 % void rule in PaSCo)
    # predicted thing voxels without an instance id belong to no segment
    pi3 = pi.copy()
    pi3[:] = 0
    st = _stats(ps, pi3, gs, gi)
    assert (st.tp[1], st.fp[1], st.fn[1]) == (0, 0, 1)


def test_min_gt_size_turns_small_gt_instances_into_ignore():
    gs, gi = _scene()
    ps, pi = np.zeros_like(gs), np.zeros_like(gi)
    st = _stats(ps, pi, gs, gi, min_gt_size=8)  # the 2-voxel person is dropped, the 8-voxel cars kept
    assert (st.fn[1], st.fn[2]) == (2, 0)


def test_empty_frames_give_no_nan_and_accumulate():
    z = np.zeros((3, 3, 2), np.int32)
    st = _stats(z, z, z, z)
    s = panoptic_scores(st, NAMES, THINGS)
    assert all(math.isfinite(v) for v in s.values())
    assert s["pq"] == s["pq_dagger"] == s["n_classes"] == 0.0
    assert not any(k.startswith("pq_") and k.removeprefix("pq_") in NAMES for k in s)
    gs, gi = _line(10)
    one = _stats(gs, gi, gs, gi)
    total = sum([st, one, one])
    assert isinstance(total, PanopticStats) and total.tp[1] == 2
    assert panoptic_scores(total, NAMES, THINGS)["pq"] == 1.0
    assert box_ap([], [], class_names=NAMES, thing_ids=THINGS) == {"ap25": 0.0, "ap50": 0.0, "n_ap_classes": 0.0}


def test_box_iou_3d_known_boxes():
    a = np.array([[0, 2, 0, 2, 0, 2], [0, 0, 0, 1, 0, 1]], np.float32)  # a cube, a flat box
    b = np.array([[1, 3, 0, 2, 0, 2], [5, 6, 5, 6, 5, 6], [0, 2, 0, 2, 0, 2], [0, 0, 0, 1, 0, 1]], np.float32)
    iou = box_iou_3d(a, b)
    np.testing.assert_allclose(iou, [[4 / 12, 0, 1, 0], [0, 0, 0, 0]])
    assert box_iou_3d(np.zeros((0, 6)), b).shape == (0, 4)


def test_boxes_from_instances_are_tight_half_open_extents():
    gs, gi = _scene()
    boxes, classes, ids = boxes_from_instances(gs, gi, THINGS)
    np.testing.assert_array_equal(classes, [1, 1, 2])
    np.testing.assert_array_equal(ids, [1, 2, 3])
    np.testing.assert_array_equal(boxes, [[0, 2, 0, 2, 1, 3], [4, 6, 0, 2, 1, 3], [8, 9, 4, 5, 1, 3]])
    assert boxes.dtype == np.float32 and classes.dtype == ids.dtype == np.int32
    assert boxes_from_instances(np.zeros((2, 2, 2), int), np.zeros((2, 2, 2), int), THINGS)[0].shape == (0, 6)


def test_box_ap_perfect_and_a_known_precision_recall_curve():
    gs, gi = _scene()
    gb, gc, _ = boxes_from_instances(gs, gi, THINGS)
    s = box_ap([(gb, gc, np.ones(3))], [(gb, gc)], class_names=NAMES, thing_ids=THINGS)
    assert s == {"ap25_car": 1.0, "ap50_car": 1.0, "ap25_person": 1.0, "ap50_person": 1.0, "ap25": 1.0,
                 "ap50": 1.0, "n_ap_classes": 2.0}  # fmt: skip

    # class car, 3 GT boxes over 2 frames; ranked predictions: TP, FP (duplicate of the same GT), TP, FP (miss)
    # recall 1/3, 1/3, 2/3, 2/3; precision 1, 1/2, 2/3, 1/2 -> AP = 1/3 * 1 + 1/3 * 2/3 = 5/9
    g0 = np.array([[0, 2, 0, 2, 0, 2], [10, 12, 0, 2, 0, 2]], float)
    g1 = np.array([[0, 2, 0, 2, 0, 2]], float)
    p0 = np.array([[0, 2, 0, 2, 0, 2], [0, 2, 0, 2, 0, 1.9], [20, 22, 0, 2, 0, 2]], float)
    p1 = np.array([[0, 2, 0, 2, 0, 2]], float)
    preds = [(p0, np.array([1, 1, 1]), np.array([0.9, 0.8, 0.6])), (p1, np.array([1]), np.array([0.7]))]
    gts = [(g0, np.array([1, 1])), (g1, np.array([1]))]
    s = box_ap(preds, gts, class_names=NAMES, thing_ids=THINGS)
    assert s["ap50_car"] == pytest.approx(5 / 9) == s["ap50"] == s["ap25"]
    assert "ap50_person" not in s and s["n_ap_classes"] == 1.0
    assert average_precision([1 / 3, 1 / 3, 2 / 3, 2 / 3], [1, 0.5, 2 / 3, 0.5]) == pytest.approx(5 / 9)

    # a prediction at IoU 1/3 counts at 0.25, not at 0.5; a prediction of another class or frame never matches
    acc = BoxAPAccumulator()
    acc.add([[1, 3, 0, 2, 0, 2], [0, 2, 0, 2, 0, 2]], [1, 2], [0.5, 0.9], g1, [1])
    acc.add(np.zeros((0, 6)), np.zeros(0, int), np.zeros(0), np.zeros((0, 6)), np.zeros(0, int))
    s = acc.scores(NAMES, THINGS)
    assert (s["ap25"], s["ap50"]) == (1.0, 0.0)


@pytest.mark.parametrize(
    "call,name",
    [
        (lambda: _stats(np.zeros((2, 2, 3), int), *[np.zeros((2, 2, 2), int)] * 3), "pred_sem"),
        (lambda: _stats(*[np.zeros((2, 2, 2), int)] * 3, np.zeros((2, 2, 2))), "gt_inst"),
        (lambda: _stats(*[np.zeros((4, 2), int)] * 4), "gt_sem"),
        (lambda: _stats(np.full((2, 2, 2), C), *[np.zeros((2, 2, 2), int)] * 3), "pred_sem"),
        (lambda: _stats(*[np.zeros((2, 2, 2), int)] * 2, np.full((2, 2, 2), 9), np.zeros((2, 2, 2), int)), "gt_sem"),
        (
            lambda: _stats(np.zeros((2, 2, 2), int), np.full((2, 2, 2), -1), *[np.zeros((2, 2, 2), int)] * 2),
            "pred_inst",
        ),
        (lambda: panoptic_stats(*[np.zeros((2, 2, 2), int)] * 4, num_classes=C, thing_ids=(0,)), "thing_ids"),
        (lambda: panoptic_scores(PanopticStats.zeros(C), NAMES[:3], THINGS), "class_names"),
        (lambda: box_iou_3d(np.zeros((2, 4)), np.zeros((1, 6))), "a"),
        (lambda: box_iou_3d(np.zeros((1, 6)), [[1, 0, 0, 1, 0, 1]]), "b"),
        (lambda: box_ap([], [(np.zeros((0, 6)), [])], class_names=NAMES, thing_ids=THINGS), "preds"),
        (lambda: BoxAPAccumulator().add(np.zeros((2, 6)), [1], [0.5, 0.5], np.zeros((0, 6)), []), "pred_classes"),
        (lambda: BoxAPAccumulator().add(np.zeros((1, 6)), [1.5], [0.5], np.zeros((0, 6)), []), "pred_classes"),
    ],
)
def test_bad_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def _reference_stats(ps, pi, gs, gi, ignore=255):
    """The same rules as a plain loop over voxels and segment pairs (dicts, no vectorisation)."""
    things = set(THINGS)
    gt_seg, pred_seg = {}, {}
    for v in np.ndindex(gs.shape):
        g, p = int(gs[v]), int(ps[v])
        if g == ignore or (g in things and gi[v] == 0):
            continue
        if g:
            gt_seg.setdefault((g, int(gi[v]) if g in things else 0), set()).add(v)
        if p and not (p in things and pi[v] == 0):
            pred_seg.setdefault((p, int(pi[v]) if p in things else 0), set()).add(v)
    st = {k: np.zeros(C) for k in ("tp", "fp", "fn", "iou_sum", "stuff_iou_sum", "stuff_pairs")}
    g_hit, p_hit = set(), set()
    for gk, gv in gt_seg.items():
        for pk, pv in pred_seg.items():
            inter = len(gv & pv)
            if gk[0] != pk[0] or inter == 0:
                continue
            iou = inter / len(gv | pv)
            if gk[0] not in things:
                st["stuff_iou_sum"][gk[0]] += iou
                st["stuff_pairs"][gk[0]] += 1
                p_hit.add(pk)
            if iou > 0.5:
                st["tp"][gk[0]] += 1
                st["iou_sum"][gk[0]] += iou
                g_hit.add(gk)
                p_hit.add(pk)
    for gk in set(gt_seg) - g_hit:
        st["fn"][gk[0]] += 1
    for pk in set(pred_seg) - p_hit:
        st["fp"][pk[0]] += 1
    return st


def test_matches_a_plain_loop_on_random_frames():
    rng = np.random.default_rng(0)
    for _ in range(4):
        gs = rng.choice([0, 1, 1, 2, 3, 4, 255], size=(6, 5, 3)).astype(np.int32)
        ps = np.where(rng.random(gs.shape) < 0.7, gs.clip(0, 4), rng.integers(0, C, gs.shape)).astype(np.int32)
        gi, pi = (rng.integers(0, 4, gs.shape).astype(np.int32) for _ in range(2))
        pi = np.where(rng.random(gs.shape) < 0.6, gi, pi)
        ref, got = _reference_stats(ps, pi, gs, gi), _stats(ps, pi, gs, gi)
        assert ref["tp"].sum() > 0
        for k, v in ref.items():
            np.testing.assert_allclose(getattr(got, k), v, err_msg=k)


def test_instance_scorer_accumulates_the_panoptic_and_box_scores():
    sem = np.zeros((6, 6, 4), np.int64)
    inst = np.zeros_like(sem)
    sem[0:2, 0:2, 0:2], inst[0:2, 0:2, 0:2] = 1, 1
    sem[4:6, 4:6, 0:3], inst[4:6, 4:6, 0:3] = 1, 2
    sem[:, :, 3] = 9
    names = ("empty",) + tuple(f"c{i}" for i in range(1, 20))
    boxes, classes, _ = boxes_from_instances(sem, inst, (1,))
    scorer = InstanceScorer(names, (1,))
    for _ in range(2):
        scorer.add(sem, inst, boxes, classes, np.array([0.9, 0.8]), sem, inst)
    s = scorer.scores()
    assert s["pq"] == pytest.approx(1.0) and s["pq_things"] == pytest.approx(1.0) and s["ap50"] == pytest.approx(1.0)
    assert scorer.instances == 4
    # the same as composing the parts by hand
    stats = panoptic_stats(sem, inst, sem, inst, num_classes=20, thing_ids=(1,))
    assert s["sq_things"] == panoptic_scores(stats + stats, names, (1,))["sq_things"]
