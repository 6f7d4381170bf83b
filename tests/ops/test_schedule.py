"""The scheduling helpers of :mod:`voxdet_jax.ops.schedule`: exact, dtype-preserving, differentiable."""

import jax
import jax.numpy as jnp
import numpy as np

from voxdet_jax.ops.schedule import after, materialized


def test_after_is_exact_and_keeps_dtypes():
    tree = {"a": jnp.arange(5.0), "i": jnp.arange(3), "b": jnp.full((2,), -1.5, jnp.bfloat16)}
    for cot in (jnp.ones(3), jnp.array([jnp.nan, 1.0]), jnp.array([jnp.inf])):
        out = after(tree, cot)
        assert all(out[k].dtype == tree[k].dtype for k in tree)
        for k in tree:
            np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(tree[k]))
    assert after(tree, jnp.arange(3)) is tree  # integer cotangent: nothing to depend on


def test_materialized_is_exact_and_differentiable():
    tree = {
        "a": jnp.array([1.0, jnp.nan, jnp.inf, -jnp.inf]),
        "i": jnp.arange(3),
        "b": jnp.full((2,), -1.5, jnp.bfloat16),
    }
    for t in (tree, {**tree, "a": jnp.arange(4.0)}):  # a non-finite first element takes the other branch
        out = jax.jit(materialized)(t)
        for k in t:
            assert out[k].dtype == t[k].dtype
            np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(t[k]))
    g = jax.grad(lambda v: jnp.sum(materialized(v * v)))(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(g), [0.0, 2.0, 4.0])
    assert materialized({"i": jnp.arange(3)})["i"] is not None  # no floating leaf: returned as is
