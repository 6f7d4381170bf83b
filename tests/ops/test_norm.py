"""GroupNorm's hand-written VJP (:func:`voxdet_jax.ops.norm.group_norm`) against torch autograd."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import to_channels_first, to_channels_last, torch_or_skip

from voxdet_jax.ops.norm import group_norm


@pytest.mark.parametrize("shape,groups", [((2, 5, 4, 3, 8), 4), ((3, 7, 16), 16), ((1, 6, 5, 4, 32), 1)])
def test_group_norm_gradients_match_torch(shape, groups):
    """The hand-written VJP (per-channel sums) against torch autograd: input, weight and bias gradients."""
    torch = torch_or_skip()
    c = shape[-1]
    tg = torch.nn.GroupNorm(groups, c)
    with torch.no_grad():
        tg.weight.normal_()
        tg.bias.normal_()
    weight, bias = tg.weight.detach().numpy(), tg.bias.detach().numpy()
    rng = np.random.default_rng(5)
    x = (rng.standard_normal(shape) * 2 + 3).astype(np.float32)
    g = rng.standard_normal(shape).astype(np.float32)
    xt = torch.from_numpy(to_channels_first(x).copy()).requires_grad_(True)
    (tg(xt) * torch.from_numpy(to_channels_first(g).copy())).sum().backward()
    gw, gb, gx = jax.jit(
        jax.grad(lambda w, b, x: jnp.sum(group_norm(x, w, b, groups) * jnp.asarray(g)), argnums=(0, 1, 2))
    )(jnp.asarray(weight), jnp.asarray(bias), jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(gx), to_channels_last(xt.grad.numpy()), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(gw), tg.weight.grad.numpy(), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(gb), tg.bias.grad.numpy(), rtol=1e-4, atol=1e-3)
