"""Scheduling helpers for XLA:CPU: make work wait for the backward pass instead of running early.

XLA:CPU strips ``lax.optimization_barrier`` before it schedules, and its scheduler runs an instruction as soon as
its operands exist. Work inside a VJP that needs only forward values (a rematerialised forward pass, a padded copy
of a conv input, a re-gather of sampled rows) is therefore hoisted into the forward pass and its outputs kept alive
until the backward pass uses them -- the opposite of what the VJP was written for. :func:`after` adds a real data
dependency on the cotangent, which the scheduler has to respect. :func:`materialized` is the converse problem: it
stops XLA from fusing (and so recomputing) an elementwise producer into each of many consumers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["after", "materialized"]


def after(tree, cotangent):
    """``tree`` unchanged, but data-dependent on ``cotangent``: XLA cannot compute anything from it earlier.

    Adds ``0 * c`` (``c`` = a sum of 16 cotangent elements, ``0`` where not finite) to every floating leaf:
    exact (``v + 0 = v``), fused into the leaf's first consumer, and -- unlike ``lax.optimization_barrier``,
    which XLA:CPU strips before scheduling -- a real dependency the scheduler must respect. Used in backward
    passes so that work which needs only forward values (a recomputation, a padded copy of an input) runs when
    the backward pass reaches it instead of being hoisted into the forward pass and kept alive.
    """
    leaves = [v for v in jax.tree.leaves(cotangent) if jnp.issubdtype(jnp.result_type(v), jnp.floating)]
    if not leaves:
        return tree
    # A reduction (not a one-element slice): XLA would inline a slice into every consumer of ``zero`` and keep
    # the whole cotangent, or the unfused pieces it is summed from, alive until the last of them runs.
    c = jnp.sum(jnp.ravel(leaves[0])[:16])
    zero = jnp.where(jnp.isfinite(c), c, jnp.zeros_like(c)) * 0

    def dep(v):
        if hasattr(v, "dtype") and jnp.issubdtype(v.dtype, jnp.floating):
            return v + zero.astype(v.dtype)
        return v

    return jax.tree.map(dep, tree)


def materialized(tree):
    """``tree`` unchanged, but computed once into its own buffers before any of its consumers runs.

    XLA:CPU fuses an elementwise producer into every consumer that reads it. When a value is read by many
    consumers -- the shifted copies of a weight gradient, each reading a GroupNorm backward's output -- the
    producer's arithmetic runs once per consumer (``docs/performance.md``). The operands of a conditional are buffers, so routing ``tree`` through a ``lax.cond`` on a
    data-dependent predicate makes XLA compute it once. Both branches return the values unchanged (``v * 1``
    keeps NaN and inf, so the result is exact whichever branch runs); the cost is at most one copy.
    """
    leaves = [v for v in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(v), jnp.floating)]
    if not leaves:
        return tree
    # the predicate reads the values themselves: XLA cannot fold it, and no other dependency is added
    pred = jnp.isfinite(jnp.sum(jnp.ravel(leaves[0])[:16]))

    def unchanged(t):
        return t

    def times_one(t):
        return jax.tree.map(lambda v: v * jnp.ones((), v.dtype) if hasattr(v, "dtype") else v, t)

    return jax.lax.cond(pred, unchanged, times_one, tree)
