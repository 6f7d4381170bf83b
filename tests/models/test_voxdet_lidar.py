"""VoxDetLiDAR: whole-model parity with the official ``voxdet_lidar_e2e`` fixture (eval outputs, the 7 training
losses and the parameter gradients it stores), train/eval behaviour, padded batches, and a smoke test of every
ablation switch at a tiny size (shapes, finiteness, and that each switch changes exactly what it should)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from flax import nnx

from voxdet_jax.configs import ABLATION_ROWS, VoxDetLiDARConfig
from voxdet_jax.data.labels import class_weights
from voxdet_jax.losses import voxdet_loss
from voxdet_jax.models import build_model
from voxdet_jax.nn.layers import count_params
from voxdet_jax.ops.voxnt import official_offsets, refine_labels_official, run_lengths
from voxdet_jax.porting.torch_state import (
    export_torch_state_dict,
    grads_from_fixture,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
)


def _c2t(a):
    return np.transpose(np.asarray(a), (0, 4, 1, 2, 3))


def _e2e_config(fx, conv_impl: str = "xla") -> VoxDetLiDARConfig:
    mc = fx["meta"]["model_cfg"]
    head = mc["pts_bbox_head"]
    c = mc["lidar_tokenizer"]["out_channels"]
    return VoxDetLiDARConfig(
        channels=c,
        label_shape=tuple(head["occ_size"]),
        num_groups=head["num_groups"],
        head_channels=c // 2,
        backbone_layers=tuple(mc["lidar_backbone"]["num_layer"]),
        occ_encoder_layers=tuple(mc["occ_encoder_backbone"]["local_aggregator"]["local_encoder_backbone"]["num_layer"]),
        num_inst_layer=head["num_inst_layer"],
        drop_path_rate=0.0,  # the fixture ran with DropPath disabled (deterministic train mode)
        conv_impl=conv_impl,
    )


@pytest.fixture(scope="module", params=["xla", "winograd"])
def e2e(request):
    """The fixture and the official-weights model, built abstractly (no random init) then filled strictly; with the
    plain 3-D convs and with the Winograd ones (``conv_impl="winograd"``, the released preset's)."""
    fx = load_fixture("voxdet_lidar_e2e")
    m = nnx.eval_shape(lambda: build_model(_e2e_config(fx, request.param)))
    assert count_params(m) == fx["meta"]["n_params"] == 421_076
    load_torch_state_dict(m, state_dict_from_fixture(fx))  # strict: every key of the official tree, no extra
    pts = jnp.asarray(fx["in/points"][0])  # (1, 1, P, 6) -> (1, P, 6)
    gi = jnp.asarray(fx["in/grid_ind"][None])  # (P, 3) -> (1, P, 3)
    return fx, m, pts, gi


def test_e2e_eval_parity(e2e):
    fx, m, pts, gi = e2e
    m = nnx.clone(m)
    m.eval()
    with jax.default_matmul_precision("highest"):
        out = m(pts, gi, intermediates=True)
    assert "aux_logits" not in out
    np.testing.assert_allclose(_c2t(out["logits"]), fx["out/eval/output_voxels"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(_c2t(out["offsets"]), fx["out/eval/output_bbox"], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.argmax(np.asarray(out["logits"]), -1), fx["out/eval/pred"])
    mid = out["mid"]
    c = m.config.channels
    assert mid["lidar_tokenizer:out"].shape == (1, 8, 8, 4, c)
    assert mid["voxel_backbone:out2"].shape == (1, 2, 2, 1, c)
    assert mid["local_encoder_neck:cls0"].shape == mid["voxel_neck:out0"].shape == (1, 8, 8, 4, c)


@pytest.mark.slow
def test_e2e_train_losses_and_grads(e2e):
    """Train mode (BN batch statistics, aux head): the 7 official loss terms and d(loss_total)/d(params) of the
    head, aux head and lidar_tokenizer, through the whole model."""
    fx, m, pts, gi = e2e
    m = nnx.clone(m)
    gt = jnp.asarray(fx["in/gt_occ"])
    rl = run_lengths(gt)
    target = refine_labels_official(gt, rl)
    gt_offsets = official_offsets(rl)  # from the UNrefined labels, as released
    cw = jnp.asarray(class_weights())
    m.train()

    def loss_fn(model):
        out = model(pts, gi)
        total, terms = voxdet_loss(out, target, gt_offsets, cw)
        return total, (terms, out)

    with jax.default_matmul_precision("highest"):
        (total, (terms, out)), grads = nnx.value_and_grad(loss_fn, has_aux=True)(m)
    assert out["aux_logits"].shape == out["logits"].shape == (1, 16, 16, 8, 20)
    np.testing.assert_allclose(float(total), fx["out/train/loss_total"], rtol=1e-5)
    assert len(terms) == 7
    for k, v in terms.items():
        np.testing.assert_allclose(float(v), fx[f"out/train/{k}"], rtol=1e-5, err_msg=k)
    np.testing.assert_array_equal(np.argmax(np.asarray(out["logits"]), -1), fx["out/train/pred"])
    got = grads_to_torch(m, grads)
    want = grads_from_fixture(fx)
    assert len(want) == 76 and set(want) <= set(got)
    for k, v in want.items():
        # Biases before a BN and the key-norm biases (softmax shift invariance) have a mathematically zero
        # gradient; torch's values there are float noise (<= 1.4e-6), hence the absolute floor.
        np.testing.assert_allclose(got[k], v, rtol=0, atol=2e-3 * np.abs(v).max() + 5e-6, err_msg=k)


# ----------------------------------------------------------------------------------------------------------
# ablation switches at a tiny size

_TINY = VoxDetLiDARConfig(
    channels=8,
    label_shape=(16, 16, 8),
    num_groups=4,
    head_channels=4,
    backbone_layers=(1, 1, 1),
    occ_encoder_layers=(1, 1, 1),
    num_inst_layer=2,
    drop_path_rate=0.0,
)


def _tiny_inputs(b=2, p=200, seed=0):
    rng = np.random.default_rng(seed)
    fs = _TINY.feature_shape
    gi = np.stack([rng.integers(0, s, (b, p)) for s in fs], -1).astype(np.int32)
    pts = rng.normal(size=(b, p, 6)).astype(np.float32)
    mask = np.ones((b, p), bool)
    mask[1, p // 2 :] = False
    return jnp.asarray(pts), jnp.asarray(gi), jnp.asarray(mask)


@pytest.fixture(scope="module")
def tiny_full():
    m = build_model(_TINY, seed=3)
    m.eval()
    sd = export_torch_state_dict(m)
    with jax.default_matmul_precision("highest"):
        out = m(*_tiny_inputs())
    return sd, out


VARIANTS = {
    **{f"row_{k}": v for k, v in ABLATION_ROWS.items()},
    "sve_reg": dict(sve="reg"),
    "sampler_paper": dict(sampler="paper"),
    "one_inst_layer": dict(num_inst_layer=1),
    "no_inst_layer": dict(num_inst_layer=0),
    "no_aux": dict(aux_head=False),
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_ablation_variant(tiny_full, name):
    """Load the full model's weights (shared modules only) into the variant: outputs have the right shapes, are
    finite, and exactly the parts downstream of the switched component change."""
    full_sd, full_out = tiny_full
    ov = VARIANTS[name]
    cfg = _TINY.replace(**ov)
    m = build_model(cfg, seed=5)
    load_torch_state_dict(m, full_sd, strict=False)
    own = export_torch_state_dict(m)
    renamed = "local_encoder_neck.lateral_convs.", "local_encoder_neck.fpn_convs.", "local_encoder_neck.sp_tpvs."
    assert {k for k in own if not any(r in k for r in renamed)} <= set(full_sd)  # variants only remove modules
    m.eval()
    with jax.default_matmul_precision("highest"):
        out = m(*_tiny_inputs())
    assert out["logits"].shape == (2, 16, 16, 8, 20)
    assert bool(jnp.all(jnp.isfinite(out["logits"].astype(jnp.float32))))
    if not cfg.use_reg_branch:
        assert "offsets" not in out
        assert not any(k.startswith("pts_bbox_head.bbox_convs") for k in own)
    else:
        assert out["offsets"].shape == (2, 4, 4, 2, 6)
        assert bool(jnp.all((out["offsets"] >= 0) & (out["offsets"] <= 1)))
    reg_path_same = cfg.sve in ("decoupled", "reg") and cfg.use_reg_branch  # "reg": only the cls branch lost TPVs
    changes_logits = name not in ("no_aux", "row_f")
    if name == "row_f":  # the full model itself
        np.testing.assert_allclose(out["logits"], full_out["logits"], rtol=1e-5, atol=1e-6)
    if name == "no_aux":
        assert not any(k.startswith("pts_bbox_head_aux") for k in own)
        np.testing.assert_allclose(out["logits"], full_out["logits"], rtol=1e-5, atol=1e-6)
    if changes_logits:
        assert not np.allclose(out["logits"], full_out["logits"], atol=1e-6)
    if reg_path_same:  # the regression path is untouched
        np.testing.assert_allclose(out["offsets"], full_out["offsets"], rtol=1e-5, atol=1e-6)
    if cfg.sve == "cls" and cfg.use_reg_branch:  # the regression branch lost its TPVs
        assert not np.allclose(out["offsets"], full_out["offsets"], atol=1e-6)


def test_padded_batch_is_per_sample(tiny_full):
    """Eval mode: swapping the samples swaps the outputs, and padded points (masked) do not matter."""
    full_sd, full_out = tiny_full
    m = build_model(_TINY)
    load_torch_state_dict(m, full_sd)
    m.eval()
    pts, gi, mask = _tiny_inputs()
    p = pts.shape[1]
    perm = np.random.default_rng(1).permutation(p // 2)
    pts1 = jnp.concatenate([pts[1, perm], 1e3 + pts[1, p // 2 :]])  # shuffled valid points, junk padding
    gi1 = jnp.concatenate([gi[1, perm], jnp.zeros_like(gi[1, p // 2 :])])
    with jax.default_matmul_precision("highest"):
        out = m(jnp.stack([pts1, pts[0]]), jnp.stack([gi1, gi[0]]), mask[::-1])
    np.testing.assert_allclose(out["logits"], full_out["logits"][::-1], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out["offsets"], full_out["offsets"][::-1], rtol=1e-4, atol=1e-6)


def test_input_errors(tiny_full):
    m = build_model(_TINY)
    gi = jnp.zeros((1, 5, 3), jnp.int32)
    with pytest.raises(ValueError, match="points"):
        m(jnp.zeros((1, 5, 4)), gi)
    with pytest.raises(ValueError, match="grid_ind"):
        m(jnp.zeros((1, 5, 6)), gi.astype(jnp.float32))
    with pytest.raises(ValueError, match="point_mask"):
        m(jnp.zeros((1, 5, 6)), gi, jnp.ones((2, 5), bool))
    with pytest.raises(ValueError, match="VoxDetLiDARConfig"):
        type(m)({"channels": 8}, rngs=nnx.Rngs(0))


def test_train_mode_aux_and_drop_path(tiny_full):
    cfg = _TINY.replace(drop_path_rate=0.9)  # block rates up to 0.6: some sample path is dropped
    m = build_model(cfg)
    inputs = _tiny_inputs()
    forward = nnx.jit(lambda model, *a: model(*a))  # one compile per mode instead of op-by-op dispatch
    m.train()
    a = forward(m, *inputs)
    b = forward(m, *inputs)
    assert a["aux_logits"].shape == a["logits"].shape
    assert not np.allclose(a["logits"], b["logits"])  # drop path draws new masks each call
    m.eval()
    assert m.deterministic
    c, d = forward(m, *inputs), forward(m, *inputs)
    assert "aux_logits" not in c
    np.testing.assert_array_equal(c["logits"], d["logits"])


def test_remat_reaches_every_block_and_changes_no_number():
    """``remat=True`` in the config reaches every block that can recompute (both ResNet3Ds, the SD-FPN, the head and
    the aux head: the head and SD-FPN once got the default False), and the training forward's loss and parameter
    gradients equal those without remat, with fewer temporaries in the compiled step."""
    plain, remat = build_model(_TINY, seed=3), build_model(_TINY.replace(remat=True), seed=3)
    blocks = (
        "voxel_backbone",
        "occ_encoder_backbone.local_aggregator.local_encoder_backbone",
        "occ_encoder_backbone.local_aggregator.local_encoder_neck",
        "pts_bbox_head",
        "pts_bbox_head_aux",
    )
    held = {".".join(map(str, p)): n.options for p, n in nnx.iter_graph(remat) if hasattr(n, "options")}
    assert set(blocks) <= set(held)
    assert all(o.remat for o in held.values()) and all(held[""] is held[b] for b in blocks)
    assert not any(n.options.remat for _, n in nnx.iter_graph(plain) if hasattr(n, "options"))

    inputs = _tiny_inputs()

    def step(model):
        model.train()
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)

        def loss(p, r):
            out = nnx.merge(graphdef, p, jax.tree.map(lambda v: v, r))(*inputs)  # fresh Variables at this level
            return sum(jnp.sum(jnp.sin(out[k])) for k in ("logits", "offsets", "aux_logits"))

        compiled = jax.jit(jax.value_and_grad(loss)).lower(params, rest).compile()
        return compiled(params, rest), compiled.memory_analysis().temp_size_in_bytes

    with jax.default_matmul_precision("highest"):
        (la, ga), temp_plain = step(plain)
        (lb, gb), temp_remat = step(remat)
    np.testing.assert_allclose(float(la), float(lb), rtol=1e-6)
    # atol per leaf, relative to its largest gradient with a floor at 1e-3 of the largest of all: parameters before a
    # BatchNorm (e.g. the point-feature BN's bias) have a mathematically zero gradient, whose float noise differs
    # between the two schedules
    scale = max(float(np.abs(np.asarray(u)).max()) for u in jax.tree.leaves(ga))
    for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
        u = np.asarray(u)
        np.testing.assert_allclose(u, np.asarray(v), rtol=1e-4, atol=1e-4 * max(np.abs(u).max(), 1e-3 * scale))
    assert temp_remat < temp_plain, (temp_remat, temp_plain)
