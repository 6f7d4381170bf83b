"""Tests of voxdet_jax.metrics against transcriptions of the official evaluators (NumPy)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxdet_jax import metrics as M

C = 6


def _case(seed, shape=(2, 8, 6, 4), c=C, p_ignore=0.2):
    rng = np.random.default_rng(seed)
    target = rng.integers(0, c, size=shape).astype(np.int32)
    target[rng.random(shape) < p_ignore] = 255
    pred = np.where(rng.random(shape) < 0.6, np.where(target == 255, 0, target), rng.integers(0, c, size=shape))
    return pred.astype(np.int32), target


# ------------------------------------------------------------------------------------------------------------
# references: semantic-kitti-api (evaluate_completion.py + np_ioueval.iouEval) and MonoScene/VoxDet SSCMetrics
# ------------------------------------------------------------------------------------------------------------


def official_eval(pred, target, c):
    """evaluate_completion.py: mask target 255, np.add.at(conf, (pred, target), 1), iouEval with ignore=[]."""
    conf = np.zeros((c, c), np.int64)
    mask = target != 255
    np.add.at(conf, (pred[mask].reshape(-1), target[mask].reshape(-1)), 1)
    eps = np.finfo(np.float32).eps
    precision = np.sum(conf[1:, 1:]) / (np.sum(conf[1:, :]) + eps)
    recall = np.sum(conf[1:, 1:]) / (np.sum(conf[:, 1:]) + eps)
    acc_cmpltn = np.sum(conf[1:, 1:]) / (np.sum(conf) - conf[0, 0])
    tp = np.diag(conf)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + 1e-15)
    return conf, {"iou": acc_cmpltn, "precision": precision, "recall": recall}, iou, iou[1:].mean()


def sscmetrics_eval(pred, target, c):
    """SSCMetrics.add_batch + get_stats, per frame and per class, as the MonoScene/VoxDet code loops."""
    tps, fps, fns = np.zeros(c), np.zeros(c), np.zeros(c)
    ctp = cfp = cfn = 0
    for b in range(pred.shape[0]):
        y_true, y_pred = target[b].reshape(-1).copy(), pred[b].reshape(-1).copy()
        # completion
        p2, t2 = y_pred.copy(), y_true.copy()
        p2[t2 == 255] = 0
        t2[t2 == 255] = 0
        bt, bp = t2 > 0, p2 > 0
        ctp += np.sum(bt & bp)
        cfp += np.sum(~bt & bp)
        cfn += np.sum(bt & ~bp)
        # semantic
        valid = y_true != 255
        y_true, y_pred = y_true[valid], y_pred[valid]
        for j in range(c):
            tps[j] += np.sum((y_true == j) & (y_pred == j))
            fps[j] += np.sum((y_true != j) & (y_pred == j))
            fns[j] += np.sum((y_true == j) & (y_pred != j))
    if ctp != 0:
        comp = {"precision": ctp / (ctp + cfp), "recall": ctp / (ctp + cfn), "iou": ctp / (ctp + cfp + cfn)}
    else:
        comp = {"precision": 0.0, "recall": 0.0, "iou": 0.0}
    iou = tps / (tps + fps + fns + 1e-5)
    return comp, iou, np.mean(iou[1:])


# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_confusion_matrix_matches_np_add_at(seed):
    pred, target = _case(seed)
    ref, *_ = official_eval(pred, target, C)
    got = M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target), C)
    assert got.shape == (C, C)
    np.testing.assert_array_equal(np.asarray(got), ref)
    jitted = jax.jit(M.confusion_matrix, static_argnums=2)(jnp.asarray(pred), jnp.asarray(target), C)
    np.testing.assert_array_equal(np.asarray(jitted), ref)


def test_sum_of_partial_matrices_is_exact():
    """Half batches, or shards of X as a spatially sharded device would hold them, sum to the full matrix."""
    pred, target = _case(2, shape=(4, 8, 6, 4))
    full = np.asarray(M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target), C))
    halves = sum(
        np.asarray(M.confusion_matrix(jnp.asarray(pred[s]), jnp.asarray(target[s]), C))
        for s in (slice(0, 2), slice(2, 4))
    )
    np.testing.assert_array_equal(halves, full)
    # per-"device" matrices via vmap over a device axis of X shards
    per_dev = jax.vmap(lambda p, t: M.confusion_matrix(p, t, C))(
        jnp.asarray(pred.reshape(4, 4, 2, 6, 4).swapaxes(0, 1)),
        jnp.asarray(target.reshape(4, 4, 2, 6, 4).swapaxes(0, 1)),
    )
    np.testing.assert_array_equal(np.asarray(per_dev.sum(0)), full)
    # and update() accumulating the two halves in int64
    cm = M.update(None, pred[:2], target[:2], num_classes=C)
    cm = M.update(cm, pred[2:], target[2:])
    assert cm.dtype == np.int64
    np.testing.assert_array_equal(cm, full)


@pytest.mark.parametrize("seed", [3, 4])
def test_scores_match_official_and_sscmetrics(seed):
    pred, target = _case(seed)
    cm = M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target), C)
    _, comp_off, iou_off, miou_off = official_eval(pred, target, C)
    refs = {"official": (comp_off, iou_off, miou_off), "voxdet": sscmetrics_eval(pred, target, C)}
    for rule, (comp_ref, iou_ref, miou_ref) in refs.items():
        iou, miou = M.semantic_scores(cm, rule=rule)
        np.testing.assert_allclose(iou, iou_ref, rtol=1e-12, err_msg=rule)
        np.testing.assert_allclose(miou, miou_ref, rtol=1e-12, err_msg=rule)
        comp = M.completion_scores(cm, rule=rule)
        for k in ("iou", "precision", "recall"):
            np.testing.assert_allclose(comp[k], comp_ref[k], rtol=1e-12, err_msg=f"{rule} {k}")


def test_absent_class_scores_zero_and_counts_in_the_mean():
    pred, target = _case(5)
    pred[pred == 3] = 0
    target[target == 3] = 0  # class 3 absent from both
    cm = M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target), C)
    for rule in ("official", "voxdet"):
        iou, miou = M.semantic_scores(cm, rule=rule)
        assert iou[3] == 0.0
        np.testing.assert_allclose(miou, iou[1:].sum() / (C - 1), rtol=1e-12)
    _, _, iou_ref, miou_ref = official_eval(pred, target, C)
    np.testing.assert_allclose(M.semantic_scores(cm)[1], miou_ref, rtol=1e-12)
    # the two rules differ by about 1e-5/union per class
    d = M.semantic_scores(cm, "official")[0][1:] - M.semantic_scores(cm, "voxdet")[0][1:]
    assert np.all(d >= 0) and d.max() < 1e-5


def test_no_occupied_voxel_and_empty_matrix():
    target = np.zeros((1, 4, 4, 2), np.int32)
    pred = np.zeros_like(target)
    cm = M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target), C)
    for rule in ("official", "voxdet"):
        assert M.completion_scores(cm, rule) == {"iou": 0.0, "precision": 0.0, "recall": 0.0}
        assert M.semantic_scores(cm, rule)[1] == 0.0
    all_ignored = np.full_like(target, 255)
    cm0 = M.confusion_matrix(jnp.asarray(pred), jnp.asarray(all_ignored), C)
    assert int(cm0.sum()) == 0


def test_predictions_at_ignored_voxels_never_count():
    pred, target = _case(6)
    cm = np.asarray(M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target), C))
    pred2 = np.where(target == 255, 99, pred).astype(np.int32)  # garbage where ignored is harmless
    np.testing.assert_array_equal(np.asarray(M.confusion_matrix(jnp.asarray(pred2), jnp.asarray(target), C)), cm)
    assert cm.sum() == np.sum(target != 255)


def test_summarize_returns_python_floats():
    pred, target = _case(7)
    cm = M.update(None, pred, target, num_classes=C)
    names = [f"c{i}" for i in range(C)]
    out = M.summarize(cm, rule="official", class_names=names)
    assert set(out) == {"completion_iou", "completion_precision", "completion_recall", "miou"} | {
        f"iou_{n}" for n in names
    }
    assert all(type(v) is float for v in out.values())
    _, comp_ref, iou_ref, miou_ref = official_eval(pred, target, C)
    assert out["miou"] == pytest.approx(miou_ref, rel=1e-12)
    assert out["completion_iou"] == pytest.approx(comp_ref["iou"], rel=1e-12)
    assert out["iou_c2"] == pytest.approx(iou_ref[2], rel=1e-12)
    out2 = M.summarize(cm, rule="voxdet")
    assert "iou_0" in out2
    # update with a precomputed (e.g. device-summed) matrix
    np.testing.assert_array_equal(M.update(cm, cm, None), 2 * cm)


def test_errors():
    pred, target = _case(8)
    with pytest.raises(ValueError, match="pred"):
        M.confusion_matrix(jnp.asarray(pred[:1]), jnp.asarray(target), C)
    bad = pred.copy()
    bad[target != 255] = C  # out of range at evaluated voxels: the official script crashes there too
    with pytest.raises(ValueError, match="pred"):
        M.confusion_matrix(jnp.asarray(bad), jnp.asarray(target), C)
    badt = target.copy()
    badt[0, 0, 0, 0] = 17
    with pytest.raises(ValueError, match="target"):
        M.confusion_matrix(jnp.asarray(pred), jnp.asarray(badt), C)
    with pytest.raises(ValueError, match="target"):
        M.confusion_matrix(jnp.asarray(pred), jnp.asarray(target.astype(np.float32)), C)
    with pytest.raises(ValueError, match="rule"):
        M.semantic_scores(np.eye(C, dtype=np.int64), rule="paper")
    with pytest.raises(ValueError, match="cm"):
        M.completion_scores(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="num_classes"):
        M.update(None, pred, target)
    # under jit out-of-range voxels cannot raise: they are dropped
    cm = jax.jit(M.confusion_matrix, static_argnums=2)(jnp.asarray(bad), jnp.asarray(target), C)
    assert int(cm.sum()) == 0
