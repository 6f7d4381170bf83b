"""Tests of voxdet_jax.train.optim: OneCycleLR spot values and live torch, AdamW steps vs torch."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import torch_or_skip

from voxdet_jax.train.optim import PAPER_B2, make_optimizer, one_cycle_lr


def test_spec_spot_values():
    """spec official_voxdet.md §7 for max_lr 3e-4, total_steps 25010 (step 99 also appears in the shipped TB log)."""
    s = one_cycle_lr(3e-4, 25010)
    np.testing.assert_allclose(float(s(0)), 3e-4 / 25, rtol=1e-6)
    np.testing.assert_allclose(float(s(99)), 1.6438e-5, rtol=5e-5)
    np.testing.assert_allclose(float(s(5000)), 2.8193e-4, rtol=5e-5)
    np.testing.assert_allclose(float(s(12500)), 1.6247e-4, rtol=5e-5)
    np.testing.assert_allclose(float(s(24999)), 1.33e-9, rtol=5e-3)
    np.testing.assert_allclose(float(s(25009)), 3e-4 / 25 / 1e4, rtol=1e-6)
    # the peak sits between steps 1249 and 1250 (e1 = 1249.5, a float)
    assert float(s(1249)) < 3e-4 and float(s(1250)) < 3e-4
    np.testing.assert_allclose([float(s(1249)), float(s(1250))], 3e-4, rtol=1e-6)


def _torch_lrs(torch, max_lr, total, **kw):
    """torch's LR at every optimizer step (the scheduler alone: its values do not depend on the optimizer's)."""
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=max_lr)
    sch = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=max_lr, total_steps=total, cycle_momentum=False, **kw)
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "lr_scheduler.step() before optimizer.step()"
        for _ in range(total):
            out.append(opt.param_groups[0]["lr"])
            sch.step()
    return np.array(out)


@pytest.mark.parametrize(
    "max_lr,total,kw",
    [
        (3e-4, 25010, {"pct_start": 0.05}),  # SemanticKITTI (LiDAR and camera)
        (2e-4, 27010, {"pct_start": 0.05}),  # KITTI-360
        (1e-3, 103, {"pct_start": 0.3, "div_factor": 10.0, "final_div_factor": 100.0}),
    ],
)
def test_one_cycle_matches_torch_at_every_step(max_lr, total, kw):
    torch = torch_or_skip()
    ref = _torch_lrs(torch, max_lr, total, **kw)
    s = one_cycle_lr(max_lr, total, **kw)
    ours = np.asarray(jax.jit(jax.vmap(s))(jnp.arange(total)))
    np.testing.assert_allclose(ours, ref, rtol=2e-6)  # float32 vs torch's float64, tail (~1e-9) included


def test_schedule_errors_and_clamp():
    with pytest.raises(ValueError, match="total_steps"):
        one_cycle_lr(1e-3, 1)
    with pytest.raises(ValueError, match="pct_start"):
        one_cycle_lr(1e-3, 20, pct_start=0.05)  # e1 = 0: torch divides by zero
    with pytest.raises(ValueError, match="pct_start"):
        one_cycle_lr(1e-3, 20, pct_start=1.5)
    s = one_cycle_lr(1e-3, 100)
    assert float(s(10_000)) == float(s(100))  # torch raises beyond total_steps; held at T


def _tree(rng):
    return {
        "conv": {"kernel": rng.standard_normal((3, 3, 3, 4, 5)).astype(np.float32)},
        "norm": {"scale": (1 + 0.1 * rng.standard_normal(5)).astype(np.float32), "bias": np.zeros(5, np.float32)},
        "head": rng.standard_normal((7,)).astype(np.float32),
    }


@pytest.mark.parametrize(
    "opts",
    [
        {},  # released: betas (0.9, 0.999), eps 1e-8, wd 0.01
        {"b2": PAPER_B2, "weight_decay": 0.05},
        {"clip_norm": 0.5},
    ],
)
def test_adamw_steps_match_torch(opts):
    torch = torch_or_skip()
    rng = np.random.default_rng(0)
    params = _tree(rng)
    steps, max_lr, total = 12, 1e-2, 40  # pct_start 0.05 -> e1 = 1: warm-up over the first steps, then anneal
    grads = [jax.tree.map(lambda p: rng.standard_normal(p.shape).astype(np.float32), params) for _ in range(steps)]

    tx = make_optimizer(max_lr=max_lr, total_steps=total, **opts)
    p_j = jax.tree.map(jnp.asarray, params)
    state = tx.init(p_j)
    update = jax.jit(tx.update)
    for g in grads:
        upd, state = update(jax.tree.map(jnp.asarray, g), state, p_j)
        p_j = optax.apply_updates(p_j, upd)

    leaves, treedef = jax.tree.flatten(params)
    tp = [torch.nn.Parameter(torch.tensor(x)) for x in leaves]
    opt = torch.optim.AdamW(
        tp, lr=max_lr, betas=(0.9, opts.get("b2", 0.999)), eps=1e-8, weight_decay=opts.get("weight_decay", 0.01)
    )
    sch = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=max_lr, total_steps=total, pct_start=0.05, cycle_momentum=False
    )
    for g in grads:
        for p, gl in zip(tp, jax.tree.leaves(g)):
            p.grad = torch.tensor(gl)
        if "clip_norm" in opts:
            torch.nn.utils.clip_grad_norm_(tp, opts["clip_norm"])
        opt.step()
        sch.step()
    ref = jax.tree.unflatten(treedef, [p.detach().numpy() for p in tp])
    moved = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(ref), leaves))
    assert moved > 1e-2  # the comparison is not trivial
    # clip: torch scales by max_norm/(norm + 1e-6), optax by max_norm/norm -> ~1e-6 relative per step
    atol = 2e-6 if "clip_norm" not in opts else 1e-5
    for a, b in zip(jax.tree.leaves(p_j), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=atol)


def test_optimizer_uses_schedule_at_zero_based_count():
    """First update of AdamW with zero state = -lr(0) * sign-ish(g) - lr(0) wd p: check lr(0) = max_lr/25."""
    tx = make_optimizer(max_lr=1e-2, total_steps=40, weight_decay=0.0)
    p = {"w": jnp.ones((3,))}
    g = {"w": jnp.array([1.0, -2.0, 4.0])}
    upd, _ = tx.update(g, tx.init(p), p)
    # m_hat = g, v_hat = g^2 -> update = -lr * g/(|g| + eps); optax forms 1 - b2**t in float32 (torch in float64),
    # which at t = 1 is 1.3e-5 off, i.e. 6.4e-6 on the update
    np.testing.assert_allclose(np.asarray(upd["w"]), -1e-2 / 25 * np.sign([1.0, -2.0, 4.0]), rtol=1e-5)
    with pytest.raises(ValueError, match="clip_norm"):
        make_optimizer(clip_norm=0.0)
