"""Parity of a voxdet-jax model against an official torch reference: per output / intermediate errors.

A reference is an official fixture ``.npz`` of the whole model (``voxdet_lidar_e2e.npz`` layout, see
``fixtures/torch_official/README.md``): inputs ``in/points (1, B, P, 6)`` (the official ``data_dict['points']``
list of one ``(B, P, 6)`` batch), ``in/grid_ind (P, 3)`` or ``(B, P, 3)`` int; outputs of ``model.eval()``
``out/eval/output_voxels (B, C, X, Y, Z)``, ``out/eval/output_bbox (B, 6, x, y, z)``, ``out/eval/pred (B, X, Y,
Z)`` int; optionally ``mid/<name>`` hooked intermediates (torch layout ``(B, C, *spatial)``), compared with the
JAX model's ``intermediates=True`` entries of the same name.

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
    "ParityRow",
    "eval_outputs",
    "format_rows",
    "load_reference",
    "reference_inputs",
    "run_parity",
    "run_train_parity",
]

# README "suggested tolerances (float32, CPU torch vs XLA)": outputs of conv/GN chains rtol 1e-4 / atol 1e-5.
DEFAULT_ATOL = 1e-5
DEFAULT_RTOL = 1e-4
# README: "losses rtol 1e-5" (observed on voxdet_lidar_e2e: <= 2.2e-6 relative after the whole training forward).
TRAIN_RTOL = 1e-5
TRAIN_ATOL = 1e-6

_OUTPUTS = {"out/eval/output_voxels": "logits", "out/eval/output_bbox": "offsets"}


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


@nnx.jit
def _eval_forward(model, points, grid_ind):
    return model(points, grid_ind, None, intermediates=True)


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
    points, grid_ind = reference_inputs(load_reference(reference))
    model.eval()
    graphdef, state = nnx.split(model)
    model = nnx.merge(graphdef, jax.device_put(state, jax.local_devices()[0]))
    with jax.default_matmul_precision("highest"):
        out = _eval_forward(model, points, grid_ind)
    return jax.device_get(out)


def run_parity(
    model,
    reference: str | os.PathLike | Mapping[str, np.ndarray],
    *,
    atol: float = DEFAULT_ATOL,
    rtol: float = DEFAULT_RTOL,
) -> list[ParityRow]:
    """Run ``model`` (eval mode) on the reference inputs and compare every output and intermediate.

    ``model``: a :class:`~voxdet_jax.models.voxdet_lidar.VoxDetLiDAR` (e.g. from
    :func:`voxdet_jax.porting.convert.from_torch`); it is switched to eval mode (BatchNorm running statistics,
    no drop path, no aux head), as the reference's ``model.eval()`` forward. float32 with
    ``jax.default_matmul_precision("highest")`` (the torch CPU reference has no TF32).

    Rows: ``out/eval/output_voxels`` (JAX ``logits``), ``out/eval/output_bbox`` (``offsets``), ``out/eval/pred``
    (argmax of the logits, exact), and each ``mid/<name>`` of the reference (skipped, ``ok=None``, when the model
    has no intermediate of that name).
    """
    ref = load_reference(reference)
    out = eval_outputs(model, ref)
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


@nnx.jit
def _train_forward(model, points, grid_ind):
    return model(points, grid_ind, None)


def _class_weights(ref: Mapping[str, np.ndarray]) -> np.ndarray:
    """Official CE weights ``1 / ln(freq + 0.001)`` (float64 -> float32) from the reference's meta, else SemanticKITTI."""
    import json

    from voxdet_jax.data.labels import class_weights

    if "meta_json" in ref:
        freq = json.loads(str(ref["meta_json"])).get("model_cfg", {}).get("pts_bbox_head", {}).get("class_frequencies")
        if freq is not None:
            return (1.0 / np.log(np.asarray(freq, np.float64) + 0.001)).astype(np.float32)
    return class_weights("semantickitti")


def run_train_parity(
    model,
    reference: str | os.PathLike | Mapping[str, np.ndarray],
    *,
    atol: float = TRAIN_ATOL,
    rtol: float = TRAIN_RTOL,
    loss_weights: str = "lidar_semantickitti",
) -> list[ParityRow]:
    """The reference's training forward: every loss term ``out/train/loss_*`` and ``out/train/pred``.

    As the reference's ``model.train()`` ``forward_train``: BatchNorm with batch statistics, the aux head on, drop
    path off (the fixture disabled it, so a copy of ``model`` with ``drop_path_rate=0`` runs; ``model`` itself is
    untouched), the target refined with the released car filter and the VoxNT offsets of the unrefined
    ``in/gt_occ``, official losses (:func:`voxdet_jax.losses.voxdet_loss`, ``fidelity="official"``) with the
    reference's class frequencies. This is the only check that exercises the aux head's weights and the
    train-mode BatchNorm numerically.
    """
    from voxdet_jax import losses
    from voxdet_jax.ops import voxnt
    from voxdet_jax.porting.convert import from_torch, to_torch

    ref = load_reference(reference)
    if "in/gt_occ" not in ref:
        raise ValueError("reference: train parity needs in/gt_occ (the label volume)")
    points, grid_ind = reference_inputs(ref)
    cfg = model.config.replace(drop_path_rate=0.0)
    train_model = from_torch(to_torch(model, prefix=""), cfg)
    train_model.train()
    graphdef, state = nnx.split(train_model)
    train_model = nnx.merge(graphdef, jax.device_put(state, jax.local_devices()[0]))
    labels = jnp.asarray(ref["in/gt_occ"]).astype(jnp.int32)
    rl = voxnt.run_lengths(labels)
    target = voxnt.refine_labels_official(labels, rl)
    with jax.default_matmul_precision("highest"):
        out = _train_forward(train_model, points, grid_ind)
        total, terms = losses.voxdet_loss(
            out, target, voxnt.official_offsets(rl), jnp.asarray(_class_weights(ref)),
            losses.LossWeights.preset(loss_weights), "official",
        )  # fmt: skip
    got = {f"out/train/{k}": np.asarray(v) for k, v in terms.items()}
    got["out/train/loss_total"] = np.asarray(total)
    got["out/train/pred"] = np.asarray(jnp.argmax(out["logits"], axis=-1)).astype(np.int32)
    rows = []
    for key in sorted(k for k in ref if k.startswith("out/train/")):
        if key not in got:
            rows.append(
                ParityRow(key, tuple(ref[key].shape), np.nan, np.nan, atol, rtol, None, "no such JAX loss term")
            )
        else:
            rows.append(_compare(key, got[key], ref[key], atol, rtol))
    if not rows:
        raise ValueError("reference: no out/train/* arrays to compare")
    return rows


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
