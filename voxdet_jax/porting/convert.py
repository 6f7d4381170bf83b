"""Official VoxDet (torch) checkpoints <-> voxdet-jax models, both ways, with strict accounting.

Both released models: VoxDet-L (``VoxDetLiDAR``, :class:`~voxdet_jax.configs.VoxDetLiDARConfig`) and the camera
VoxDet (``VoxDet``, :class:`~voxdet_jax.configs.VoxDetCameraConfig`); the preset or config says which.

The one declarative table of renames and layout transforms is :func:`voxdet_jax.porting.torch_state.torch_key_table`
of the model: the NNX attribute names follow the official torch module tree, and every parameter-owning layer
declares its torch leaf names and layout transforms (``TORCH_LAYOUT`` in :mod:`voxdet_jax.nn.layers`):

* Conv3d ``(O, I, kx, ky, kz)`` -> ``(kx, ky, kz, I, O)``; Conv2d and torchvision DeformConv2d ``(O, I, kh, kw)``
  -> ``(kh, kw, I, O)``; Linear ``(O, I)`` -> ``(I, O)``;
* ConvTranspose ``(I, O, k...)`` -> ``(k..., I, O)``;
* GroupNorm / BatchNorm affine and BatchNorm ``running_mean``/``running_var`` unchanged; ``num_batches_tracked``
  int64 in torch, int32 here (range-checked), int64 again on export;
* the camera model's frozen constants (the LSS ``frustum``/``dx``/``bx``/``nx`` nn.Parameters with
  ``requires_grad=False`` and the ``image_grid``/``vox_coords``/``ref_3d`` buffers) are model variables that are
  not parameters: loaded from and exported to the state dict like any leaf (a converted checkpoint carries its
  own values), never trained or counted.

A checkpoint of the other model (a camera state dict for a LiDAR preset or the reverse) is named as such in the
error.

Converted checkpoints are ordinary voxdet-jax work directories (see :func:`save_converted`), so ``voxdet-jax
evaluate/predict/parity/convert --to-torch`` read them like training runs. They run with the ``official``
fidelity (the axis-scrambled aggregation sampler and the released losses the weights were trained with);
:func:`warn_if_not_official` warns when a converted checkpoint is set to the ``paper`` fidelity.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx

from voxdet_jax.configs import OccupancyConfig, VoxDetCameraConfig, get_model_config
from voxdet_jax.porting.checkpoints import MODEL_PREFIX, normalize_state_dict, read_state_dict
from voxdet_jax.porting.official_config import config_from_official, converted_experiment
from voxdet_jax.porting.torch_state import (
    StateDictReport,
    check_torch_state_dict,
    export_torch_state_dict,
    torch_key_table,
)

__all__ = [
    "CAMERA_MODULES",
    "LIDAR_MODULES",
    "PORTING_FILE",
    "abstract_model",
    "check_state_dict",
    "config_from_official",
    "converted_experiment",
    "detect_official_model",
    "from_torch",
    "from_torch_state",
    "load_workdir_model",
    "official_key_shapes",
    "save_converted",
    "to_torch",
    "warn_if_converted_not_official",
    "warn_if_not_official",
]

LIDAR_MODULES = (
    "lidar_tokenizer",
    "voxel_backbone",
    "voxel_neck",
    "occ_encoder_backbone",
    "pts_bbox_head",
    "pts_bbox_head_aux",
)
CAMERA_MODULES = ("img_backbone", "img_neck", "depth_net", "img_view_transformer", "proposal_layer", "VoxFormer_head")
PORTING_FILE = "porting.json"


# ---------------------------------------------------------------------------------------------------------------
# configs


def _as_config(preset: str | OccupancyConfig) -> OccupancyConfig:
    if isinstance(preset, OccupancyConfig) and hasattr(type(preset), "kind"):
        return preset
    if isinstance(preset, str):
        return get_model_config(preset)
    raise ValueError(
        f"preset must be a preset name or a model config (VoxDetLiDARConfig / VoxDetCameraConfig), got "
        f"{type(preset).__name__}"
    )


def _model_kind(config: OccupancyConfig) -> str:
    """``"camera"`` or ``"lidar"`` (the :func:`detect_official_model` names) of a config."""
    return "camera" if isinstance(config, VoxDetCameraConfig) else "lidar"


_MODEL_NAMES = {"lidar": "VoxDet-L model (VoxDetLiDAR)", "camera": "camera VoxDet model (VoxDet)"}
_TOP_MODULES = {"lidar": LIDAR_MODULES, "camera": CAMERA_MODULES}


def official_key_shapes(
    path: str | os.PathLike, section: str = "VoxDetLiDAR"
) -> dict[str, tuple[tuple[int, ...], str]]:
    """Parse ``official_state_dict_keys.txt``: ``{key: (shape, kind)}`` of one model section.

    The file has ``# VoxDetLiDAR ...`` and ``# VoxDet camera ...`` section headers, then ``key<TAB>[d0, d1]<TAB>kind``
    lines (kind ``param``/``buffer``/``frozen-param``). ``section`` is ``"VoxDetLiDAR"`` or ``"VoxDet camera"``.
    """
    out: dict[str, tuple[tuple[int, ...], str]] = {}
    current = None
    for line in Path(path).read_text().splitlines():
        if line.startswith("#"):
            m = re.match(r"#\s*(VoxDetLiDAR|VoxDet camera)\b", line)
            if m:
                current = m.group(1)
            continue
        if not line.strip() or current != section:
            continue
        key, shape, kind = line.split("\t")
        dims = tuple(int(d) for d in shape.strip("[]").split(",") if d.strip())
        out[key] = (dims, kind)
    if not out:
        raise ValueError(f"{str(path)!r}: no keys in section {section!r}")
    return out


# ---------------------------------------------------------------------------------------------------------------
# torch -> JAX


def abstract_model(config: OccupancyConfig):
    """The model's structure with ``jax.ShapeDtypeStruct`` leaves (``nnx.eval_shape``): no initialiser runs.

    A fresh module every call (its variables are new objects), from a per-config cache of the traced structure.
    """
    graphdef, state = _abstract_parts(config)
    return nnx.merge(graphdef, jax.tree.map(lambda x: x, state))  # tree.map: new Variable objects, shared SDS


@contextlib.contextmanager
def _cheap_tracer_errors():
    """Trace a model's construction without JAX composing tracer-origin messages nobody reads.

    Every ``rngs.params()`` of an initialiser updates the stream's count with ``count[...] += 1``; under a trace
    flax's ``Variable.set_value`` then reads ``.sharding`` of a tracer, whose ``AttributeError`` message JAX
    builds by walking the whole jaxpr traced so far (``DynamicJaxprTracer._origin_msg``): quadratic in the
    number of initialisers. For the camera model (750 variables) that is 3/4 of ``nnx.eval_shape`` (16 s -> 4 s
    for ``tiny_camera_synthetic`` on the 2-core machine). The message text is dropped only while the model is
    built (the attribute error itself is raised and caught as before); restored afterwards.
    """
    try:
        from jax._src.interpreters import partial_eval as pe

        cls = pe.DynamicJaxprTracer
        original = cls.__dict__.get("_origin_msg")
    except (ImportError, AttributeError):  # another JAX: nothing to shorten
        yield
        return
    if original is None:
        yield
        return
    cls._origin_msg = lambda self: ""
    try:
        yield
    finally:
        cls._origin_msg = original


@functools.lru_cache(maxsize=8)
def _abstract_parts(config: OccupancyConfig):
    from voxdet_jax.models import build_model

    with _cheap_tracer_errors():
        return nnx.split(nnx.eval_shape(lambda: build_model(config)))


@functools.lru_cache(maxsize=8)
def _fresh_other_state(config: OccupancyConfig, seed: int = 0) -> nnx.State:
    """The non-parameter, non-statistic state of ``build_model(config, seed=seed)`` (DropPath RNG keys/counts, and
    the camera model's frozen constants, which :func:`from_torch` takes from the checkpoint instead).

    Computed under ``jax.jit`` so XLA drops the (unused) parameter initialisers: cheap even at full size. Cached
    per config (immutable arrays; :func:`from_torch` copies the tree before ``nnx.update``).
    """
    from voxdet_jax.models import build_model

    def other():
        return nnx.split(build_model(config, seed=seed), nnx.Param, nnx.BatchStat, ...)[3]

    with _cheap_tracer_errors():
        return jax.jit(other)()


def detect_official_model(state_dict: Mapping[str, Any]) -> str:
    """``"lidar"``, ``"camera"`` or ``"unknown"`` from the top-level module names (keys without ``model.``)."""
    tops = {k.split(".", 1)[0] for k in state_dict}
    if tops & set(CAMERA_MODULES):
        return "camera"
    if tops & set(LIDAR_MODULES):
        return "lidar"
    return "unknown"


def _load_sd(state_dict_or_path) -> tuple[dict[str, np.ndarray], str]:
    if isinstance(state_dict_or_path, (str, os.PathLike)):
        return read_state_dict(state_dict_or_path), str(state_dict_or_path)
    return normalize_state_dict(state_dict_or_path, source="state_dict"), "state_dict"


def from_torch(state_dict_or_path, preset: str | OccupancyConfig):
    """An official VoxDet state dict -> the voxdet-jax model of ``preset`` holding it.

    ``state_dict_or_path``: a ``{key: tensor/array}`` mapping (with or without the ``model.`` prefix, or a
    Lightning checkpoint dict with ``"state_dict"``) or a ``.ckpt/.pt/.safetensors/.npz`` path
    (:func:`voxdet_jax.porting.checkpoints.read_state_dict`). ``preset``: a preset name or a config
    (:class:`~voxdet_jax.configs.VoxDetLiDARConfig` -> ``VoxDetLiDAR``, :class:`~voxdet_jax.configs.VoxDetCameraConfig`
    -> ``VoxDetCamera``).

    Strict: every torch key consumed exactly once, every NNX parameter, BatchNorm statistic and frozen constant
    filled, and anything missing, unexpected, mis-shaped or of the wrong dtype kind reported at once in one
    ``ValueError`` (a checkpoint of the other model is named as such). The model is built abstractly and filled
    from the state dict, so no random initialisation runs. Returned in training mode like ``build_model``; call
    ``.eval()`` for inference. torch counterpart: ``model.load_state_dict(sd, strict=True)``.
    """
    cfg = _as_config(preset)
    sd, source = _load_sd(state_dict_or_path)
    model = abstract_model(cfg)
    report, updates = check_torch_state_dict(model, sd)
    if not report.ok:
        want, kind = _model_kind(cfg), detect_official_model(sd)
        head = f"{source}: does not fit the {_MODEL_NAMES[want]} of this preset"
        if kind not in (want, "unknown"):
            tops = sorted({k.split(".", 1)[0] for k in sd} & set(_TOP_MODULES[kind]))
            head = (
                f"{source}: this is a {'camera VoxDet' if kind == 'camera' else 'VoxDet-L (LiDAR)'} checkpoint "
                f"(keys under {', '.join(tops)}), but the preset builds the {_MODEL_NAMES[want]}: give a "
                f"{'camera (voxdet_c_*)' if kind == 'camera' else 'LiDAR (voxdet_l_*)'} preset or config"
            )
        elif kind == "unknown":
            head = (
                f"{source}: not a VoxDet checkpoint (no key under {', '.join(LIDAR_MODULES)} or "
                f"{', '.join(CAMERA_MODULES)})"
            )
        raise ValueError(head + "\n" + report.message())
    table = torch_key_table(model)
    for key, value in updates.items():
        table[key].variable.set_value(value)
    _fill_unfilled(model, _fresh_other_state(cfg))
    unfilled = _unfilled_paths(model)
    if unfilled:  # a model variable without a torch key (a layer missing TORCH_LAYOUT): a bug, never silent
        raise ValueError(f"{source}: model variables without a torch key, left unfilled: {', '.join(unfilled)}")
    return model


def _is_abstract(v) -> bool:
    return isinstance(v.get_value() if hasattr(v, "get_value") else v, jax.ShapeDtypeStruct)


def _unfilled_paths(model) -> list[str]:
    return [".".join(str(p) for p in path) for path, v in nnx.to_flat_state(nnx.state(model)) if _is_abstract(v)]


def _fill_unfilled(model, fresh: nnx.State) -> None:
    """Set the variables of ``model`` that are still abstract from ``fresh`` (the state without torch keys: DropPath
    RNG keys/counts); what the checkpoint filled (e.g. the camera model's frozen constants) is kept."""
    current = {tuple(path): v for path, v in nnx.to_flat_state(nnx.state(model))}
    todo = [
        (path, v)
        for path, v in nnx.to_flat_state(fresh)
        if tuple(path) in current and _is_abstract(current[tuple(path)])
    ]
    if todo:
        nnx.update(model, nnx.from_flat_state([(p, jax.tree.map(lambda x: x, v)) for p, v in todo]))


def from_torch_state(state_dict_or_path, preset: str | OccupancyConfig) -> nnx.State:
    """:func:`from_torch` as an ``nnx.State`` (params + batch stats): ``nnx.state(from_torch(...))``."""
    return nnx.state(from_torch(state_dict_or_path, preset))


def check_state_dict(state_dict_or_path, preset: str | OccupancyConfig) -> StateDictReport:
    """The accounting :func:`from_torch` does, as a report (nothing is raised or built beyond shapes)."""
    sd, _ = _load_sd(state_dict_or_path)
    report, _ = check_torch_state_dict(abstract_model(_as_config(preset)), sd)
    return report


# ---------------------------------------------------------------------------------------------------------------
# JAX -> torch


def to_torch(model_or_state, preset: str | OccupancyConfig | None = None, *, prefix: str = MODEL_PREFIX):
    """A model (or its ``nnx.State`` + ``preset``) -> the official state dict ``{prefix + key: np.ndarray}``.

    The key set is exactly the official ``VoxDetLiDAR`` / camera ``VoxDet`` one (with the default
    ``prefix="model."``, the keys of the Lightning checkpoint's ``state_dict``); layouts are transposed back to
    torch's, float32 parameters, statistics and frozen constants are exact copies and ``num_batches_tracked`` is
    an int64 0-d array. torch counterpart:
    ``model.state_dict()``.
    """
    if isinstance(model_or_state, nnx.Module):
        model = model_or_state
    elif isinstance(model_or_state, nnx.State):
        if preset is None:
            raise ValueError("to_torch: an nnx.State needs the preset/config it belongs to")
        abstract = abstract_model(_as_config(preset))
        try:
            nnx.update(abstract, model_or_state)
        except Exception as err:  # noqa: BLE001 - nnx raises various errors for a foreign state tree
            raise ValueError(f"to_torch: the state does not belong to this preset's model: {err}") from None
        model = abstract
        absent = [
            k
            for k, leaf in torch_key_table(model, prefix).items()
            if isinstance(leaf.variable.get_value(), jax.ShapeDtypeStruct)
        ]
        if absent:
            raise ValueError(f"to_torch: the state has no value for {len(absent)} torch keys: {', '.join(absent[:20])}")
    else:
        raise ValueError(
            f"to_torch: expected a VoxDet model (VoxDetLiDAR / VoxDetCamera) or an nnx.State, got "
            f"{type(model_or_state).__name__}"
        )
    return export_torch_state_dict(model, prefix)


# ---------------------------------------------------------------------------------------------------------------
# work directories of converted checkpoints


def save_converted(
    model,
    out: str | os.PathLike,
    *,
    preset_name: str | None = None,
    experiment=None,
    source: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``model`` as a voxdet-jax work directory, atomically (nothing is left on failure).

    Layout (the one ``voxdet_jax.train`` writes, so ``voxdet-jax evaluate/predict`` read it)::

        OUT/config.json                        ExperimentConfig (model = the converted config; loss fidelity official)
        OUT/checkpoints/latest/0/{state,data,meta}   orbax: TrainState (params + batch stats; fresh optimiser state)
        OUT/porting.json                       where the weights came from, the preset, the fidelity

    ``experiment`` (an ``ExperimentConfig``) defaults to the experiment preset of ``preset_name`` with the model
    replaced (or a default one). Returns ``OUT``.
    """
    from voxdet_jax.io_utils import atomic_directory, atomic_write_text
    from voxdet_jax.train import checkpoint as ckpt_lib
    from voxdet_jax.train.state import create_train_state

    cfg = model.config
    exp = experiment if experiment is not None else converted_experiment(cfg, preset_name)
    if exp.model != cfg:
        raise ValueError("experiment.model must be the converted model's config")
    warn_if_not_official(cfg.sampler, exp.train.loss_fidelity, where="convert")
    from voxdet_jax.train.loop import make_tx

    tx = make_tx(exp)  # only its state's structure matters here: a work directory's TrainState has one
    _, state = create_train_state(model, tx)
    porting = {
        "converted_from_torch": source,
        "preset": preset_name,
        "fidelity": {"sampler": cfg.sampler, "loss": exp.train.loss_fidelity},
        "note": f"weights of the official torch {_MODEL_NAMES[_model_kind(cfg)]}; run with the official sampler and "
        "losses",
    }
    with atomic_directory(out, overwrite=overwrite) as tmp:
        ckpt_lib.write_config(tmp, exp.to_json())
        ck = ckpt_lib.Checkpointer(tmp, keep=1)
        try:
            ck.save(0, state, {}, {"step": 0, "config": exp.name, "converted_from_torch": source})
        finally:
            ck.close()
        atomic_write_text(Path(tmp) / PORTING_FILE, json.dumps(porting, indent=2, sort_keys=True))
    return Path(out)


def load_workdir_model(workdir: str | os.PathLike, *, which: str = "latest"):
    """``(model in eval mode, ExperimentConfig, meta)`` from a converted or trained work directory.

    The model is restored abstractly from ``checkpoints/<which>`` (``best`` falls back to ``latest`` when no
    best checkpoint exists); warns (:func:`warn_if_not_official`) when a converted checkpoint is configured
    with the ``paper`` fidelity.
    """
    from voxdet_jax.train.loop import restore_from_workdir
    from voxdet_jax.train.state import merge_model

    with _cheap_tracer_errors():  # its abstract model build (nnx.eval_shape)
        run, meta, _ = restore_from_workdir(workdir, which)
    warn_if_converted_not_official(Path(workdir), run.cfg)
    return merge_model(run.defs, run.state, train=False), run.cfg, meta


def warn_if_converted_not_official(workdir: str | os.PathLike, experiment) -> bool:
    """For ``evaluate``/``predict``/``parity``: warn when ``workdir`` holds converted official weights
    (it has ``porting.json``) and ``experiment`` (its ``ExperimentConfig``) uses the ``paper`` sampler or loss.
    """
    if not (Path(workdir) / PORTING_FILE).is_file():
        return False
    return warn_if_not_official(experiment.model.sampler, experiment.train.loss_fidelity, where=str(workdir))


def warn_if_not_official(sampler: str, loss_fidelity: str, *, where: str = "") -> bool:
    """Warn (``UserWarning`` + a printed ``WARNING``) when converted weights are set to the ``paper`` fidelity.

    Official checkpoints were trained with the released (axis-scrambled) aggregation sampler and the released
    losses; the ``paper`` variants change what the weights compute. Returns True when it warned.
    """
    bad = [
        f"{n}={v!r}" for n, v in (("model.sampler", sampler), ("train.loss_fidelity", loss_fidelity)) if v != "official"
    ]
    if not bad:
        return False
    msg = (
        f"WARNING{' (' + where + ')' if where else ''}: converted official weights run with {', '.join(bad)}; they "
        "were trained with the official sampler and losses, so predictions/losses will differ from the torch model"
    )
    print(msg)
    warnings.warn(msg, UserWarning, stacklevel=2)
    return True
