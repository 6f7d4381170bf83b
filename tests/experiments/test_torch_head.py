"""The benchmark's live torch reference head (experiments/_torch_head.py) computes what the JAX head computes.

bench_model.py times both side by side; this checks, at a small size, that the torch port it times is the same
function: logits, offsets, the LiDAR head loss and the gradients w.r.t. both input features.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from conftest import torch_or_skip
from flax import nnx

from voxdet_jax.data.labels import class_weights
from voxdet_jax.losses import LossWeights, voxdet_loss
from voxdet_jax.nn.head import VoxDetHead
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.voxnt import official_offsets, refine_labels_official, run_lengths
from voxdet_jax.porting.torch_state import export_torch_state_dict

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


def test_torch_reference_head_matches_jax_head():
    torch = torch_or_skip()
    sys.path.insert(0, str(EXPERIMENTS))
    import _torch_head  # noqa: PLC0415

    c, out_shape = 32, (16, 16, 8)
    head = VoxDetHead(c, 20, options=BuildOptions(num_groups=8), out_shape=out_shape, rngs=nnx.Rngs(1))
    ref = _torch_head.VoxDetHead(c, 20, layers=4, groups=8, out_shape=out_shape)
    ref.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in export_torch_state_dict(head).items()})
    rng = np.random.default_rng(0)
    cls = rng.standard_normal((1, 8, 8, 4, c)).astype(np.float32)
    box = rng.standard_normal((1, 8, 8, 4, c)).astype(np.float32)
    labels = rng.integers(0, 20, (1, *out_shape)).astype(np.int32)
    labels[0, :4, :4] = 255
    labels[0, 8:, 8:, :4] = 0
    rl = run_lengths(labels)
    target, gt_off = refine_labels_official(jnp.asarray(labels), rl), official_offsets(rl)
    cw = jnp.asarray(class_weights())
    weights = LossWeights(aux_ce=0.0, aux_sem_scal=0.0, aux_geo_scal=0.0)
    graphdef, params = nnx.split(head)

    def loss(cls, box):
        out = nnx.merge(graphdef, params)(cls, box)
        return voxdet_loss(out, target, gt_off, cw, weights)[0], out

    with jax.default_matmul_precision("highest"):
        (total, out), (g_cls, g_box) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(
            jnp.asarray(cls), jnp.asarray(box)
        )

    def cf(a):
        return torch.from_numpy(np.moveaxis(np.asarray(a), -1, 1).copy())

    cls_t, box_t = cf(cls).requires_grad_(True), cf(box).requires_grad_(True)
    logits_t, offsets_t = ref(cls_t, box_t)
    total_t = _torch_head.head_loss(
        logits_t, offsets_t, torch.from_numpy(np.array(target)), cf(gt_off), torch.from_numpy(np.array(cw))
    )
    total_t.backward()

    def cl(t):
        return np.moveaxis(t.detach().numpy(), 1, -1)

    np.testing.assert_allclose(np.asarray(out["logits"]), cl(logits_t), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out["offsets"]), cl(offsets_t), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(total), total_t.item(), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(g_cls), cl(cls_t.grad), rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g_box), cl(box_t.grad), rtol=1e-3, atol=1e-6)
