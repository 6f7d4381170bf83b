"""Tests of voxdet_jax.losses: official fixtures (values and gradients), NumPy references, live torch."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import torch_or_skip

from voxdet_jax import losses as L

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

# spec official_voxdet.md §5: w = 1/ln(freq + 0.001) as listed there
SPEC_WEIGHTS_SEMANTICKITTI = np.array(
    [0.044617, 0.060334, 0.085200, 0.085578, 0.074740, 0.073424, 0.080129, 0.079645, 0.081769, 0.055749,
     0.065273, 0.056755, 0.068328, 0.056004, 0.060348, 0.052964, 0.068781, 0.057387, 0.071649, 0.078620],
    np.float32,
)  # fmt: skip
SPEC_WEIGHTS_KITTI360 = np.array(
    [0.046424, 0.059467, 0.086494, 0.087145, 0.071660, 0.065727, 0.085201, 0.054128, 0.060218, 0.056725,
     0.060656, 0.053997, 0.063583, 0.051268, 0.056407, 0.070122, 0.077430, 0.058026, 0.069045],
    np.float32,
)  # fmt: skip


def _cl(x):
    """torch (N, C, X, Y, Z) -> channel-last (N, X, Y, Z, C)."""
    return np.moveaxis(np.asarray(x), 1, -1)


# ------------------------------------------------------------------------------------------------------------
# NumPy references: literal transcriptions of the official loops (float64)
# ------------------------------------------------------------------------------------------------------------


def _softmax64(logits):
    z = logits.astype(np.float64)
    z = z - z.max(-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(-1, keepdims=True)


def _bce1(x):
    return -max(np.log(x) if x > 0 else -np.inf, -100.0)


def np_ce(logits, target, w, ignore=255):
    p = _softmax64(logits).reshape(-1, logits.shape[-1])
    y = target.reshape(-1)
    num = den = 0.0
    for n in range(y.size):
        if y[n] == ignore:
            continue
        num += w[y[n]] * -np.log(p[n, y[n]])
        den += w[y[n]]
    return num / den


def np_sem_scal(logits, target, ignore=255):
    c = logits.shape[-1]
    p_all = _softmax64(logits).reshape(-1, c)
    y_all = target.reshape(-1)
    keep = y_all != ignore
    loss, count = 0.0, 0
    for i in range(c):
        p = p_all[keep, i]
        t = (y_all[keep] == i).astype(np.float64)
        if t.sum() > 0:
            count += 1
            nom = (p * t).sum()
            lc = 0.0
            if p.sum() > 0:
                lc += _bce1(nom / p.sum())
            lc += _bce1(nom / t.sum())
            if (1 - t).sum() > 0:
                lc += _bce1(((1 - p) * (1 - t)).sum() / (1 - t).sum())
            loss += lc
    return loss / count


def np_geo_scal(logits, target, empty=0, ignore=255):
    p = _softmax64(logits).reshape(-1, logits.shape[-1])
    y = target.reshape(-1)
    keep = y != ignore
    pe = p[keep, empty]
    po = 1 - pe
    t = (y[keep] != empty).astype(np.float64)
    inter = (t * po).sum()
    prec = inter / (po.sum() + 1e-5)
    rec = inter / (t.sum() + 1e-5)
    spec = ((1 - t) * pe).sum() / ((1 - t).sum() + 1e-5)
    return _bce1(prec) + _bce1(rec) + _bce1(spec)


def np_reg(pred, gt_full, target, fidelity, ignore=255):
    b, x, y, z, _ = pred.shape
    sx, sy, sz = (target.shape[1] // x, target.shape[2] // y, target.shape[3] // z)
    num_all = num_masked = 0.0
    n_valid = 0
    for bi in range(b):
        for i in range(x):
            for j in range(y):
                for k in range(z):
                    d = np.abs(pred[bi, i, j, k].astype(np.float64) - gt_full[bi, sx * i, sy * j, sz * k])
                    num_all += d.sum()
                    if target[bi, sx * i, sy * j, sz * k] != ignore:
                        n_valid += 1
                        num_masked += d.sum()
    if fidelity == "official":
        return num_all / (2 * n_valid + 1e-6)
    return num_masked / (6 * n_valid) if n_valid else 0.0


def _random_case(seed, shape=(2, 6, 5, 3), c=5, p_ignore=0.2, scale=2.0):
    rng = np.random.default_rng(seed)
    logits = (scale * rng.standard_normal(shape + (c,))).astype(np.float32)
    target = rng.integers(0, c, size=shape).astype(np.int32)
    target[rng.random(shape) < p_ignore] = 255
    return logits, target


# ------------------------------------------------------------------------------------------------------------
# official fixture parity
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["t1", "t2"])
@pytest.mark.parametrize("name", ["ce", "sem_scal", "geo_scal"])
def test_losses_fixture_values_and_grads(official, case, name):
    fx = official("losses")
    logits = jnp.asarray(_cl(fx["in/logits"]))
    target = jnp.asarray(fx[f"in/target_{case}"])
    w = jnp.asarray(fx["in/class_weights"])
    fn = {
        "ce": lambda lg: L.weighted_cross_entropy(lg, target, w),
        "sem_scal": lambda lg: L.sem_scal_loss(lg, target),
        "geo_scal": lambda lg: L.geo_scal_loss(lg, target),
    }[name]
    with jax.default_matmul_precision("highest"):
        val, grad = jax.jit(jax.value_and_grad(fn))(logits)
    np.testing.assert_allclose(float(val), float(fx[f"out/{name}_{case}"]), rtol=1e-5)
    gref = _cl(fx[f"grad/{name}_{case}"])
    np.testing.assert_allclose(np.asarray(grad), gref, rtol=1e-5, atol=1e-5 * np.abs(gref).max())


@pytest.mark.parametrize("case", ["t1", "t2"])
def test_voxdet_loss_gradient_is_the_weighted_fixture_gradients(official, case):
    """d(total)/d(logits) of voxdet_loss (no regression branch, LiDAR weights) vs 3 ce + 1 sem + 5 geo of torch."""
    fx = official("losses")
    target = jnp.asarray(fx[f"in/target_{case}"])
    w = jnp.asarray(fx["in/class_weights"])
    wt = L.LIDAR_SEMANTICKITTI

    def total(lg):
        return L.voxdet_loss({"logits": lg}, target, None, w, wt)[0]

    val, grad = jax.jit(jax.value_and_grad(total))(jnp.asarray(_cl(fx["in/logits"])))
    ref_v = (
        wt.ce * fx[f"out/ce_{case}"]
        + wt.sem_scal * fx[f"out/sem_scal_{case}"]
        + wt.geo_scal * fx[f"out/geo_scal_{case}"]
    )
    gref = _cl(
        wt.ce * fx[f"grad/ce_{case}"]
        + wt.sem_scal * fx[f"grad/sem_scal_{case}"]
        + wt.geo_scal * fx[f"grad/geo_scal_{case}"]
    )
    np.testing.assert_allclose(float(val), float(ref_v), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grad), gref, rtol=1e-5, atol=1e-5 * np.abs(gref).max())


def test_fixture_class_weights_are_the_spec_weights(official):
    w = official("losses")["in/class_weights"]
    np.testing.assert_allclose(w, SPEC_WEIGHTS_SEMANTICKITTI, atol=6e-7)


@pytest.mark.parametrize("name", ["voxdet_head", "voxdet_head_b2"])
def test_head_fixture_regression_loss_official(official, name):
    """loss_voxel_ctr of the official VoxDetHead (B=1 and B=2: the unmasked quirk for both)."""
    fx = official(name)
    target = fx["in/target"]
    x, y, z = target.shape[1:]
    gt = _cl(fx["in/gt_offset"]).astype(np.float32) / np.array([x, x, y, y, z, z], np.float32)
    bbox = _cl(fx["out/output_bbox"])
    got = L.regression_loss(jnp.asarray(bbox), jnp.asarray(gt), jnp.asarray(target), fidelity="official")
    np.testing.assert_allclose(float(got), float(fx["out/loss_voxel_ctr"]), rtol=1e-5)
    # the fixture's target has 255 voxels on the sampling lattice, so the masked "paper" form differs
    paper = L.regression_loss(jnp.asarray(bbox), jnp.asarray(gt), jnp.asarray(target), fidelity="paper")
    np.testing.assert_allclose(float(paper), np_reg(bbox, gt, target, "paper"), rtol=1e-5)
    assert abs(float(paper) - float(got)) > 1e-3


def test_head_fixture_total_loss(official):
    """voxdet_loss on the official head outputs reproduces every weighted term and the total (LiDAR weights)."""
    fx = official("voxdet_head")
    target = jnp.asarray(fx["in/target"])
    x, y, z = target.shape[1:]
    gt = _cl(fx["in/gt_offset"]).astype(np.float32) / np.array([x, x, y, y, z, z], np.float32)
    outputs = {"logits": jnp.asarray(_cl(fx["out/output_voxels"])), "offsets": jnp.asarray(_cl(fx["out/output_bbox"]))}
    total, terms = jax.jit(L.voxdet_loss, static_argnames=("weights", "fidelity"))(
        outputs, target, jnp.asarray(gt), jnp.asarray(fx["in/class_weights"]), weights=L.LIDAR_SEMANTICKITTI
    )
    assert set(terms) == {"loss_voxel_sem_scal", "loss_voxel_geo_scal", "loss_voxel_ce", "loss_voxel_ctr"}
    for k, v in terms.items():
        np.testing.assert_allclose(float(v), float(fx[f"out/{k}"]), rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(float(total), float(fx["out/loss_total"]), rtol=1e-5)


# ------------------------------------------------------------------------------------------------------------
# NumPy references on random inputs and edge cases
# ------------------------------------------------------------------------------------------------------------


def _edge_cases():
    cases = {}
    lg, tg = _random_case(0)
    cases["random"] = (lg, tg)
    lg, tg = _random_case(1)
    tg[np.isin(tg, [2, 4])] = 0  # absent classes
    cases["absent_classes"] = (lg, tg)
    lg, tg = _random_case(2, p_ignore=0.0)
    tg[:] = 3  # a single class present: sum(1 - t) == 0 for it
    tg[0, 0, 0, 0] = 255
    cases["single_class"] = (lg, tg)
    lg, tg = _random_case(3)
    tg[tg != 255] = 0  # only empty: geo_scal's recall numerator and denominator are 0
    cases["only_empty"] = (lg, tg)
    lg, tg = _random_case(4, scale=40.0)  # saturated softmax: probabilities 0 and 1
    cases["saturated"] = (lg, tg)
    return cases


@pytest.mark.parametrize("case", list(_edge_cases()))
def test_losses_match_numpy_reference(case):
    logits, target = _edge_cases()[case]
    c = logits.shape[-1]
    w = np.linspace(0.5, 2.0, c).astype(np.float32)
    lg, tg = jnp.asarray(logits), jnp.asarray(target)
    np.testing.assert_allclose(
        float(L.weighted_cross_entropy(lg, tg, jnp.asarray(w))), np_ce(logits, target, w), rtol=1e-5
    )
    np.testing.assert_allclose(float(L.sem_scal_loss(lg, tg)), np_sem_scal(logits, target), rtol=1e-5)
    np.testing.assert_allclose(float(L.geo_scal_loss(lg, tg)), np_geo_scal(logits, target), rtol=1e-5)
    np.testing.assert_allclose(float(L.geo_scal_loss(lg, tg, empty_index=1)), np_geo_scal(logits, target, 1), rtol=1e-5)


def _all_ignored_case():
    logits, target = _random_case(6)
    target[:] = 255
    return logits, target


@pytest.mark.parametrize("case", [*_edge_cases(), "all_ignored"])
@pytest.mark.parametrize("empty_index", [0, 1])
@pytest.mark.parametrize("chunk", [None, 37])
def test_classification_losses_match_the_separate_losses(case, empty_index, chunk, monkeypatch):
    # the one-pass triple with its hand-written VJP: values and gradients (logits and class weights) equal to
    # autodiff of the three separate losses; chunk 37: several loop steps and a padded last chunk
    if chunk is not None:
        monkeypatch.setattr(L, "VOXEL_CHUNK", chunk)
    L.classification_losses.clear_cache()  # VOXEL_CHUNK is read at trace time
    logits, target = _all_ignored_case() if case == "all_ignored" else _edge_cases()[case]
    c = logits.shape[-1]
    lg, tg = jnp.asarray(logits), jnp.asarray(target)
    w = jnp.asarray(np.linspace(0.5, 2.0, c).astype(np.float32))
    coef = jnp.asarray([3.0, 1.0, 5.0])  # the LiDAR weights, so the three cotangents differ

    def fused(x, w):
        return jnp.dot(coef, jnp.stack(L.classification_losses(x, tg, w, empty_index=empty_index)))

    def separate(x, w):
        terms = (
            L.weighted_cross_entropy(x, tg, w),
            L.sem_scal_loss(x, tg),
            L.geo_scal_loss(x, tg, empty_index=empty_index),
        )
        return jnp.dot(coef, jnp.stack(terms))

    got = L.classification_losses(lg, tg, w, empty_index=empty_index)
    want = (
        L.weighted_cross_entropy(lg, tg, w),
        L.sem_scal_loss(lg, tg),
        L.geo_scal_loss(lg, tg, empty_index=empty_index),
    )
    for g_, w_, name in zip(got, want, ("ce", "sem_scal", "geo_scal")):
        np.testing.assert_allclose(float(g_), float(w_), rtol=1e-6, atol=1e-7, err_msg=name)
    (gx, gw) = jax.jit(jax.grad(fused, argnums=(0, 1)))(lg, w)
    (rx, rw) = jax.jit(jax.grad(separate, argnums=(0, 1)))(lg, w)
    assert np.all(np.isfinite(np.asarray(gx)))
    np.testing.assert_allclose(
        np.asarray(gx), np.asarray(rx), rtol=1e-5, atol=1e-6 * max(float(jnp.abs(rx).max()), 1e-6)
    )
    # d/dw_c = (sum_c nll - CE * count_c) / sum w: a difference of terms of the size of CE (exactly 0 with one
    # class present), so an absolute tolerance on that scale
    scale = max(float(jnp.abs(rw).max()), float(want[0]))
    np.testing.assert_allclose(np.asarray(gw), np.asarray(rw), rtol=1e-5, atol=2e-6 * scale)


def test_classification_losses_bfloat16_and_errors():
    logits, target = _random_case(7)
    lg16, tg = jnp.asarray(logits).astype(jnp.bfloat16), jnp.asarray(target)
    w = jnp.ones((logits.shape[-1],), jnp.float32)
    got = L.classification_losses(lg16, tg, w)
    assert all(v.dtype == jnp.float32 for v in got)
    np.testing.assert_allclose(float(got[1]), float(L.sem_scal_loss(lg16, tg)), rtol=1e-6)
    g = jax.grad(lambda x: sum(L.classification_losses(x, tg, w)))(lg16)
    assert g.dtype == jnp.bfloat16
    with pytest.raises(ValueError, match="class_weights"):
        L.classification_losses(jnp.asarray(logits), tg, w[:-1])
    with pytest.raises(ValueError, match="empty_index"):
        L.classification_losses(jnp.asarray(logits), tg, w, empty_index=99)
    with pytest.raises(ValueError, match="target"):
        L.classification_losses(jnp.asarray(logits), tg[..., :-1], w)


def test_ce_with_spec_weights_kitti360():
    logits, target = _random_case(5, c=19)
    w = SPEC_WEIGHTS_KITTI360
    got = L.weighted_cross_entropy(jnp.asarray(logits), jnp.asarray(target), jnp.asarray(w))
    np.testing.assert_allclose(float(got), np_ce(logits, target, w), rtol=1e-5)


def test_all_ignored_is_finite_with_finite_grad():
    logits, target = _random_case(6)
    target[:] = 255
    lg, tg = jnp.asarray(logits), jnp.asarray(target)
    w = jnp.ones((logits.shape[-1],), jnp.float32)
    for fn, expected in [
        (lambda x: L.weighted_cross_entropy(x, tg, w), 0.0),  # torch: NaN
        (lambda x: L.sem_scal_loss(x, tg), 0.0),  # torch: ZeroDivisionError
        (lambda x: L.geo_scal_loss(x, tg), 300.0),  # torch: 300 too (three BCE(0) = 100)
    ]:
        val, g = jax.value_and_grad(fn)(lg)
        assert float(val) == pytest.approx(expected)
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_bfloat16_logits_are_upcast():
    logits, target = _random_case(7)
    lg16 = jnp.asarray(logits).astype(jnp.bfloat16)
    ref = np_sem_scal(np.asarray(lg16.astype(jnp.float32)), target)
    got = L.sem_scal_loss(lg16, jnp.asarray(target))
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(float(got), ref, rtol=1e-5)


@pytest.mark.parametrize("fidelity", ["official", "paper"])
@pytest.mark.parametrize(
    "shape,coarse", [((2, 16, 8, 8), (4, 2, 2)), ((1, 30, 26, 10), (7, 6, 2)), ((1, 8, 8, 4), (4, 4, 2))]
)
def test_regression_loss_matches_numpy(fidelity, shape, coarse):
    rng = np.random.default_rng(8)
    target = rng.integers(0, 4, size=shape).astype(np.int32)
    target[rng.random(shape) < 0.3] = 255
    gt = rng.random(shape + (6,)).astype(np.float32)
    pred = rng.random((shape[0],) + coarse + (6,)).astype(np.float32)
    got = L.regression_loss(jnp.asarray(pred), jnp.asarray(gt), jnp.asarray(target), fidelity=fidelity)
    np.testing.assert_allclose(float(got), np_reg(pred, gt, target, fidelity), rtol=1e-5)


def test_regression_loss_no_valid_voxel():
    target = np.full((1, 8, 8, 4), 255, np.int32)
    gt = np.full((1, 8, 8, 4, 6), 0.25, np.float32)
    pred = np.zeros((1, 2, 2, 1, 6), np.float32)
    args = (jnp.asarray(gt), jnp.asarray(target))
    off = jax.value_and_grad(lambda p: L.regression_loss(p, *args, fidelity="official"))(jnp.asarray(pred))
    pap = jax.value_and_grad(lambda p: L.regression_loss(p, *args, fidelity="paper"))(jnp.asarray(pred))
    np.testing.assert_allclose(float(off[0]), 24 * 0.25 / 1e-6, rtol=1e-5)  # as torch: sum / 1e-6
    assert float(pap[0]) == 0.0 and np.all(np.asarray(pap[1]) == 0.0)


# ------------------------------------------------------------------------------------------------------------
# live torch (MonoScene's loops transcribed into torch in experiments/_torch_head.py, the benchmark's reference
# too; torch CE and BCE), values and gradients
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["random", "absent_classes", "single_class", "saturated"])
def test_losses_live_torch_with_grads(case):
    torch = torch_or_skip()
    import _torch_head  # noqa: PLC0415  (experiments/, needs torch)

    logits, target = _edge_cases()[case]
    c = logits.shape[-1]
    w = np.linspace(0.5, 2.0, c).astype(np.float32)
    lt = torch.tensor(np.moveaxis(logits, -1, 1), requires_grad=True)
    tt = torch.tensor(target, dtype=torch.long)
    ce = torch.nn.CrossEntropyLoss(weight=torch.tensor(w), ignore_index=255)
    refs = {
        "ce": (ce, lambda x: L.weighted_cross_entropy(x, jnp.asarray(target), jnp.asarray(w))),
        "sem_scal": (_torch_head.sem_scal_loss, lambda x: L.sem_scal_loss(x, jnp.asarray(target))),
        "geo_scal": (_torch_head.geo_scal_loss, lambda x: L.geo_scal_loss(x, jnp.asarray(target))),
    }
    for name, (tfn, jfn) in refs.items():
        lt.grad = None
        tv = tfn(lt, tt)
        tv.backward()
        tg = np.moveaxis(lt.grad.numpy(), 1, -1)
        jv, jg = jax.value_and_grad(jfn)(jnp.asarray(logits))
        np.testing.assert_allclose(float(jv), float(tv.detach()), rtol=1e-5, err_msg=name)
        np.testing.assert_allclose(np.asarray(jg), tg, rtol=1e-4, atol=1e-5 * max(np.abs(tg).max(), 1e-6), err_msg=name)


def test_bce_target_one_matches_torch_including_endpoints():
    torch = torch_or_skip()
    xs = np.array([0.0, 1e-45, 1e-13, 1e-6, 0.3, 0.999, 1.0 - 2**-24, 1.0], np.float32)
    xt = torch.tensor(xs, requires_grad=True)
    torch.nn.functional.binary_cross_entropy(xt, torch.ones_like(xt), reduction="sum").backward()
    ref_v = [float(torch.nn.functional.binary_cross_entropy(torch.tensor(v), torch.tensor(1.0))) for v in xs]
    v = L.bce_target_one(jnp.asarray(xs))
    g = jax.grad(lambda x: jnp.sum(L.bce_target_one(x)))(jnp.asarray(xs))
    np.testing.assert_allclose(np.asarray(v), ref_v, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g), xt.grad.numpy(), rtol=1e-6)


# ------------------------------------------------------------------------------------------------------------
# weighted total, presets, errors
# ------------------------------------------------------------------------------------------------------------


def test_loss_weight_presets():
    as_tuple = dataclasses.astuple
    assert as_tuple(L.LossWeights.preset("lidar_semantickitti")) == (3.0, 1.0, 5.0, 1.0, 0.5, 0.5, 0.5)
    assert as_tuple(L.CAMERA_SEMANTICKITTI) == (3.0, 1.0, 1.0, 1.0, 0.2, 0.2, 0.2)
    assert as_tuple(L.CAMERA_KITTI360) == (4.0, 4.0, 4.0, 1.0, 0.2, 0.2, 0.2)
    with pytest.raises(ValueError, match="preset"):
        L.LossWeights.preset("nope")


def test_voxdet_loss_terms_aux_and_ablation():
    rng = np.random.default_rng(9)
    logits, target = _random_case(10, shape=(2, 8, 8, 4), c=4)
    aux = (2 * rng.standard_normal(logits.shape)).astype(np.float32)
    offsets = rng.random((2, 2, 2, 1, 6)).astype(np.float32)
    gt = rng.random((2, 8, 8, 4, 6)).astype(np.float32)
    w = np.array([0.5, 1.0, 1.5, 2.0], np.float32)
    tg = jnp.asarray(target)
    wt = L.CAMERA_KITTI360
    out = {"logits": jnp.asarray(logits), "offsets": jnp.asarray(offsets), "aux_logits": jnp.asarray(aux)}
    total, terms = L.voxdet_loss(out, tg, jnp.asarray(gt), jnp.asarray(w), wt, fidelity="paper")
    expected = {
        "loss_voxel_sem_scal": wt.sem_scal * np_sem_scal(logits, target),
        "loss_voxel_geo_scal": wt.geo_scal * np_geo_scal(logits, target),
        "loss_voxel_ce": wt.ce * np_ce(logits, target, w),
        "loss_voxel_ctr": wt.reg * np_reg(offsets, gt, target, "paper"),
        "loss_aux_voxel_ce": wt.aux_ce * np_ce(aux, target, w),
        "loss_aux_voxel_sem_scal": wt.aux_sem_scal * np_sem_scal(aux, target),
        "loss_aux_voxel_geo_scal": wt.aux_geo_scal * np_geo_scal(aux, target),
    }
    assert list(terms) == list(expected)
    for k in expected:
        np.testing.assert_allclose(float(terms[k]), expected[k], rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(float(total), sum(expected.values()), rtol=1e-5)
    # ablation without the regression branch: no ctr term, gt offsets not needed
    total2, terms2 = L.voxdet_loss({"logits": jnp.asarray(logits)}, tg, None, jnp.asarray(w), wt)
    assert list(terms2) == ["loss_voxel_sem_scal", "loss_voxel_geo_scal", "loss_voxel_ce"]
    np.testing.assert_allclose(float(total2), sum(expected[k] for k in terms2), rtol=1e-5)


def test_errors_name_the_argument():
    lg = jnp.zeros((1, 4, 4, 2, 3))
    tg = jnp.zeros((1, 4, 4, 2), jnp.int32)
    w = jnp.ones((3,))
    with pytest.raises(ValueError, match="target"):
        L.weighted_cross_entropy(lg, tg[:, :2], w)
    with pytest.raises(ValueError, match="target"):
        L.sem_scal_loss(lg, tg.astype(jnp.float32))
    with pytest.raises(ValueError, match="class_weights"):
        L.weighted_cross_entropy(lg, tg, jnp.ones((4,)))
    with pytest.raises(ValueError, match="logits"):
        L.geo_scal_loss(lg[0], tg[0])
    gt = jnp.zeros((1, 4, 4, 2, 6))
    with pytest.raises(ValueError, match="pred_offsets"):
        L.regression_loss(jnp.zeros((1, 3, 2, 1, 6)), gt, tg)
    with pytest.raises(ValueError, match="gt_offsets_full"):
        L.regression_loss(jnp.zeros((1, 2, 2, 1, 6)), gt.astype(jnp.int32), tg)
    with pytest.raises(ValueError, match="fidelity"):
        L.regression_loss(jnp.zeros((1, 2, 2, 1, 6)), gt, tg, fidelity="masked")
    with pytest.raises(ValueError, match="gt_offsets_full"):
        L.voxdet_loss({"logits": lg, "offsets": jnp.zeros((1, 2, 2, 1, 6))}, tg, None, w)
    with pytest.raises(ValueError, match="logits"):
        L.voxdet_loss({"offsets": jnp.zeros((1, 2, 2, 1, 6))}, tg, gt, w)


# ------------------------------------------------------------------------------------------------------------
# depth pretraining (CGFormerSegDepth, spec §7): KLD depth loss and the seg head's loss
# ------------------------------------------------------------------------------------------------------------

SMALL_DBOUND = (2.0, 6.0, 0.5)  # 8 bins, edges 1.75 ... 5.75


def np_depth_kld(probs, gt, ds, dbound, fidelity, std=0.5):
    """GeometryDepth_Net.get_klv_depth_loss with generate_guassian_depth_target(constant_std) as loops, float64."""
    from math import erf, log, sqrt

    start, stop, step = dbound
    b, h, w, d = probs.shape
    edges = np.arange(start - step / 2, stop, step)
    total, n = 0.0, 0
    for bi in range(b):
        for i in range(h):
            for j in range(w):
                patch = gt[bi, i * ds : (i + 1) * ds, j * ds : (j + 1) * ds].ravel()
                m = float(patch[patch != 0].min()) if np.any(patch != 0) else 0.0
                if not start <= m <= stop - step:
                    continue
                n += 1
                loc, sc = (m / step, std / step) if fidelity == "official" else (m, std)
                cdf = [0.5 * (1 + erf((e - loc) / sc / sqrt(2))) for e in edges]
                for k in range(d):
                    t = cdf[k + 1] - cdf[k]
                    if t > 0:
                        total += t * (log(t) - log(float(probs[bi, i, j, k]) + 1e-4))
    return total / max(n, 1)


def _kld_case():
    """Hand-made 2-pixel patches: a plain hit, an empty patch, a min below start (1.5), the last fg depth
    (stop - step = 5.5), one beyond it (5.6), a patch whose min is not its first value."""
    gt = np.zeros((2, 4, 6), np.float32)
    gt[0, 0, 0] = 2.3  # patch (0, 0): 2.3
    gt[0, 0, 3], gt[0, 1, 2] = 1.5, 4.0  # patch (0, 1): min 1.5 -> background
    gt[0, 2, 4], gt[0, 3, 5] = 5.5, 5.9  # patch (1, 2): min 5.5 -> foreground (inclusive)
    gt[1, 0, 0] = 5.6  # patch (0, 0): 5.6 -> background
    gt[1, 2, 2], gt[1, 2, 3], gt[1, 3, 2] = 4.4, 3.1, 3.7  # patch (1, 1): min 3.1
    logits = np.random.default_rng(3).normal(size=(2, 2, 3, 8)).astype(np.float32)
    probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    return probs.astype(np.float32), gt


@pytest.mark.parametrize("fidelity", ["official", "paper"])
def test_depth_kld_loss_matches_numpy(fidelity):
    probs, gt = _kld_case()
    got = L.depth_kld_loss(jnp.asarray(probs), jnp.asarray(gt), downsample=2, dbound=SMALL_DBOUND, fidelity=fidelity)
    np.testing.assert_allclose(float(got), np_depth_kld(probs, gt, 2, SMALL_DBOUND, fidelity), rtol=1e-5)
    # the released bins and stride on random LiDAR depth (a third of the patches out of [2, 57.5] or empty)
    rng = np.random.default_rng(4)
    gt = np.where(rng.uniform(size=(2, 16, 24)) < 0.05, rng.uniform(0.5, 70, (2, 16, 24)), 0).astype(np.float32)
    z = rng.normal(size=(2, 2, 3, 112)).astype(np.float32)
    probs = (np.exp(z) / np.exp(z).sum(-1, keepdims=True)).astype(np.float32)
    got = L.depth_kld_loss(jnp.asarray(probs), jnp.asarray(gt), fidelity=fidelity)
    np.testing.assert_allclose(float(got), np_depth_kld(probs, gt, 8, (2.0, 58.0, 0.5), fidelity), rtol=1e-5)


def test_official_gaussian_target_peaks_at_twice_the_depth():
    """The released unit slip (mean in bins, edges in metres): with 0.5 m bins the target peaks at 2 x depth."""
    gt = np.zeros((1, 8, 8), np.float32)
    gt[0, 3, 3] = 10.0
    t_off, m = L.gaussian_depth_target(jnp.asarray(gt))
    t_pap, _ = L.gaussian_depth_target(jnp.asarray(gt), fidelity="paper")
    centres = 2.0 + 0.5 * np.arange(112)
    assert float(m[0, 0, 0]) == 10.0
    assert centres[int(np.argmax(t_off[0, 0, 0]))] == 20.0 and centres[int(np.argmax(t_pap[0, 0, 0]))] == 10.0


def np_masked_seg(logits, target, depth, ignore=255):
    """plugin_segmentation_head.loss as loops, float64 (a sample without a counted pixel adds 0 here)."""
    p = _softmax64(logits)
    total = 0.0
    for b in range(logits.shape[0]):
        num, den = 0.0, 0
        for i, j in zip(*np.nonzero((depth[b] > 0) & (target[b] != ignore)), strict=True):
            num += -np.log(p[b, i, j, target[b, i, j]])
            den += 1
        total += num / den if den else 0.0
    return total / logits.shape[0]


def _seg_case(seed=5, b=3, h=4, w=5, c=4):
    rng = np.random.default_rng(seed)
    logits = (2 * rng.normal(size=(b, h, w, c))).astype(np.float32)
    depth = np.where(rng.uniform(size=(b, h, w)) < 0.5, rng.uniform(1, 50, (b, h, w)), 0).astype(np.float32)
    target = rng.integers(0, c, (b, h, w)).astype(np.uint8)
    target[rng.uniform(size=(b, h, w)) < 0.2] = 255  # some LiDAR pixels without a label
    return logits, target, depth


def test_masked_segmentation_loss_matches_numpy():
    logits, target, depth = _seg_case()
    got = L.masked_segmentation_loss(jnp.asarray(logits), jnp.asarray(target), jnp.asarray(depth))
    np.testing.assert_allclose(float(got), np_masked_seg(logits, target, depth), rtol=1e-5)
    depth[1] = 0.0  # a sample without LiDAR pixels: torch NaN (0/0), here 0, still counted in the mean over B
    got = L.masked_segmentation_loss(jnp.asarray(logits), jnp.asarray(target), jnp.asarray(depth))
    np.testing.assert_allclose(float(got), np_masked_seg(logits, target, depth), rtol=1e-5)
    g = jax.grad(lambda z: L.masked_segmentation_loss(z, jnp.asarray(target), jnp.asarray(depth)))(jnp.asarray(logits))
    assert np.all(np.isfinite(g)) and not np.any(g[1])


def test_depth_pretraining_losses_match_torch():
    """The official code, transcribed with torch ops, against the JAX losses: values and gradients."""
    torch = torch_or_skip()
    from torch.distributions import Normal

    probs, gt = _kld_case()
    start, stop, step = SMALL_DBOUND
    # generate_guassian_depth_target(depth (B, N, H, W), stride 2, dbound, constant_std=0.5) + get_klv_depth_loss
    depth = torch.from_numpy(gt)[:, None].flatten(0, 1)
    bt, th, tw = depth.shape
    unfold = torch.nn.functional.unfold(depth.unsqueeze(1), 2, dilation=1, padding=0, stride=2)
    unfold = unfold.view(bt, -1, th // 2, tw // 2).permute(0, 2, 3, 1).contiguous()
    valid = unfold != 0
    std = torch.ones((bt, th // 2, tw // 2)).float() * 0.5
    unfold[~valid] = 1e10
    min_depth = torch.min(unfold, dim=-1)[0]
    min_depth[min_depth == 1e10] = 0
    x = torch.arange(start - step / 2, stop, step)
    dist = Normal(min_depth / step, std / step)
    cdfs = torch.stack([dist.cdf(i) for i in x], dim=-1)
    target = cdfs[..., 1:] - cdfs[..., :-1]
    values = min_depth.view(-1)
    fg = (values >= start) & (values <= stop - step)
    preds = torch.from_numpy(np.moveaxis(probs, -1, 1).copy()).requires_grad_(True)  # official (B, D, h, w)
    flat = preds.permute(0, 2, 3, 1).contiguous().view(-1, 8)[fg]
    want = torch.nn.functional.kl_div(torch.log(flat + 1e-4), target.view(-1, 8)[fg], reduction="batchmean")
    want.backward()
    got, grad = jax.value_and_grad(lambda p: L.depth_kld_loss(p, jnp.asarray(gt), downsample=2, dbound=SMALL_DBOUND))(
        jnp.asarray(probs)
    )
    np.testing.assert_allclose(float(got), float(want.detach()), rtol=1e-5)
    # the target's CDF differences agree to ~1e-7 (torch's vs XLA's float32 erf): absolute tolerance
    np.testing.assert_allclose(np.asarray(grad), np.moveaxis(preds.grad.numpy(), 1, -1), rtol=1e-4, atol=1e-5)

    # plugin_segmentation_head.loss(pred (B, C, H, W), target (B, 1, H, W), depth (B, 1, H, W))
    logits, tgt, dep = _seg_case()
    pred = torch.from_numpy(np.moveaxis(logits, -1, 1).copy()).requires_grad_(True)
    criterion = torch.nn.CrossEntropyLoss(weight=None, ignore_index=255, reduction="mean")
    loss_value = 0
    for i in range(pred.shape[0]):
        mask = torch.from_numpy(dep[i] > 0)
        points = pred[i].permute(1, 2, 0)[mask].permute(1, 0)
        loss_value += criterion(points.unsqueeze(0), torch.from_numpy(tgt[i])[mask].unsqueeze(0).long())
    want = loss_value / pred.shape[0]
    want.backward()
    got, grad = jax.value_and_grad(lambda z: L.masked_segmentation_loss(z, jnp.asarray(tgt), jnp.asarray(dep)))(
        jnp.asarray(logits)
    )
    np.testing.assert_allclose(float(got), float(want.detach()), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grad), np.moveaxis(pred.grad.numpy(), 1, -1), rtol=1e-4, atol=1e-7)


def test_depth_pretrain_loss_terms_and_errors():
    probs, gt = _kld_case()
    logits = np.random.default_rng(6).normal(size=(2, 4, 6, 5)).astype(np.float32)
    sem = np.random.default_rng(7).integers(0, 5, (2, 4, 6)).astype(np.uint8)
    outputs = {"depth": jnp.asarray(probs), "seg_logits": jnp.asarray(logits)}
    total, terms = L.depth_pretrain_loss(
        outputs, jnp.asarray(gt), jnp.asarray(sem), downsample=2, dbound=SMALL_DBOUND, depth_weight=2.0, seg_weight=0.5
    )
    assert list(terms) == list(L.DEPTH_PRETRAIN_TERMS)
    np.testing.assert_allclose(float(terms["loss_depth"]), 2 * np_depth_kld(probs, gt, 2, SMALL_DBOUND, "official"),
                               rtol=1e-5)  # fmt: skip
    np.testing.assert_allclose(float(terms["loss_voxel_ce"]), 0.5 * np_masked_seg(logits, sem, gt), rtol=1e-5)
    np.testing.assert_allclose(float(total), float(terms["loss_depth"] + terms["loss_voxel_ce"]), rtol=1e-6)
    with pytest.raises(ValueError, match="gt_depths"):
        L.depth_kld_loss(jnp.asarray(probs), jnp.asarray(gt[:, :2]), downsample=2, dbound=SMALL_DBOUND)
    with pytest.raises(ValueError, match="depth bins"):
        L.depth_kld_loss(jnp.asarray(probs), jnp.asarray(gt), downsample=2)
    with pytest.raises(ValueError, match="target"):
        L.masked_segmentation_loss(jnp.asarray(logits), jnp.asarray(sem, jnp.float32), jnp.asarray(gt))
    with pytest.raises(ValueError, match="seg_logits"):
        L.depth_pretrain_loss({"depth": outputs["depth"]}, jnp.asarray(gt), jnp.asarray(sem))
