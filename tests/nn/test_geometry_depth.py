"""``GeometryDepth_Net``: the assembled depth branch.

The camera e2e fixture stores the branch's outputs (``mid/eval/context``, ``mid/eval/depth_b0``) but not its
input (the image neck's features), so the numbers of the whole are checked by the model's e2e parity; here: the
strict key accounting against the e2e fixture's ``sd/depth_net.*`` (abstract module, nothing allocated), the
released parameter count (12,102,702, spec §4.8), the official forward's wiring on a small instance (against the
pieces, each at parity in ``test_depth_net.py`` / ``test_depth_aggregation.py`` / ``tests/ops/test_depth.py``) and
bad input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from flax import nnx

from voxdet_jax.nn.geometry_depth import GeometryDepth_Net
from voxdet_jax.nn.layers import count_params
from voxdet_jax.ops.depth import downsampled_depth_one_hot
from voxdet_jax.porting.torch_state import check_torch_state_dict, load_torch_state_dict, torch_key_table


def _e2e_depth_net_sd() -> tuple[dict, dict[str, np.ndarray]]:
    """The e2e fixture's depth_net config and ``sd/depth_net.*`` (conftest's ``load_fixture`` skip / CI rule)."""
    fx = load_fixture("../torch_official_camera/voxdet_camera_e2e")
    sd = {k[len("sd/depth_net.") :]: v for k, v in fx.items() if k.startswith("sd/depth_net.")}
    return fx["meta"]["model_cfg"]["depth_net"], sd


def test_e2e_state_dict_accounting():
    cfg, sd = _e2e_depth_net_sd()
    m = nnx.eval_shape(
        lambda: GeometryDepth_Net(
            cfg["downsample"],
            cfg["numC_input"],
            cfg["numC_Trans"],
            cfg["cam_channels"],
            dbound=cfg["grid_config"]["dbound"],
            rngs=nnx.Rngs(0),
        )
    )
    report, _ = check_torch_state_dict(m, sd)
    assert report.ok, report.message()


def test_released_param_count():
    """Spec §4.8 / the camera README: depth_net 12,102,702 trainable parameters."""
    m = nnx.eval_shape(lambda: GeometryDepth_Net(8, 512, 128, 33, rngs=nnx.Rngs(0)))
    assert count_params(m) == 12_102_702


def _random_state_dict(module, rng) -> dict[str, np.ndarray]:
    """Random torch-layout values for every key of ``module`` (weights ~ 1/sqrt(fan_in), norm weights ~ 1,
    positive running variances; the zero-init gates ``gamma`` / ``layer_scale`` become 0.5 so they matter)."""
    sd = {}
    for key, leaf in torch_key_table(module).items():
        shape = tuple(leaf.to_torch(np.zeros(leaf.variable.get_value().shape, np.float32)).shape)
        name = key.rsplit(".", 1)[-1]
        if name == "num_batches_tracked":
            sd[key] = np.zeros(shape, np.int64)
        elif name == "running_var":
            sd[key] = rng.uniform(0.5, 1.5, shape).astype(np.float32)
        elif name in ("gamma", "layer_scale"):
            sd[key] = np.full(shape, 0.5, np.float32)
        elif len(shape) == 1 and name == "weight":
            sd[key] = (1.0 + 0.2 * rng.standard_normal(shape)).astype(np.float32)
        else:
            fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 10
            sd[key] = (rng.standard_normal(shape) / np.sqrt(fan_in)).astype(np.float32)
    return sd


def _concretise_rest(module) -> None:
    """Give the abstract leaves without a torch key (the ASPP dropout's RNG state) concrete values."""

    def fill(x):
        if not isinstance(x, jax.ShapeDtypeStruct):
            return x
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.split(jax.random.key(0), x.shape) if x.shape else jax.random.key(0)
        return jnp.zeros(x.shape, x.dtype)

    nnx.update(module, jax.tree.map(fill, nnx.state(module)))


@pytest.fixture(scope="module")
def small():
    """A small instance (D = 112 is fixed), built abstractly and filled with random values (no init compute)."""
    m = nnx.eval_shape(lambda: GeometryDepth_Net(8, 16, 8, 33, aggregation_dims=8, rngs=nnx.Rngs(0)))
    load_torch_state_dict(m, _random_state_dict(m, np.random.default_rng(0)))
    _concretise_rest(m)
    return m


def test_forward_wiring(small):
    """The official forward from its pieces: [depth | context] split, the three softmaxes, mono / stereo roles."""
    m = small
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((1, 8, 8, 16), np.float32))
    mlp = jnp.asarray(rng.standard_normal((1, 33), np.float32))
    depth = rng.uniform(1.0, 60.0, (1, 64, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.5] = 0.0
    stereo_depth = jnp.asarray(depth)
    m.eval()

    def both(mod, x, mlp, sd):
        out = mod.depth_net(x, mlp)
        mono = jax.nn.softmax(out[..., :112], axis=-1)
        stereo = jax.nn.softmax(mod.stereo_volume_encoder(downsampled_depth_one_hot(sd)), axis=-1)
        want = (out[..., 112:], jax.nn.softmax(mod.depth_aggregation(depth_mono=mono, depth_stereo=stereo), axis=-1))
        return mod(x, mlp, sd), want

    with jax.default_matmul_precision("highest"):
        (context, depth_prob), (context_want, depth_want) = nnx.jit(both)(m, x, mlp, stereo_depth)
    assert context.shape == (1, 8, 8, 8) and depth_prob.shape == (1, 8, 8, 112)
    np.testing.assert_allclose(context, context_want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(depth_prob, depth_want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(jnp.sum(depth_prob, -1), 1.0, rtol=1e-5)


def test_bad_input(small):
    with pytest.raises(ValueError, match="dbound must give 112 depth bins"):
        GeometryDepth_Net(8, 16, 8, dbound=(2.0, 58.0, 1.0), rngs=nnx.Rngs(0))
    m = small
    x, mlp = jnp.zeros((2, 8, 8, 16)), jnp.zeros((2, 33))
    with pytest.raises(ValueError, match=r"stereo_depth must have shape \(B, H \* 8, W \* 8\) = \(2, 64, 64\)"):
        m(x, mlp, jnp.zeros((2, 64, 72)))
    with pytest.raises(ValueError, match=r"x must have shape \(B, H, W, 16\)"):
        m(jnp.zeros((2, 8, 8, 12)), mlp, jnp.zeros((2, 64, 64)))
