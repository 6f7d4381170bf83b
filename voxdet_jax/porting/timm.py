"""Import timm's ``resnet50d.a1_in1k`` ImageNet weights (as timm publishes them) into the image backbone.

The released camera model starts from these weights (spec §2.2 / §10.14: ``CustomResNet`` calls
``timm.create_model("resnet50d.a1_in1k", pretrained=True, drop_path_rate=0.5)``). timm publishes them as the
Hugging Face hub file ``model.safetensors`` (``timm/resnet50d.a1_in1k``) and, earlier, as a GitHub-release ``.pth``
(a plain ``{key: tensor}`` state dict). Both hold timm's own key names; the official ``CustomResNet`` re-homes the
modules (``mmdet3d_plugin/models/backbones/CustomResNet.py``), so the key map is:

* ``conv1.{0,1,3,4,6}.*`` -> ``conv1.{0,1,3,4,6}.*`` (the deep stem, unchanged);
* ``bn1.*`` -> ``norm1.*``;
* ``layer{k}.{b}.*`` (k = 1..4) -> ``res_layers.{k-1}.{b}.*`` (blocks and ``downsample.{1,2}`` unchanged);
* ``fc.weight``, ``fc.bias`` -> dropped (the ImageNet classifier; ``CustomResNet`` deletes it).

timm key names from ``timm/models/resnet.py`` (``ResNet``: ``conv1``, ``bn1``, ``layer1..4``, ``fc``); the
official ones are those of :class:`~voxdet_jax.nn.image_backbone.CustomResNet`.

Accounting is strict: every key of the file is either mapped onto exactly one backbone variable or one of the
dropped classifier keys, every backbone variable is filled, every shape is checked against the backbone's
widths; anything else raises one ``ValueError`` naming the file and listing the problems in timm's key names.
The one tolerated gap is a BatchNorm ``num_batches_tracked`` the file lacks (exports that drop the buffers'
counters): it is filled with 0, as torch's ``_NormBase._load_from_state_dict`` does for a state dict without
version metadata (e.g. read from ``.safetensors``: it keeps a fresh model's 0), and listed in
:attr:`TimmImport.filled`. ``num_batches_tracked`` never changes the numbers (torch uses it only when
``momentum=None``).

Reading: ``.safetensors`` through the ``safetensors`` package's NumPy API (a core dependency, no torch needed);
``.pth``/``.pt``/``.bin`` through ``torch.load(weights_only=True)``, which needs torch (a clear error otherwise);
``.npz`` as a flat state dict. The readers and their error messages are those of
:func:`voxdet_jax.porting.checkpoints.read_state_dict`; a ``"module."`` prefix on every key (a DDP-wrapped
export, which timm's ``clean_state_dict`` also strips) is removed.

Nothing here downloads anything: pass the path of a file you have (e.g. from the timm hub cache).
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from flax import nnx

from voxdet_jax.nn.image_backbone import CustomResNet
from voxdet_jax.porting.checkpoints import normalize_state_dict, read_state_dict
from voxdet_jax.porting.torch_state import (
    StateDictReport,
    check_torch_state_dict,
    load_torch_state_dict,
    torch_key_table,
)

__all__ = [
    "DROPPED_PREFIXES",
    "TIMM_ARCH",
    "TimmImport",
    "convert_timm_state_dict",
    "load_timm_into",
    "load_timm_resnet50d",
    "official_to_timm_key",
    "timm_to_official_key",
]

TIMM_ARCH = "resnet50d.a1_in1k"
DROPPED_PREFIXES = ("fc.",)
"""timm keys that are not part of the backbone: the ImageNet classifier (``CustomResNet`` keeps no head)."""

_TIMM_LAYER = re.compile(r"^layer([1-4])\.(.+)$")
_OFFICIAL_LAYER = re.compile(r"^res_layers\.([0-3])\.(.+)$")
_DDP_PREFIX = "module."


def timm_to_official_key(key: str) -> str | None:
    """The official ``CustomResNet`` key of a timm resnet key; ``None`` for a dropped classifier key (``fc.*``).

    Keys of no timm resnet (e.g. ``head.weight``) are returned unchanged, so that strict accounting reports them
    as unexpected under their own name. ``"layer2.0.downsample.1.weight"`` -> ``"res_layers.1.0.downsample.1.weight"``.
    """
    if key.startswith(DROPPED_PREFIXES):
        return None
    if key.startswith("bn1."):
        return "norm1." + key[len("bn1.") :]
    m = _TIMM_LAYER.match(key)
    if m:
        return f"res_layers.{int(m.group(1)) - 1}.{m.group(2)}"
    return key


def official_to_timm_key(key: str) -> str:
    """The inverse of :func:`timm_to_official_key` on backbone keys (``norm1.*`` -> ``bn1.*``, ...)."""
    if key.startswith("norm1."):
        return "bn1." + key[len("norm1.") :]
    m = _OFFICIAL_LAYER.match(key)
    if m:
        return f"layer{int(m.group(1)) + 1}.{m.group(2)}"
    return key


@dataclass(frozen=True)
class TimmImport:
    """The result of importing a timm state dict.

    Attributes:
      state_dict: official-keyed (``prefix`` + ``CustomResNet`` key), torch-layout NumPy arrays: float32
        parameters and running statistics, int64 ``num_batches_tracked``; loads strictly into
        :class:`~voxdet_jax.nn.image_backbone.CustomResNet` with
        :func:`~voxdet_jax.porting.torch_state.load_torch_state_dict`.
      dropped: the timm keys not imported (``fc.weight``, ``fc.bias``).
      filled: official keys absent from the file and filled (``num_batches_tracked`` = 0).
    """

    state_dict: dict[str, np.ndarray]
    dropped: tuple[str, ...]
    filled: tuple[str, ...]

    def summary(self) -> str:
        """One line: how many tensors were imported, dropped and filled."""
        out = f"imported {len(self.state_dict)} tensors from timm {TIMM_ARCH}"
        if self.dropped:
            out += f"; dropped {len(self.dropped)} classifier keys ({', '.join(self.dropped)})"
        if self.filled:
            out += f"; {len(self.filled)} BatchNorm num_batches_tracked absent from the file, set to 0"
        return out


@functools.cache
def _released_backbone() -> CustomResNet:
    """The released-width backbone, shapes only (read, never modified: its key table and shapes)."""
    return nnx.eval_shape(lambda: CustomResNet(rngs=nnx.Rngs(0)))


def _widths(module: CustomResNet) -> str:
    stem = module.conv1[0].out_channels
    chans = tuple(stage[0].conv1.out_channels for stage in module.res_layers)
    blocks = tuple(stage.num_layers for stage in module.res_layers)
    return f"CustomResNet(stem_width={stem}, channels={chans}, layers={blocks})"


def _timm_names(report: StateDictReport) -> StateDictReport:
    """The report with official keys written back as the timm keys a user sees in the file."""
    name = official_to_timm_key

    mismatched = tuple(name(line.split(": ", 1)[0]) + ": " + line.split(": ", 1)[1] for line in report.mismatched)
    return StateDictReport(
        tuple(name(k) for k in report.missing), tuple(name(k) for k in report.unexpected), mismatched
    )


def convert_timm_state_dict(
    timm_state_dict: Mapping[str, Any],
    module: CustomResNet | None = None,
    *,
    prefix: str = "",
    source: str = "timm state_dict",
) -> TimmImport:
    """Map a timm ``resnet50d`` state dict onto the official ``CustomResNet`` keys, with strict accounting.

    Args:
      timm_state_dict: ``{timm key: tensor/array}`` (a loaded ``model.safetensors`` / ``.pth``; a
        ``{"state_dict": ...}`` wrapper and a ``"module."`` prefix on every key are accepted).
      module: the backbone whose keys and shapes the weights must fit (also an ``nnx.eval_shape`` one); default
        the released widths (stem 32, channels ``(64, 128, 256, 512)``, layers ``(3, 4, 6, 3)``).
      prefix: prepended to every returned key (e.g. ``"img_backbone."`` for the whole camera detector).
      source: how errors name the input (the file path).

    Returns a :class:`TimmImport`. Raises ``ValueError`` naming ``source`` and listing, in timm's key names, every
    missing key, unexpected key and shape/dtype mismatch at once.
    """
    module = _released_backbone() if module is None else module
    sd = normalize_state_dict(timm_state_dict, source=source)
    if all(k.startswith(_DDP_PREFIX) for k in sd):
        sd = {k[len(_DDP_PREFIX) :]: v for k, v in sd.items()}
    mapped, dropped = {}, []
    for key, value in sd.items():
        official = timm_to_official_key(key)
        if official is None:
            dropped.append(key)
        else:
            mapped[official] = value
    table = torch_key_table(module)
    filled = sorted(k for k in table if k.endswith(".num_batches_tracked") and k not in mapped)
    for k in filled:
        mapped[k] = np.zeros((), np.int64)
    report, _ = check_torch_state_dict(module, mapped)
    if not report.ok:
        message = " ".join(line.strip() for line in _timm_names(report).message().splitlines())  # one line
        raise ValueError(f"{source}: not timm {TIMM_ARCH} weights for {_widths(module)}: {message}")
    out = {}
    for key in table:
        value = np.asarray(mapped[key])
        value = value.astype(np.int64) if key.endswith(".num_batches_tracked") else value.astype(np.float32)
        out[prefix + key] = value
    return TimmImport(out, tuple(sorted(dropped)), tuple(prefix + k for k in filled))


def load_timm_resnet50d(
    path: str | os.PathLike, module: CustomResNet | None = None, *, prefix: str = ""
) -> dict[str, np.ndarray]:
    """Read timm ``resnet50d.a1_in1k`` weights from ``path`` -> official-keyed torch-layout arrays.

    ``path``: ``model.safetensors`` (timm's hub file) or a ``.pth``/``.pt``/``.bin`` (needs torch) or ``.npz``
    state dict. ``module``/``prefix`` as in :func:`convert_timm_state_dict` (default: the released widths, no
    prefix). The result loads into the backbone with
    :func:`~voxdet_jax.porting.torch_state.load_torch_state_dict` (``prefix`` given there too) or can be merged
    into a whole-detector state dict with ``prefix="img_backbone."``. ``FileNotFoundError`` / ``ValueError``
    name the file.
    """
    return convert_timm_state_dict(read_state_dict(path), module, prefix=prefix, source=str(path)).state_dict


def load_timm_into(module: CustomResNet, path: str | os.PathLike) -> TimmImport:
    """Fill ``module`` (a :class:`~voxdet_jax.nn.image_backbone.CustomResNet`, possibly ``nnx.eval_shape``-abstract)
    in place with the timm weights at ``path``; returns the :class:`TimmImport` (what was dropped and filled).

    Nothing is modified when the file does not fit (the ``ValueError`` lists why). torch counterpart:
    ``timm.create_model("resnet50d.a1_in1k", pretrained=True)`` then the official re-homing of its modules.
    """
    if not isinstance(module, CustomResNet):
        raise ValueError(f"module must be a CustomResNet, got {type(module).__name__}")
    result = convert_timm_state_dict(read_state_dict(path), module, source=str(path))
    load_torch_state_dict(module, result.state_dict)
    return result
