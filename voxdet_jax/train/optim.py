"""Optimiser and learning-rate schedule of the released training (spec ``official_voxdet.md`` §7, §11.10).

* :func:`one_cycle_lr` -- ``torch.optim.lr_scheduler.OneCycleLR(anneal_strategy='cos', cycle_momentum=False,
  three_phase=False)`` as an optax schedule, evaluated at the 0-based update count.
* :func:`make_optimizer` -- ``torch.optim.AdamW(lr=schedule, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)``
  (no parameter groups: decay also on norms and biases) as ``optax.adamw``, with optional global-norm clipping
  (never active in the released runs).

``optax.adamw`` is algebraically identical to torch AdamW: torch does
``p <- p (1 - lr wd) - lr m_hat/(sqrt(v_hat) + eps)``, optax ``p <- p - lr (m_hat/(sqrt(v_hat) + eps) + wd p)``,
with the same bias correction -- except that optax forms ``1 - b2**t`` in float32 where torch uses float64, so the
update of step 1 differs by ~6e-6 relative for b2 = 0.999 (about 1e-7 / (1 - b2**t) after that).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import optax

__all__ = ["RELEASED_B2", "PAPER_B2", "one_cycle_lr", "make_optimizer"]

RELEASED_B2 = 0.999  # torch's default betas, used by the released code
PAPER_B2 = 0.99  # the value the paper states


def one_cycle_lr(
    max_lr: float,
    total_steps: int,
    pct_start: float = 0.05,
    div_factor: float = 25.0,
    final_div_factor: float = 1e4,
) -> optax.Schedule:
    """Torch ``OneCycleLR`` (cos annealing, two phases, ``cycle_momentum=False``) as an optax schedule.

    With ``lr0 = max_lr / div_factor``, ``lr_min = lr0 / final_div_factor``, ``T = total_steps`` and the float
    ``e1 = pct_start * T - 1`` (1249.5 for T = 25010), the LR of update ``t`` (0-based) is
    ``cosanneal(lr0 -> max_lr, t / e1)`` if ``t <= e1`` else ``cosanneal(max_lr -> lr_min, (t - e1)/(T - 1 - e1))``
    with ``cosanneal(a -> b, p) = b + (a - b)(1 + cos(pi p))/2``.

    Hand-written for accuracy in float32 (optax's ``cosine_onecycle_schedule`` has different phase boundaries):
    ``b + (a - b)(1 + cos(pi p))/2`` equals ``a + (b - a) sin^2(pi p/2)`` and ``b + (a - b) sin^2(pi (1 - p)/2)``;
    each phase uses the form that adds a small term to its small end, with ``1 - p`` formed from the integer
    distance to the phase end, so every value, the ~1e-9 tail included, is within a few float32 ulp of torch's
    float64 value (the naive float32 ``cos`` form rounds the last ~200 steps to ``lr_min``).

    Args:
      max_lr: peak learning rate (3e-4 released; 2e-4 for KITTI-360).
      total_steps: ``T`` (training_steps + 10 = 25010 released).
      pct_start, div_factor, final_div_factor: as torch.

    Returns:
      ``schedule(count) -> float32 lr``. Counts beyond ``T`` (where torch raises) are held at ``T``.
    """
    if total_steps < 2:
        raise ValueError(f"total_steps: expected >= 2, got {total_steps}")
    if not 0.0 <= pct_start <= 1.0:
        raise ValueError(f"pct_start: expected a float in [0, 1], got {pct_start}")
    if max_lr <= 0 or div_factor <= 0 or final_div_factor <= 0:
        raise ValueError(
            f"max_lr, div_factor, final_div_factor: expected > 0, got {max_lr}, {div_factor}, {final_div_factor}"
        )
    e1 = float(pct_start * total_steps) - 1.0
    e2 = float(total_steps - 1)
    if e1 == 0.0 or e2 - e1 == 0.0:
        raise ValueError(
            f"pct_start: {pct_start} with total_steps {total_steps} gives a zero-length phase (torch divides by zero)"
        )
    lr0 = max_lr / div_factor
    lr_min = lr0 / final_div_factor

    def schedule(count):
        t = jnp.minimum(jnp.asarray(count), total_steps).astype(jnp.float32)
        # warm-up: lr0 + (max_lr - lr0) sin^2(pi p / 2), p = t / e1 (accurate near lr0)
        warm = lr0 + (max_lr - lr0) * jnp.square(jnp.sin(0.5 * math.pi * (t / e1)))
        # anneal: lr_min + (max_lr - lr_min) sin^2(pi q / 2), q = 1 - p = (T - 1 - t)/(T - 1 - e1) (accurate near lr_min)
        anneal = lr_min + (max_lr - lr_min) * jnp.square(jnp.sin(0.5 * math.pi * ((e2 - t) / (e2 - e1))))
        return jnp.where(t <= e1, warm, anneal).astype(jnp.float32)

    return schedule


def make_optimizer(
    *,
    max_lr: float = 3e-4,
    total_steps: int = 25010,
    b1: float = 0.9,
    b2: float = RELEASED_B2,
    eps: float = 1e-8,
    weight_decay: float = 0.01,
    clip_norm: float | None = None,
    pct_start: float = 0.05,
    div_factor: float = 25.0,
    final_div_factor: float = 1e4,
) -> optax.GradientTransformation:
    """AdamW with the OneCycle schedule, as the released ``basemodel.configure_optimizers``.

    Torch counterpart: ``torch.optim.AdamW(params, lr=max_lr, weight_decay=0.01)`` (betas (0.9, 0.999), eps 1e-8)
    stepped with ``OneCycleLR(max_lr, total_steps, pct_start=0.05, cycle_momentum=False)`` every optimizer step.

    Args:
      max_lr, total_steps, pct_start, div_factor, final_div_factor: the schedule (:func:`one_cycle_lr`).
      b1, b2, eps: Adam moments (``b2=PAPER_B2`` for the paper's 0.99).
      weight_decay: decoupled decay, applied to every parameter (no mask), scaled by the LR as torch.
      clip_norm: if set, ``optax.clip_by_global_norm(clip_norm)`` first (torch ``clip_grad_norm_`` scales by
        ``max_norm / (norm + 1e-6)``, optax by ``max_norm / norm``; the released runs never clip).

    Returns:
      ``optax.GradientTransformation``; the update uses ``schedule(count)`` with the 0-based count of updates.
    """
    if clip_norm is not None and clip_norm <= 0:
        raise ValueError(f"clip_norm: expected None or > 0, got {clip_norm}")
    schedule = one_cycle_lr(max_lr, total_steps, pct_start, div_factor, final_div_factor)
    adamw = optax.adamw(schedule, b1=b1, b2=b2, eps=eps, eps_root=0.0, weight_decay=weight_decay, mask=None)
    if clip_norm is None:
        return adamw
    return optax.chain(optax.clip_by_global_norm(clip_norm), adamw)
