"""Reading and writing torch-layout state dicts: Lightning ``.ckpt`` / ``.pt`` (torch), ``.safetensors``, ``.npz``.

The official VoxDet code trains with PyTorch Lightning: its ``.ckpt`` is a pickled dict whose ``"state_dict"``
entry maps ``"model.<module path>"`` to tensors (the Lightning module holds the detector as ``self.model``).
:func:`read_state_dict` accepts that nesting, a bare ``{key: tensor}`` dict, and the torch-free formats
``.safetensors`` and ``.npz`` (flat ``{key: array}``; or an official reference fixture, whose ``sd/<key>`` entries
are its state dict), and returns plain NumPy arrays. ``.ckpt``/``.pt`` files are
read with ``torch.load(..., weights_only=True)`` (no arbitrary unpickling) and need torch installed; the other
two formats never import torch.

:func:`write_state_dict` can carry the voxdet-jax ``ExperimentConfig`` of the weights (``convert --to-torch`` does):
in the ``.safetensors`` metadata, as a top-level ``"voxdet_jax_config"`` entry next to ``"state_dict"`` in a
``.ckpt``/``.pt``, and in a sidecar ``FILE.npz.config.json`` for ``.npz`` (which stays a pure state dict);
:func:`read_export_config` reads it back, so converting an own export needs no preset.

Every read problem (missing file, unknown suffix, truncated or corrupt archive, non-array entries) is raised as
``ValueError`` / ``FileNotFoundError`` naming the file, never as a deep library traceback.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from voxdet_jax.data.npfile import read_error
from voxdet_jax.io_utils import atomic_write_bytes

__all__ = [
    "CONFIG_ENTRY",
    "FIXTURE_PREFIX",
    "MODEL_PREFIX",
    "TORCH_SUFFIXES",
    "SUFFIXES",
    "normalize_state_dict",
    "read_export_config",
    "read_state_dict",
    "write_state_dict",
]

MODEL_PREFIX = "model."
TORCH_SUFFIXES = (".ckpt", ".pt", ".pth", ".bin")
SUFFIXES = TORCH_SUFFIXES + (".safetensors", ".npz")
# where an export carries its ExperimentConfig (JSON): safetensors metadata key / .ckpt top-level entry
CONFIG_ENTRY = "voxdet_jax_config"
# the state-dict entries of an official reference fixture (shared/fixtures/torch_official/*.npz)
FIXTURE_PREFIX = "sd/"


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".config.json")


def _to_numpy(value: Any, key: str, path: str) -> np.ndarray:
    if hasattr(value, "detach"):  # torch.Tensor
        t = value.detach().cpu()
        if str(t.dtype) == "torch.bfloat16":
            t = t.float()  # NumPy has no bfloat16; float32 holds every bfloat16 value exactly
        return t.numpy()
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, (int, float, np.generic)):
        return np.asarray(value)
    raise ValueError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor/array")


def normalize_state_dict(obj: Mapping[str, Any], *, source: str = "state_dict") -> dict[str, np.ndarray]:
    """A flat ``{torch key without 'model.': np.ndarray}`` from a loaded checkpoint object.

    Accepts the Lightning nesting ``{"state_dict": {...}, "epoch": ..., ...}`` and a bare state dict. The
    ``"model."`` prefix of the Lightning module is stripped when *every* key has it (a mix is an error naming
    the keys without it). Tensors become NumPy arrays (bfloat16 -> float32, exact).

    torch counterpart: ``torch.load(ckpt)["state_dict"]`` then removing ``"model."`` as the official
    ``tools/test.py`` does when loading into the detector.
    """
    if not isinstance(obj, Mapping):
        raise ValueError(f"{source}: expected a dict of tensors (or a Lightning checkpoint), got {type(obj).__name__}")
    if "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        obj = obj["state_dict"]
    bad = [k for k in obj if not isinstance(k, str)]
    if bad:
        raise ValueError(f"{source}: state_dict keys must be strings, got {bad[:5]}")
    if not obj:
        raise ValueError(f"{source}: the state_dict is empty")
    sd = {k: _to_numpy(v, k, source) for k, v in obj.items()}
    with_prefix = [k for k in sd if k.startswith(MODEL_PREFIX)]
    if with_prefix and len(with_prefix) != len(sd):
        without = sorted(k for k in sd if not k.startswith(MODEL_PREFIX))
        raise ValueError(
            f"{source}: {len(with_prefix)} keys start with {MODEL_PREFIX!r} but {len(without)} do not: "
            + ", ".join(without[:20])
            + (" ..." if len(without) > 20 else "")
        )
    if with_prefix:
        sd = {k[len(MODEL_PREFIX) :]: v for k, v in sd.items()}
    return sd


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a torch-layout state dict from ``path`` -> ``{key without 'model.': np.ndarray}``.

    Formats by suffix: ``.ckpt``/``.pt``/``.pth``/``.bin`` via ``torch.load(path, map_location="cpu",
    weights_only=True)`` (needs torch), ``.safetensors`` via ``safetensors.numpy.load_file``, ``.npz`` via
    ``np.load(allow_pickle=False)``. Lightning nesting and the ``model.`` prefix are handled by
    :func:`normalize_state_dict`. Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for an
    unknown suffix or an unreadable (truncated, corrupt, pickled-object) file.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {src!r} not found")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"checkpoint {src!r}: unknown format {suffix!r}; expected one of {', '.join(SUFFIXES)}")
    if suffix in TORCH_SUFFIXES:
        try:
            import torch
        except ImportError:
            raise ValueError(
                f"checkpoint {src!r}: reading {suffix} files needs torch (pip install torch); or convert it to "
                ".safetensors/.npz where torch is available"
            ) from None
        try:
            obj = torch.load(src, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 - torch raises RuntimeError/UnpicklingError/EOFError/...
            raise _torch_load_error(src, err) from None
    elif suffix == ".safetensors":
        from safetensors.numpy import load_file

        try:
            obj = load_file(src)
        except Exception as err:  # noqa: BLE001 - SafetensorError is not importable in every version
            raise ValueError(
                f"checkpoint {src!r} is not a readable safetensors file (truncated or corrupt?): {err}"
            ) from None
    else:
        try:
            with np.load(src, allow_pickle=False) as f:
                names = f.files
                if "meta_json" in names and any(k.startswith(FIXTURE_PREFIX) for k in names):
                    names = [k for k in names if k.startswith(FIXTURE_PREFIX)]  # a reference fixture: its sd/*
                obj = {k.removeprefix(FIXTURE_PREFIX): f[k] for k in names}
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
            raise read_error(src, err, "checkpoint") from None
    return normalize_state_dict(obj, source=src)


def _torch_load_error(src: str, err: Exception) -> ValueError:
    """One line for a failed ``torch.load(weights_only=True)``: a refused pickle (the file holds code or objects
    other than tensors and plain containers) is said to be refused for safety, anything else unreadable."""
    import pickle

    text = str(err)
    if isinstance(err, pickle.UnpicklingError) or "Weights only load failed" in text:
        detail = [ln.strip() for ln in text.splitlines() if "GLOBAL" in ln or "Unsupported" in ln]
        what = f" ({detail[0]})" if detail else ""
        return ValueError(
            f"checkpoint {src!r} holds Python code or objects besides tensors, which torch.load(weights_only=True) "
            f"refuses for safety: loading them could run code{what}; only plain state dicts are read"
        )
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return ValueError(f"checkpoint {src!r} cannot be read by torch.load (truncated or corrupt?): {first}")


def read_export_config(path: str | os.PathLike) -> dict | None:
    """The ``ExperimentConfig`` dict an export of :func:`write_state_dict` carries, or ``None`` (e.g. an official
    checkpoint). ``.safetensors`` and ``.npz`` are read without loading the tensors."""
    import json

    path = Path(path)
    suffix = path.suffix.lower()
    text = None
    if suffix == ".safetensors":
        import struct

        try:
            with open(path, "rb") as f:
                (n,) = struct.unpack("<Q", f.read(8))
                header = json.loads(f.read(n))
        except (OSError, struct.error, ValueError):
            return None
        text = (header.get("__metadata__") or {}).get(CONFIG_ENTRY)
    elif suffix == ".npz":
        side = _sidecar(path)
        text = side.read_text() if side.is_file() else None
    elif suffix in TORCH_SUFFIXES:
        try:
            import torch

            obj = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - unreadable here means no config; read_state_dict reports the file
            return None
        text = obj.get(CONFIG_ENTRY) if isinstance(obj, Mapping) else None
    if not text:
        return None
    try:
        cfg = json.loads(text)
    except json.JSONDecodeError:
        return None
    return cfg if isinstance(cfg, dict) else None


def write_state_dict(
    state_dict: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    *,
    prefix: str = MODEL_PREFIX,
    config_json: str | None = None,
) -> Path:
    """Write ``state_dict`` (keys without ``prefix``) atomically; the format follows the suffix of ``path``.

    * ``.ckpt``/``.pt``/``.pth``/``.bin``: ``torch.save({"state_dict": {prefix + k: tensor}})`` -- the Lightning
      layout the official code loads (``torch.load(f)["state_dict"]``); needs torch.
    * ``.safetensors``: ``{prefix + k: array}`` (``safetensors.numpy.save``).
    * ``.npz``: ``{prefix + k: array}`` (``np.savez``, no pickle).

    Integer arrays keep their dtype (BatchNorm ``num_batches_tracked`` is int64 as in torch). ``config_json``
    (an ``ExperimentConfig`` as JSON) is stored with the weights (see the module docstring); the state dict
    itself is the same with or without it.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"--out {str(path)!r}: unknown format {suffix!r}; expected one of {', '.join(SUFFIXES)}")
    flat = {prefix + k: np.array(v, order="C") for k, v in state_dict.items()}  # keeps 0-d arrays 0-d
    buf = io.BytesIO()
    if suffix in TORCH_SUFFIXES:
        try:
            import torch
        except ImportError:
            raise ValueError(f"writing {suffix} needs torch; use a .safetensors or .npz output instead") from None
        obj = {"state_dict": {k: torch.from_numpy(np.array(v)) for k, v in flat.items()}}
        if config_json is not None:
            obj[CONFIG_ENTRY] = config_json
        torch.save(obj, buf)
        data = buf.getvalue()
    elif suffix == ".safetensors":
        from safetensors.numpy import save

        data = save(flat, metadata=None if config_json is None else {CONFIG_ENTRY: config_json})
    else:
        np.savez(buf, **flat)
        data = buf.getvalue()
        if config_json is not None:
            from voxdet_jax.io_utils import atomic_write_text

            atomic_write_text(_sidecar(path), config_json)
    return atomic_write_bytes(path, data)
