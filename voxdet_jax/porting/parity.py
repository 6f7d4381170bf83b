"""Parity of a voxdet-jax model against an official torch reference: per output / intermediate errors.

A reference is an official fixture ``.npz`` of the whole model (``voxdet_lidar_e2e.npz`` layout, see
``fixtures/torch_official/README.md``): inputs ``in/points (1, B, P, 6)`` (the official ``data_dict['points']``
list of one ``(B, P, 6)`` batch), ``in/grid_ind (P, 3)`` or ``(B, P, 3)`` int; outputs of ``model.eval()``
``out/eval/output_voxels (B, C, X, Y, Z)``, ``out/eval/output_bbox (B, 6, x, y, z)``, ``out/eval/pred (B, X, Y,
Z)`` int; optionally ``mid/<name>`` hooked intermediates (torch layout ``(B, C, *spatial)``), compared with the
JAX model's ``intermediates=True`` entries of the same name.

A camera reference (``voxdet_camera_e2e.npz`` layout, ``fixtures/torch_official_camera/README.md``) has the inputs
``in/img (B, N, 3, H, W)``, ``in/stereo_depth (B, N, H, W)``, ``in/cam/{rots, trans, intrins, post_rots,
post_trans, bda}`` and, in eval mode, ``out/eval/pred``, ``out/eval/output_bbox``, ``out/eval/cls_logits_lowres``
(the classifier output BEFORE the final x2 trilinear upsampling; compared by upsampling it with the same
:func:`voxdet_jax.ops.sampling.resize` the head uses, against the JAX ``logits``) and ``mid/eval/*`` (depth-net
context and depth, the LSS volume, the proposal, the VoxFormer output: :data:`CAMERA_MIDS`).
:func:`reference_kind` tells the two apart.

Every comparison is made in the torch layout (the JAX channel-last outputs are moved channel-first). For each
array the report gives the max absolute error, the max relative error ``max|got - want| / max|want|`` (relative
to the reference's scale, robust to near-zero entries) and whether ``|got - want| <= atol + rtol * |want|``
holds everywhere (``np.allclose``). Integer arrays (``pred``) must match exactly; the report gives the number
of differing voxels.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

__all__ = [
    "CAMERA_MIDS",
    "ParityRow",
    "camera_reference_inputs",
    "eval_outputs",
    "format_rows",
    "load_reference",
    "reference_inputs",
    "reference_kind",
    "run_parity",
    "run_train_parity",
]

# README "suggested tolerances (float32, CPU torch vs XLA)": outputs of conv/GN chains rtol 1e-4 / atol 1e-5.
DEFAULT_ATOL = 1e-5
DEFAULT_RTOL = 1e-4
# README: "losses rtol 1e-5" (observed on voxdet_lidar_e2e: <= 2.2e-6 relative after the whole training forward).
TRAIN_RTOL = 1e-5
TRAIN_ATOL = 1e-6

# README (camera): "atol 1e-4 through the 3-D U-Nets and the VoxFormer encoder" -- the camera e2e goes through both
CAMERA_ATOL = 1e-4
# parameter gradients of the whole training loss (observed on voxdet_camera_e2e: max |err| 1.7e-6 over the 128
# gsd/* arrays; the key_norm biases' gradients are float noise around 0 (softmax-invariant), hence an atol)
GRAD_ATOL = 1e-5
GRAD_RTOL = 1e-3

_OUTPUTS = {"out/eval/output_voxels": "logits", "out/eval/output_bbox": "offsets"}


# camera reference mid name -> (JAX intermediate name, JAX channel-last array -> the torch layout)
CAMERA_MIDS = {
    "mid/eval/context": ("depth_net:context", lambda x: np.moveaxis(x, -1, 2)),  # (B, N, C, fH, fW)
    "mid/eval/depth_b0": ("depth_net:depth", lambda x: np.moveaxis(x[:1], -1, 1)),  # sample 0: (1, D, fH, fW)
    "mid/eval/lss_volume": ("img_view_transformer:out", lambda x: np.moveaxis(x, -1, 1)),
    "mid/eval/proposal": ("proposal_layer:out", lambda x: np.moveaxis(x, -1, 1)),
    # the torch hook of the per-sample VoxFormer loop kept sample 0's output
    "mid/eval/img_voxel_feats": ("VoxFormer_head:out", lambda x: np.moveaxis(x[:1], -1, 1)),
}


@dataclasses.dataclass(frozen=True)
class ParityRow:
    """One compared array. ``ok`` is None when the comparison was skipped (``note`` says why)."""

    name: str
    shape: tuple[int, ...]
    max_abs: float
    max_rel: float
    atol: float
    rtol: float
    ok: bool | None
    note: str = ""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def load_reference(reference: str | os.PathLike | Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The reference ``.npz`` as a dict (``FileNotFoundError``/``ValueError`` naming the file when unreadable)."""
    if isinstance(reference, Mapping):
        return dict(reference)
    from voxdet_jax.data.npfile import load_npz

    return load_npz(reference, "reference")


def reference_inputs(ref: Mapping[str, np.ndarray]) -> tuple[jax.Array, jax.Array]:
    """``(points (B, P, 6) float32, grid_ind (B, P, 3) int32)`` from a reference's ``in/points``, ``in/grid_ind``."""
    for k in ("in/points", "in/grid_ind"):
        if k not in ref:
            raise ValueError(
                f"reference: missing the input {k!r} (has {sorted(x for x in ref if x.startswith('in/'))})"
            )
    pts = np.asarray(ref["in/points"], np.float32)
    if pts.ndim == 4:  # the official list of one batch: (1, B, P, C)
        pts = pts[0]
    if pts.ndim != 3:
        raise ValueError(f"reference: in/points must be (1, B, P, C) or (B, P, C), got {pts.shape}")
    gi = np.asarray(ref["in/grid_ind"])
    if gi.ndim == 2:
        gi = gi[None]
    if gi.shape != pts.shape[:2] + (3,) or not np.issubdtype(gi.dtype, np.integer):
        raise ValueError(
            f"reference: in/grid_ind must be (P, 3) or (B, P, 3) int matching points, got {gi.shape} {gi.dtype}"
        )
    return jnp.asarray(pts), jnp.asarray(gi.astype(np.int32))


def reference_kind(ref: Mapping[str, np.ndarray]) -> str:
    """``"camera"`` (has ``in/img``) or ``"lidar"`` (has ``in/points``); ``ValueError`` for neither."""
    if "in/img" in ref:
        return "camera"
    if "in/points" in ref:
        return "lidar"
    raise ValueError(
        f"reference: neither a LiDAR (in/points) nor a camera (in/img) reference; inputs "
        f"{sorted(x for x in ref if x.startswith('in/'))}"
    )


_CAM_KEYS = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")


def camera_reference_inputs(ref: Mapping[str, np.ndarray]) -> tuple:
    """``(img (B, N, H, W, 3), cam_params (6 arrays), stereo_depth (B, H, W))`` float32 from a camera reference.

    The torch ``in/img (B, N, 3, H, W)`` moves channel-last; ``in/stereo_depth (B, N, H, W)`` (``N = 1``) drops
    its camera axis; ``in/cam/*`` are ``img_inputs[1:7]`` as stored.
    """
    missing = [k for k in ("in/img", "in/stereo_depth", *(f"in/cam/{c}" for c in _CAM_KEYS)) if k not in ref]
    if missing:
        raise ValueError(f"reference: missing the camera inputs {missing}")
    img = np.asarray(ref["in/img"], np.float32)
    if img.ndim != 5 or img.shape[2] != 3:
        raise ValueError(f"reference: in/img must be (B, N, 3, H, W), got {img.shape}")
    depth = np.asarray(ref["in/stereo_depth"], np.float32)
    if depth.ndim == 4:
        depth = depth[:, 0]
    cams = tuple(jnp.asarray(np.asarray(ref[f"in/cam/{c}"], np.float32)) for c in _CAM_KEYS)
    return jnp.asarray(np.moveaxis(img, 2, -1)), cams, jnp.asarray(depth)


def _model_inputs(ref: Mapping[str, np.ndarray]) -> tuple:
    if reference_kind(ref) == "camera":
        return camera_reference_inputs(ref)
    points, grid_ind = reference_inputs(ref)
    return points, grid_ind, None


@nnx.jit
def _eval_forward(model, a, b, c):
    return model(a, b, c, intermediates=True)


def _channel_first(x: np.ndarray) -> np.ndarray:
    return np.moveaxis(x, -1, 1) if x.ndim >= 3 else x


def _compare(name: str, got: np.ndarray, want: np.ndarray, atol: float, rtol: float) -> ParityRow:
    if got.shape != want.shape:
        return ParityRow(
            name, tuple(want.shape), np.inf, np.inf, atol, rtol, False, f"shape {got.shape} != {want.shape}"
        )
    if np.issubdtype(want.dtype, np.integer):
        diff = int(np.sum(got.astype(np.int64) != want.astype(np.int64)))
        return ParityRow(
            name,
            tuple(want.shape),
            float(diff > 0),
            float(diff) / max(want.size, 1),
            0.0,
            0.0,
            diff == 0,
            f"{diff} differ",
        )
    got64, want64 = got.astype(np.float64), want.astype(np.float64)
    err = np.abs(got64 - want64)
    max_abs = float(err.max()) if err.size else 0.0
    scale = float(np.abs(want64).max()) if want64.size else 0.0
    max_rel = max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else np.inf)
    ok = bool(np.all(err <= atol + rtol * np.abs(want64))) and bool(np.all(np.isfinite(got64)))
    return ParityRow(name, tuple(want.shape), max_abs, max_rel, atol, rtol, ok)


def eval_outputs(model, reference: str | os.PathLike | Mapping[str, np.ndarray]) -> dict:
    """The eval-mode outputs of ``model`` on the reference inputs, on the host: ``logits``, ``offsets``, ``mid``.

    ``model.eval()`` is set; float32 with ``jax.default_matmul_precision("highest")``; one compile per model
    structure (the state is put on the device committed, so converted and restored models share it).
    """
    inputs = _model_inputs(load_reference(reference))
    model.eval()
    graphdef, state = nnx.split(model)
    model = nnx.merge(graphdef, jax.device_put(state, jax.local_devices()[0]))
    with jax.default_matmul_precision("highest"):
        out = _eval_forward(model, *inputs)
    return jax.device_get(out)


def run_parity(
    model,
    reference: str | os.PathLike | Mapping[str, np.ndarray],
    *,
    atol: float | None = None,
    rtol: float = DEFAULT_RTOL,
) -> list[ParityRow]:
    """Run ``model`` (eval mode) on the reference inputs and compare every output and intermediate.

    ``model``: a :class:`~voxdet_jax.models.voxdet_lidar.VoxDetLiDAR` (e.g. from
    :func:`voxdet_jax.porting.convert.from_torch`); it is switched to eval mode (BatchNorm running statistics,
    no drop path, no aux head), as the reference's ``model.eval()`` forward. float32 with
    ``jax.default_matmul_precision("highest")`` (the torch CPU reference has no TF32).

    Rows: ``out/eval/output_voxels`` (JAX ``logits``), ``out/eval/output_bbox`` (``offsets``), ``out/eval/pred``
    (argmax of the logits, exact), and each ``mid/<name>`` of the reference (skipped, ``ok=None``, when the model
    has no intermediate of that name). A camera reference (a :class:`~voxdet_jax.models.voxdet_camera.VoxDetCamera`
    model) has ``out/eval/cls_logits_lowres`` (see the module docstring) and the :data:`CAMERA_MIDS`.
    ``atol`` defaults to :data:`DEFAULT_ATOL` (LiDAR) / :data:`CAMERA_ATOL` (camera).
    """
    ref = load_reference(reference)
    camera = reference_kind(ref) == "camera"
    if atol is None:
        atol = CAMERA_ATOL if camera else DEFAULT_ATOL
    out = eval_outputs(model, ref)
    if camera:
        return _camera_rows(out, ref, atol, rtol)
    rows = []
    for key, name in _OUTPUTS.items():
        if key in ref:
            if out.get(name) is None:
                rows.append(
                    ParityRow(key, tuple(ref[key].shape), np.inf, np.inf, atol, rtol, False, f"model has no {name!r}")
                )
            else:
                rows.append(_compare(key, _channel_first(np.asarray(out[name])), ref[key], atol, rtol))
    if "out/eval/pred" in ref:
        pred = np.asarray(jnp.argmax(out["logits"], axis=-1)).astype(np.int32)
        rows.append(_compare("out/eval/pred", pred, ref["out/eval/pred"], atol, rtol))
    mid = out.get("mid", {})
    for key in sorted(k for k in ref if k.startswith("mid/")):
        name = key[len("mid/") :]
        if name not in mid:
            rows.append(
                ParityRow(key, tuple(ref[key].shape), np.nan, np.nan, atol, rtol, None, "no such JAX intermediate")
            )
        else:
            rows.append(_compare(key, _channel_first(np.asarray(mid[name])), ref[key], atol, rtol))
    if not rows:
        raise ValueError("reference: nothing to compare (no out/eval/* or mid/* arrays)")
    return rows


def _camera_rows(out: dict, ref: Mapping[str, np.ndarray], atol: float, rtol: float) -> list[ParityRow]:
    from voxdet_jax.ops.sampling import resize

    rows = []
    if "out/eval/cls_logits_lowres" in ref:
        low = jnp.asarray(np.moveaxis(np.asarray(ref["out/eval/cls_logits_lowres"], np.float32), 1, -1))
        with jax.default_matmul_precision("highest"):
            up = np.asarray(resize(low, size=tuple(out["logits"].shape[1:4]), mode="linear"))
        row = _compare("out/eval/cls_logits_lowres", np.asarray(out["logits"]), up, atol, rtol)
        rows.append(dataclasses.replace(row, shape=tuple(ref["out/eval/cls_logits_lowres"].shape),
                                        note="vs the reference upsampled x2 like the head"))  # fmt: skip
    if "out/eval/output_bbox" in ref:
        if out.get("offsets") is None:
            rows.append(ParityRow("out/eval/output_bbox", tuple(ref["out/eval/output_bbox"].shape), np.inf, np.inf,
                                  atol, rtol, False, "model has no 'offsets'"))  # fmt: skip
        else:
            rows.append(_compare("out/eval/output_bbox", _channel_first(np.asarray(out["offsets"])),
                                 ref["out/eval/output_bbox"], atol, rtol))  # fmt: skip
    if "out/eval/pred" in ref:
        pred = np.asarray(jnp.argmax(out["logits"], axis=-1)).astype(np.int32)
        rows.append(_compare("out/eval/pred", pred, ref["out/eval/pred"], atol, rtol))
    mid = out.get("mid", {})
    for key in sorted(k for k in ref if k.startswith("mid/")):
        name, to_torch = CAMERA_MIDS.get(key, (None, None))
        if name is None or name not in mid:
            rows.append(
                ParityRow(key, tuple(ref[key].shape), np.nan, np.nan, atol, rtol, None, "no such JAX intermediate")
            )
        else:
            want = ref[key]
            got = to_torch(np.asarray(mid[name]))
            rows.append(_compare(key, got.astype(want.dtype) if want.dtype == bool else got, want, atol, rtol))
    if not rows:
        raise ValueError("reference: nothing to compare (no out/eval/* or mid/eval/* arrays)")
    return rows


@nnx.jit
def _train_forward(model, a, b, c):
    return model(a, b, c)


def _class_weights(ref: Mapping[str, np.ndarray]) -> np.ndarray:
    """Official CE weights ``1 / ln(freq + 0.001)`` (float64 -> float32) from the reference's meta, else SemanticKITTI."""
    import json

    from voxdet_jax.data.labels import class_weights

    if "meta_json" in ref:
        freq = json.loads(str(ref["meta_json"])).get("model_cfg", {}).get("pts_bbox_head", {}).get("class_frequencies")
        if freq is not None:
            return (1.0 / np.log(np.asarray(freq, np.float64) + 0.001)).astype(np.float32)
    return class_weights("semantickitti")


def _loss_weights(ref: Mapping[str, np.ndarray], default: str):
    """The reference's ``loss_weight_cfg`` of the head and the aux head as a ``LossWeights``, else ``default``."""
    import json

    from voxdet_jax.losses import LossWeights

    if "meta_json" not in ref:
        return LossWeights.preset(default)
    cfg = json.loads(str(ref["meta_json"])).get("model_cfg", {})
    head = cfg.get("pts_bbox_head", {}).get("loss_weight_cfg")
    if head is None:
        return LossWeights.preset(default)
    aux = (cfg.get("pts_bbox_head_aux") or {}).get("loss_weight_cfg", {})
    w = LossWeights.preset(default)
    return LossWeights(
        ce=float(head.get("loss_voxel_ce_weight", w.ce)),
        sem_scal=float(head.get("loss_voxel_sem_scal_weight", w.sem_scal)),
        geo_scal=float(head.get("loss_voxel_geo_scal_weight", w.geo_scal)),
        reg=float(head.get("loss_voxel_ctr_weight", w.reg)),
        aux_ce=float(aux.get("loss_voxel_ce_weight", w.aux_ce)),
        aux_sem_scal=float(aux.get("loss_voxel_sem_scal_weight", w.aux_sem_scal)),
        aux_geo_scal=float(aux.get("loss_voxel_geo_scal_weight", w.aux_geo_scal)),
    )


def _use_gt_refine(ref: Mapping[str, np.ndarray]) -> bool:
    """The reference's ``use_gt_refine`` (the released car filter; KITTI-360 has none); True without a meta."""
    import json

    if "meta_json" not in ref:
        return True
    return bool(json.loads(str(ref["meta_json"])).get("model_cfg", {}).get("use_gt_refine", True))


def _deterministic_config(config):
    """``config`` with every stochastic layer off (the fixtures' train() runs: drop path and dropout disabled)."""
    from voxdet_jax.configs import VoxDetCameraConfig

    if isinstance(config, VoxDetCameraConfig):
        return config.replace(drop_path_rate=0.0, img_drop_path_rate=0.0, aspp_dropout=0.0, voxformer_dropout=0.0)
    return config.replace(drop_path_rate=0.0)


def _train_loss(model, inputs, target, offsets, class_weights, weights):
    from voxdet_jax import losses

    out = model(*inputs)
    total, terms = losses.voxdet_loss(out, target, offsets, class_weights, weights, "official")
    return total, (terms, jnp.argmax(out["logits"], axis=-1).astype(jnp.int32))


@nnx.jit(static_argnames="weights")
def _train_losses(model, inputs, target, offsets, class_weights, weights):
    return _train_loss(model, inputs, target, offsets, class_weights, weights)


@nnx.jit(static_argnames=("weights", "modules"))
def _train_losses_and_grads(model, inputs, target, offsets, class_weights, weights, modules):
    """Losses and d(total)/d(param) of the parameters under the top-level ``modules`` only: the backward pass then
    stops where those modules' inputs come from (the reference stores no other gradients)."""
    wrt = nnx.All(nnx.Param, nnx.Any(*(nnx.PathContains(m) for m in modules)))
    grad_fn = nnx.value_and_grad(_train_loss, argnums=nnx.DiffState(0, wrt), has_aux=True)
    (total, aux), grads = grad_fn(model, inputs, target, offsets, class_weights, weights)
    return total, aux, grads


def run_train_parity(
    model,
    reference: str | os.PathLike | Mapping[str, np.ndarray],
    *,
    atol: float = TRAIN_ATOL,
    rtol: float = TRAIN_RTOL,
    loss_weights: str | None = None,
    grads: bool = False,
    grad_atol: float = GRAD_ATOL,
    grad_rtol: float = GRAD_RTOL,
) -> list[ParityRow]:
    """The reference's training forward: every loss term ``out/train/loss_*``, ``out/train/pred`` (and
    ``out/train/gt_occ_refined`` where stored); with ``grads`` also every ``gsd/<key>`` (d loss_total / d param;
    only the top-level modules the reference has gradients of are differentiated).

    As the reference's ``model.train()`` ``forward_train``: BatchNorm with batch statistics, the aux head on, drop
    path and dropout off (the fixtures disabled them, so a copy of ``model`` with those rates at 0 runs; ``model``
    itself is untouched), the target refined with the released car filter (when the reference's
    ``use_gt_refine``) and the VoxNT offsets of the unrefined ``in/gt_occ``, official losses
    (:func:`voxdet_jax.losses.voxdet_loss`, ``fidelity="official"``) with the reference's class frequencies and
    loss weights (its ``loss_weight_cfg``; ``loss_weights`` names a ``LossWeights`` preset instead). This is the
    only check that exercises the aux head's weights and the train-mode BatchNorm numerically. Works for both
    models (a camera reference runs :class:`~voxdet_jax.models.voxdet_camera.VoxDetCamera`). One compile.
    """
    from voxdet_jax.losses import LossWeights
    from voxdet_jax.ops import voxnt
    from voxdet_jax.porting.convert import from_torch, to_torch
    from voxdet_jax.porting.torch_state import grads_to_torch

    ref = load_reference(reference)
    if "in/gt_occ" not in ref:
        raise ValueError("reference: train parity needs in/gt_occ (the label volume)")
    inputs = _model_inputs(ref)
    train_model = from_torch(to_torch(model, prefix=""), _deterministic_config(model.config))
    train_model.train()
    graphdef, state = nnx.split(train_model)
    train_model = nnx.merge(graphdef, jax.device_put(state, jax.local_devices()[0]))
    labels = jnp.asarray(ref["in/gt_occ"]).astype(jnp.int32)
    rl = voxnt.run_lengths(labels)
    target = voxnt.refine_labels_official(labels, rl) if _use_gt_refine(ref) else labels
    weights = (
        LossWeights.preset(loss_weights) if loss_weights is not None else _loss_weights(ref, _default_weights(ref))
    )
    args = (inputs, target, voxnt.official_offsets(rl), jnp.asarray(_class_weights(ref)))
    with jax.default_matmul_precision("highest"):
        if grads:
            modules = tuple(sorted({k[len("gsd/") :].split(".", 1)[0] for k in ref if k.startswith("gsd/")}))
            if not modules:
                raise ValueError("reference: grads=True needs gsd/* parameter gradients, the reference has none")
            total, (terms, pred), g = _train_losses_and_grads(train_model, *args, weights=weights, modules=modules)
        else:
            total, (terms, pred) = _train_losses(train_model, *args, weights=weights)
    got = {f"out/train/{k}": np.asarray(v) for k, v in terms.items()}
    got["out/train/loss_total"] = np.asarray(total)
    got["out/train/pred"] = np.asarray(pred)
    got["out/train/gt_occ_refined"] = np.asarray(target)
    rows = []
    for key in sorted(k for k in ref if k.startswith("out/train/")):
        if key not in got:
            rows.append(
                ParityRow(key, tuple(ref[key].shape), np.nan, np.nan, atol, rtol, None, "no such JAX loss term")
            )
        else:
            tol = (0.0, 0.0) if np.issubdtype(ref[key].dtype, np.integer) else (atol, rtol)
            rows.append(_compare(key, got[key], ref[key], *tol))
    if grads:
        torch_grads = grads_to_torch(train_model, g)
        for key in sorted(k for k in ref if k.startswith("gsd/")):
            name = key[len("gsd/") :]
            if name not in torch_grads:
                rows.append(ParityRow(key, tuple(ref[key].shape), np.nan, np.nan, grad_atol, grad_rtol, None,
                                      "no such JAX parameter"))  # fmt: skip
            else:
                rows.append(_compare(key, torch_grads[name], ref[key], grad_atol, grad_rtol))
    if not rows:
        raise ValueError("reference: no out/train/* arrays to compare")
    return rows


def _default_weights(ref: Mapping[str, np.ndarray]) -> str:
    return "camera_semantickitti" if reference_kind(ref) == "camera" else "lidar_semantickitti"


def format_rows(rows: list[ParityRow]) -> str:
    """A fixed-width table: name, shape, max abs, max rel, tolerance, verdict."""
    lines = [f"{'array':<34s} {'shape':<22s} {'max_abs':>10s} {'max_rel':>10s} {'atol/rtol':>15s}  verdict"]
    for r in rows:
        verdict = "SKIPPED" if r.ok is None else ("ok" if r.ok else "FAIL")
        tol = "exact" if r.rtol == 0 and r.atol == 0 else f"{r.atol:.0e}/{r.rtol:.0e}"
        lines.append(
            f"{r.name:<34s} {str(r.shape):<22s} {r.max_abs:10.3e} {r.max_rel:10.3e} {tol:>15s}  {verdict}"
            + (f"  ({r.note})" if r.note else "")
        )
    return "\n".join(lines)
