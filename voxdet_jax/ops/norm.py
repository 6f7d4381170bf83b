"""GroupNorm as a pure function, channel-last, with a hand-written VJP (torch ``F.group_norm``).

The parameters live in :class:`voxdet_jax.nn.layers.GroupNorm`; this is its computation.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

__all__ = ["group_norm"]


def _gn_stats(x3: jax.Array, num_groups: int, eps: float) -> tuple[jax.Array, jax.Array]:
    """Per-channel broadcasts ``(B, C)`` of the group mean and ``1/sqrt(var + eps)`` of ``x3 (B, N, C)`` float32.

    Two-pass: per-channel sums -> group mean; per-channel sums of squared deviations from it -> group variance.
    """
    b, n, c = x3.shape
    cg = c // num_groups
    count = n * cg
    mean_g = jnp.einsum("bnc->bc", x3).reshape(b, num_groups, cg).sum(-1) / count
    mean_c = jnp.repeat(mean_g, cg, axis=1)
    d = x3 - mean_c[:, None, :]
    var_g = jnp.einsum("bnc,bnc->bc", d, d).reshape(b, num_groups, cg).sum(-1) / count
    return mean_c, jnp.repeat(jax.lax.rsqrt(var_g + eps), cg, axis=1)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _group_norm_f32(x3: jax.Array, weight: jax.Array, bias: jax.Array, num_groups: int, eps: float) -> jax.Array:
    return _group_norm_f32_fwd(x3, weight, bias, num_groups, eps)[0]


def _group_norm_f32_fwd(x3, weight, bias, num_groups, eps):
    mean_c, rstd_c = _gn_stats(x3, num_groups, eps)
    return (x3 - mean_c[:, None]) * (rstd_c * weight)[:, None] + bias, (x3, weight, mean_c, rstd_c)


def _group_norm_f32_bwd(num_groups, eps, res, g):
    x3, weight, mean_c, rstd_c = res
    b, n, c = x3.shape
    cg = c // num_groups
    count = n * cg
    xhat = (x3 - mean_c[:, None]) * rstd_c[:, None]
    sum_g = jnp.einsum("bnc->bc", g)  # per channel: sum g, sum g * xhat
    sum_gx = jnp.einsum("bnc,bnc->bc", g, xhat)
    # group means of dxhat = g * w and of dxhat * xhat, broadcast back to channels
    m1 = jnp.repeat((sum_g * weight).reshape(b, num_groups, cg).sum(-1), cg, axis=1) / count
    m2 = jnp.repeat((sum_gx * weight).reshape(b, num_groups, cg).sum(-1), cg, axis=1) / count
    dx = rstd_c[:, None] * (g * weight - m1[:, None] - xhat * m2[:, None])
    return dx, sum_gx.sum(0), sum_g.sum(0)


_group_norm_f32.defvjp(_group_norm_f32_fwd, _group_norm_f32_bwd)


def group_norm(x: jax.Array, weight: jax.Array, bias: jax.Array, num_groups: int, eps: float = 1e-5) -> jax.Array:
    """Functional GroupNorm, channel-last: ``x (B, ..., C)``, ``weight``/``bias`` ``(C,)`` -> ``x.shape``, ``x.dtype``.

    torch ``F.group_norm`` (biased variance, two-pass), computed in float32. Hand-written VJP: every statistic,
    forward and backward, is a per-channel sum over the ``(B, N, C)`` view (contiguous, vectorised over C) reduced
    to groups afterwards, and the backward pass needs only two of them (``sum g`` and ``sum g * xhat``, which are
    also the bias and weight gradients). Autodiff of the grouped ``(B, N, G, C/G)`` formulation reduces over
    strided axes and is slower (``docs/performance.md``).
    """
    b, c = x.shape[0], x.shape[-1]
    x3 = x.astype(jnp.float32).reshape(b, -1, c)
    y = _group_norm_f32(x3, weight.astype(jnp.float32), bias.astype(jnp.float32), int(num_groups), float(eps))
    return y.reshape(x.shape).astype(x.dtype)
