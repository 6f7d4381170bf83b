"""torch state_dict <-> NNX module parameters, by walking the module tree.

voxdet-jax modules carry the attribute names of the official torch module tree, and every parameter-owning
layer in :mod:`voxdet_jax.nn.layers` declares in ``TORCH_LAYOUT`` its torch leaf names and layout transforms.
The torch key of a leaf is therefore ``prefix + ".".join(module path) + "." + leaf name``; this module builds
that table and uses it in both directions with strict accounting: every torch key consumed exactly once, every
NNX parameter filled, and everything missing, unexpected or mis-shaped reported at once.

torch counterpart: ``module.load_state_dict(sd, strict=True)`` / ``module.state_dict()``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import nnx


@dataclass(frozen=True)
class TorchLeaf:
    """One torch state_dict entry and where it lives in the NNX module."""

    key: str
    module: Any
    attr: str
    from_torch: Any
    to_torch: Any

    @property
    def variable(self):
        return getattr(self.module, self.attr)


def _path_str(path) -> str:
    return ".".join(str(p) for p in path)


def torch_key_table(module: nnx.Module, prefix: str = "") -> dict[str, TorchLeaf]:
    """Map every torch state_dict key of ``module`` to the NNX variable that holds it.

    ``prefix`` is prepended verbatim (e.g. ``"model.pts_bbox_head."``). Layers without ``TORCH_LAYOUT`` own no
    torch parameters; a ``None`` attribute (a conv without bias) has no key, as in torch.
    """
    table: dict[str, TorchLeaf] = {}
    for path, node in nnx.iter_graph(module):
        layout = getattr(type(node), "TORCH_LAYOUT", None)
        if not isinstance(node, nnx.Module) or layout is None:
            continue
        base = _path_str(path)
        for leaf, (attr, from_t, to_t) in layout.items():
            if getattr(node, attr, None) is None:
                continue
            key = prefix + (f"{base}.{leaf}" if base else leaf)
            if key in table:
                raise ValueError(f"two NNX variables map to the torch key {key!r}")
            table[key] = TorchLeaf(key, node, attr, from_t, to_t)
    return table


def load_torch_state_dict(
    module: nnx.Module,
    state_dict: Mapping[str, Any],
    prefix: str = "",
    *,
    strict: bool = True,
    ignore_unexpected: tuple[str, ...] = (),
) -> None:
    """Fill ``module`` in place from a torch-layout ``state_dict`` (NumPy arrays or tensors).

    Only keys starting with ``prefix`` are considered. With ``strict`` every such key must be consumed and every
    NNX parameter filled; otherwise a ``ValueError`` lists all missing keys, unexpected keys and shape
    mismatches at once (nothing is modified in that case). Keys starting with an entry of
    ``ignore_unexpected`` (after the prefix) are skipped.
    """
    table = torch_key_table(module, prefix)
    given = {k: v for k, v in state_dict.items() if k.startswith(prefix)}
    missing = sorted(set(table) - set(given))
    unexpected = sorted(
        k for k in set(given) - set(table) if not any(k[len(prefix) :].startswith(s) for s in ignore_unexpected)
    )
    updates, mismatched = {}, []
    for key, leaf in table.items():
        if key not in given:
            continue
        value = np.asarray(_to_numpy(given[key]))
        converted = leaf.from_torch(value)
        current = leaf.variable[...]
        if tuple(converted.shape) != tuple(current.shape):
            expected = tuple(leaf.to_torch(np.zeros(current.shape, np.float32)).shape)
            mismatched.append(f"{key}: expected torch shape {expected}, got {tuple(value.shape)}")
            continue
        updates[key] = jnp.asarray(converted, dtype=current.dtype)
    problems = []
    if missing and strict:
        problems.append(f"missing keys ({len(missing)}): " + ", ".join(missing))
    if unexpected and strict:
        problems.append(f"unexpected keys ({len(unexpected)}): " + ", ".join(unexpected))
    if mismatched:
        problems.append(f"shape mismatches ({len(mismatched)}): " + "; ".join(mismatched))
    if problems:
        raise ValueError("state_dict does not match the model:\n  " + "\n  ".join(problems))
    for key, value in updates.items():
        table[key].variable[...] = value


def export_torch_state_dict(module: nnx.Module, prefix: str = "") -> dict[str, np.ndarray]:
    """The torch-layout state_dict of ``module`` as NumPy arrays (exact copies, layouts transposed back)."""
    out = {}
    for key, leaf in torch_key_table(module, prefix).items():
        value = np.asarray(leaf.variable[...])
        if leaf.attr == "num_batches_tracked":
            value = value.astype(np.int64)
        out[key] = np.ascontiguousarray(leaf.to_torch(value))
    return out


def state_dict_from_fixture(fixture: Mapping[str, np.ndarray], sd_prefix: str = "sd/") -> dict[str, np.ndarray]:
    """The ``sd/<key>`` entries of an official fixture ``.npz`` as a plain state_dict."""
    return {k[len(sd_prefix) :]: v for k, v in fixture.items() if k.startswith(sd_prefix)}


def grads_from_fixture(fixture: Mapping[str, np.ndarray], prefix: str = "gsd/") -> dict[str, np.ndarray]:
    """The ``gsd/<key>`` parameter gradients of an official fixture as a torch-keyed dict."""
    return state_dict_from_fixture(fixture, prefix)


def grads_to_torch(module: nnx.Module, grads: nnx.State, prefix: str = "") -> dict[str, np.ndarray]:
    """Convert an ``nnx.State`` of gradients (same tree as ``nnx.state(module, nnx.Param)``) to torch keys/layouts."""
    flat = {tuple(path): v for path, v in nnx.to_flat_state(grads)}
    out = {}
    for path, node in nnx.iter_graph(module):
        layout = getattr(type(node), "TORCH_LAYOUT", None)
        if not isinstance(node, nnx.Module) or layout is None:
            continue
        base = _path_str(path)
        for leaf, (attr, _from_t, to_t) in layout.items():
            g = flat.get(tuple(path) + (attr,))
            if g is None:
                continue
            val = g.get_value() if hasattr(g, "get_value") else g
            key = prefix + (f"{base}.{leaf}" if base else leaf)
            out[key] = np.ascontiguousarray(to_t(np.asarray(val)))
    return out


def _to_numpy(value):
    if hasattr(value, "detach"):  # a torch tensor
        return value.detach().cpu().numpy()
    return value
