"""Non-strict initialisation of a model from another checkpoint: the camera VoxDet from its depth pretraining.

The released camera recipe (spec ``official_voxdet.md`` §7, "Initialisation and pretraining"): the camera model
starts from a depth-pretraining checkpoint (``configs/depth_pretrain.py``, ``CGFormerSegDepth``; preset
``depth_pretrain`` here) through ``load_from``, which the official ``pl_model`` applies with mmcv's
``load_checkpoint(self.model, config['load_from'], map_location='cpu')`` (``strict=False``): every key present in
both with the same shape is copied -- ``img_backbone``, ``img_neck``, ``depth_net`` parameters and BatchNorm
statistics --, the camera model's other modules keep their initialisation, and the checkpoint's ``plugin_head`` is
ignored. :func:`init_from` does that for a state of any voxdet-jax model from

* a voxdet-jax work directory (``WORKDIR/config.json`` + orbax checkpoints, e.g. of a ``depth_pretrain`` run):
  its ``params`` and ``batch_stats`` are matched by NNX path (the module trees share the official names);
* an official torch checkpoint (``.ckpt``/``.pth``/``.pt``/``.bin``, or ``.safetensors``/``.npz``): its
  ``state_dict`` with or without the Lightning ``model.`` prefix (``organize_ckpt.py`` strips it), converted with
  the target model's own torch key table (:func:`voxdet_jax.porting.torch_state.check_torch_state_dict`), so the
  layouts are transposed as in :func:`voxdet_jax.porting.convert.from_torch`.

It lives in ``porting/`` (it converts torch state dicts and reads work directories, so it sits above ``train/``):
a training entry point applies it to a fresh train state with :func:`init_train_state` before the first step.

Difference from mmcv, deliberate: a key present in both with a different shape is an error naming it (mmcv warns
and skips it), since it means the two models' front ends were configured differently.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.configs import ExperimentConfig
from voxdet_jax.porting.checkpoints import SUFFIXES, normalize_state_dict, read_state_dict
from voxdet_jax.porting.torch_state import check_torch_state_dict, torch_key_table
from voxdet_jax.train import checkpoint as ckpt_lib
from voxdet_jax.train.workdir import CONFIG_FILE

__all__ = ["InitReport", "init_from", "init_train_state", "read_source"]


@dataclass(frozen=True)
class InitReport:
    """What :func:`init_from` did, key by key (NNX paths ``img_backbone.conv1.0.weight``; torch keys for the
    unexpected entries of a torch checkpoint).

    ``loaded``: in both, copied; ``missing``: in the target only, left as they were (their init);
    ``unexpected``: in the source only, ignored (e.g. the pretraining's ``plugin_head``; also the source's batch
    statistics when the target holds only parameters -- pass both to load both).
    """

    source: str
    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]

    def by_module(self, which: str) -> dict[str, int]:
        """Counts of ``loaded`` / ``missing`` / ``unexpected`` keys per top-level module, e.g. ``{"img_backbone":
        321}``."""
        out: dict[str, int] = {}
        for key in getattr(self, which):
            top = key.split(".", 1)[0]
            out[top] = out.get(top, 0) + 1
        return dict(sorted(out.items()))

    def summary(self) -> str:
        """One line per category: the count and the modules it covers."""

        def line(which: str) -> str:
            mods = ", ".join(f"{m} {n}" for m, n in self.by_module(which).items())
            return f"  {which}: {len(getattr(self, which))}" + (f" ({mods})" if mods else "")

        return "\n".join([f"init_from {self.source}:", line("loaded"), line("missing"), line("unexpected")])


def _path_str(path) -> str:
    return ".".join(str(p) for p in path)


def _value(v):
    return v.get_value() if isinstance(v, nnx.Variable) else v


def _is_abstract(x) -> bool:
    return isinstance(x, jax.ShapeDtypeStruct)


def _flat(state) -> dict[str, object]:
    """``{dotted NNX path: leaf}`` of an ``nnx.State`` (its leaves: Variables or arrays)."""
    if not isinstance(state, nnx.State):
        raise ValueError(f"init_from: expected an nnx.State (e.g. TrainState.params), got {type(state).__name__}")
    return {_path_str(p): v for p, v in nnx.to_flat_state(state)}


# ---------------------------------------------------------------------------------------------------------------
# sources


def _read_workdir(workdir: Path, which: str) -> dict[str, np.ndarray]:
    """``{NNX path: array}`` of the params and batch stats of a voxdet-jax work directory's checkpoint."""
    from voxdet_jax.models import build_model
    from voxdet_jax.porting.convert import _cheap_tracer_errors
    from voxdet_jax.train.loop import make_tx
    from voxdet_jax.train.state import create_train_state

    cfg = ExperimentConfig.from_dict(ckpt_lib.read_config(workdir))
    with _cheap_tracer_errors():  # its abstract model build (nnx.eval_shape)
        abstract = nnx.eval_shape(lambda: build_model(cfg.model, seed=cfg.train.seed))
    _, state = create_train_state(abstract, make_tx(cfg), abstract=True)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = ckpt_lib.abstract_like(state, jax.tree.map(lambda _: device, state))
    ckpt = ckpt_lib.Checkpointer(workdir, keep=cfg.train.keep_checkpoints, read_only=True)
    try:
        if which == "best" and ckpt.best_step() is None:
            which = "latest"
        restored, _, _ = ckpt.restore(target, which=which)
    finally:
        ckpt.close()
    out = {}
    for part in (restored.params, restored.batch_stats):
        out.update({k: np.asarray(_value(v)) for k, v in _flat(part).items()})
    return out


def read_source(source, *, which: str = "latest") -> tuple[str, dict[str, np.ndarray] | dict]:
    """``(kind, entries)`` of an :func:`init_from` source: ``("workdir", {NNX path: array})`` or ``("torch",
    {torch key without 'model.': array})``.

    ``source``: a work directory (``config.json`` inside), a checkpoint file (suffix one of
    :data:`voxdet_jax.porting.checkpoints.SUFFIXES`) or an already loaded torch state dict (a mapping, Lightning
    nesting and ``model.`` prefix allowed). ``which``: the work directory's ``latest`` or ``best`` checkpoint.
    ``FileNotFoundError`` / ``ValueError`` naming the path otherwise.
    """
    if isinstance(source, Mapping):
        return "torch", normalize_state_dict(source, source="init_from state_dict")
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(
            f"init_from: source must be a work directory, a checkpoint file or a state dict, got {type(source).__name__}"
        )
    path = Path(source)
    if path.is_dir():
        if not (path / CONFIG_FILE).is_file():
            raise FileNotFoundError(
                f"init_from: {str(path)!r} is a directory without {CONFIG_FILE} (not a work directory)"
            )
        return "workdir", _read_workdir(path, which)
    if not path.exists():
        raise FileNotFoundError(f"init_from: {str(path)!r} not found (expected a work directory or a checkpoint file)")
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"init_from: {str(path)!r}: unknown checkpoint format; expected one of {', '.join(SUFFIXES)}")
    return "torch", read_state_dict(path)


def _torch_to_paths(config, state_dict: dict) -> tuple[dict[str, np.ndarray], list[str]]:
    """Convert a torch state dict with the key table of ``config``'s model: ``({NNX path: array}, unexpected torch
    keys)``; a key of the table with another shape (or dtype kind) is an error naming it."""
    from voxdet_jax.porting.convert import abstract_model

    model = abstract_model(config)
    report, updates = check_torch_state_dict(model, state_dict, strict=False)
    if report.mismatched:
        raise _mismatch_error(list(report.mismatched))
    table = torch_key_table(model)
    unexpected = sorted(set(state_dict) - set(table))
    for key, value in updates.items():
        table[key].variable.set_value(value)
    loaded = {}
    for path, v in nnx.to_flat_state(nnx.state(model)):
        value = _value(v)
        if not _is_abstract(value):
            loaded[_path_str(path)] = value
    return loaded, unexpected


def _mismatch_error(lines: list[str], limit: int = 20) -> ValueError:
    """One error for every key in both with different shapes (``"key: ..."`` lines): counts per module, then the
    first ``limit`` keys."""
    per_module: dict[str, int] = {}
    for line in lines:
        top = line.split(".", 1)[0]
        per_module[top] = per_module.get(top, 0) + 1
    modules = ", ".join(f"{m} ({n})" for m, n in sorted(per_module.items()))
    more = f"; ... and {len(lines) - limit} more" if len(lines) > limit else ""
    return ValueError(
        f"init_from: {len(lines)} keys are in both with different shapes (the two models are configured "
        f"differently), in {modules}: " + "; ".join(lines[:limit]) + more
    )


# ---------------------------------------------------------------------------------------------------------------
# the merge


def _merge_one(state: nnx.State, entries: dict, loaded: list, missing: list, mismatched: list) -> nnx.State:
    out = []
    for path, v in nnx.to_flat_state(state):
        key = _path_str(path)
        old = _value(v)
        if key not in entries:
            missing.append(key)
            out.append((path, v))
            continue
        new = entries[key]
        if tuple(np.shape(new)) != tuple(old.shape):
            mismatched.append(f"{key}: target {tuple(old.shape)}, source {tuple(np.shape(new))}")
            out.append((path, v))
            continue
        new = jnp.asarray(new, dtype=old.dtype)
        sharding = getattr(old, "sharding", None)
        if sharding is not None and not _is_abstract(old):
            new = jax.device_put(new, sharding)
        loaded.append(key)
        out.append((path, v.replace(new) if isinstance(v, nnx.Variable) else new))
    return nnx.from_flat_state(out)


def init_from(target, source, *, config=None, which: str = "latest", verbose: bool = True):
    """Load ``source`` non-strictly into ``target``: ``(new_target, report)``.

    Args:
      target: the state to initialise, an ``nnx.State`` of a voxdet-jax model (e.g. ``TrainState.params``,
        ``nnx.state(model, nnx.Param, nnx.BatchStat)``) or a tuple / list of them (e.g. ``(state.params,
        state.batch_stats)``: the BatchNorm statistics load too); leaves may be on a mesh (each loaded array is
        put on the sharding of the leaf it replaces).
      source: a voxdet-jax work directory (e.g. a ``depth_pretrain`` run), an official torch checkpoint file or
        an already loaded state dict (see :func:`read_source`).
      config: the model config of ``target`` (e.g. ``cfg.model`` of a ``voxdet_c_*`` preset); needed for a torch
        source, whose keys are converted with that model's torch key table.
      which: ``"latest"`` or ``"best"`` checkpoint of a work directory.
      verbose: print :meth:`InitReport.summary`.

    Returns ``target`` with every leaf present in both (same NNX path; for torch, the same torch key) replaced by
    the source's value (cast to the leaf's dtype), the others unchanged, and the :class:`InitReport`. A key in
    both with different shapes raises ``ValueError`` naming every such key (nothing is returned). torch
    counterpart: mmcv ``load_checkpoint(model, path, strict=False)`` (spec §7).
    """
    many = isinstance(target, (tuple, list))
    states: Sequence = tuple(target) if many else (target,)
    for s in states:
        _flat(s)  # type check, naming the argument
    kind, entries = read_source(source, which=which)
    torch_only: list[str] = []
    if kind == "torch":
        if config is None:
            raise ValueError(
                "init_from: a torch checkpoint needs config= (the target model's config) for its key table"
            )
        entries, torch_only = _torch_to_paths(config, entries)
    loaded: list[str] = []
    missing: list[str] = []
    mismatched: list[str] = []
    merged = [_merge_one(s, entries, loaded, missing, mismatched) for s in states]
    if mismatched:
        raise _mismatch_error(mismatched)
    seen = set(loaded) | set(missing)
    unexpected = sorted(k for k in entries if k not in seen) + (sorted(torch_only) if kind == "torch" else [])
    report = InitReport(str(source) if not isinstance(source, Mapping) else "state_dict", tuple(loaded),
                        tuple(missing), tuple(unexpected))  # fmt: skip
    if verbose:
        print(report.summary())
    new = type(target)(merged) if many else merged[0]
    return new, report


def init_train_state(state, source, *, config, which: str = "latest", verbose: bool = True):
    """:func:`init_from` on a :class:`~voxdet_jax.train.state.TrainState`: ``(state with params and batch_stats
    initialised from source, report)``; the step, the optimiser state (fresh moments, as the released recipe's new
    optimiser) and the other state are kept. ``config``: the state's model config (``cfg.model``)."""
    (params, batch_stats), report = init_from(
        (state.params, state.batch_stats), source, config=config, which=which, verbose=verbose
    )
    return state.replace(params=params, batch_stats=batch_stats), report
