"""torch state_dict <-> NNX module parameters, by walking the module tree.

voxdet-jax modules carry the attribute names of the official torch module tree, and every parameter-owning
layer in :mod:`voxdet_jax.nn.layers` declares in ``TORCH_LAYOUT`` its torch leaf names and layout names
(transforms in :mod:`voxdet_jax.porting.layouts`).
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

from voxdet_jax.porting.layouts import layout_transforms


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
        for leaf, (attr, layout_name) in layout.items():
            if getattr(node, attr, None) is None:
                continue
            from_t, to_t = layout_transforms(layout_name)
            key = prefix + (f"{base}.{leaf}" if base else leaf)
            if key in table:
                raise ValueError(f"two NNX variables map to the torch key {key!r}")
            table[key] = TorchLeaf(key, node, attr, from_t, to_t)
    return table


@dataclass(frozen=True)
class StateDictReport:
    """What does not match between a torch state_dict and a module: missing, unexpected, mis-shaped/typed keys.

    ``mismatched`` holds one ``"key: expected ..., got ..."`` line per key. :meth:`message` lists every key when
    there are at most ``limit`` in a category, else groups them by module path with counts (e.g. a checkpoint
    of another model), so the message stays readable but still says exactly what is wrong.
    """

    missing: tuple[str, ...] = ()
    unexpected: tuple[str, ...] = ()
    mismatched: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def message(self, limit: int = 40) -> str:
        """A readable summary: ``"state_dict matches the model"`` or every problem (grouped beyond ``limit``)."""
        if self.ok:
            return "state_dict matches the model"
        problems = []
        if self.missing:
            problems.append(f"missing keys ({len(self.missing)}): " + _format_keys(self.missing, limit))
        if self.unexpected:
            problems.append(f"unexpected keys ({len(self.unexpected)}): " + _format_keys(self.unexpected, limit))
        if self.mismatched:
            shown = list(self.mismatched[:limit])
            more = len(self.mismatched) - len(shown)
            problems.append(
                f"shape/dtype mismatches ({len(self.mismatched)}): "
                + "; ".join(shown)
                + (f"; ... and {more} more" if more > 0 else "")
            )
        return "state_dict does not match the model:\n  " + "\n  ".join(problems)


def _format_keys(keys, limit: int) -> str:
    """All keys when few; else grouped by their first path components with counts (``img_backbone.* (123)``)."""
    keys = sorted(keys)
    if len(keys) <= limit:
        return ", ".join(keys)
    for depth in (3, 2, 1):
        groups: dict[str, int] = {}
        for k in keys:
            parts = k.split(".")
            g = ".".join(parts[:depth]) + (".*" if len(parts) > depth else "")
            groups[g] = groups.get(g, 0) + 1
        if len(groups) <= limit or depth == 1:
            return ", ".join(f"{g} ({n})" if n > 1 else g for g, n in groups.items())
    raise AssertionError("unreachable")


def _expected_torch_shape(leaf: TorchLeaf, shape) -> tuple[int, ...]:
    return tuple(leaf.to_torch(np.zeros(shape, np.float32)).shape)


def check_torch_state_dict(
    module: nnx.Module,
    state_dict: Mapping[str, Any],
    prefix: str = "",
    *,
    strict: bool = True,
    ignore_unexpected: tuple[str, ...] = (),
) -> tuple[StateDictReport, dict[str, jnp.ndarray]]:
    """Account for every key of ``state_dict`` against ``module`` without modifying anything.

    Returns ``(report, updates)``: ``updates`` maps torch key -> the converted (NNX layout/dtype) array for
    every key that fits. A key fits when its torch shape is the expected one and its dtype kind matches (a
    floating parameter needs a floating array, an integer buffer such as ``num_batches_tracked`` an integer
    one within the NNX dtype's range). Works on abstract modules (``nnx.eval_shape``) too: only shapes and
    dtypes of the current values are read.
    """
    table = torch_key_table(module, prefix)
    given = {k: v for k, v in state_dict.items() if k.startswith(prefix)}
    missing = sorted(set(table) - set(given)) if strict else []
    unexpected = (
        sorted(k for k in set(given) - set(table) if not any(k[len(prefix) :].startswith(s) for s in ignore_unexpected))
        if strict
        else []
    )
    updates, mismatched = {}, []
    for key, leaf in table.items():
        if key not in given:
            continue
        value = np.asarray(_to_numpy(given[key]))
        current = leaf.variable.get_value()  # a ShapeDtypeStruct on an abstract (nnx.eval_shape) module
        expected = _expected_torch_shape(leaf, current.shape)
        if tuple(value.shape) != expected:
            mismatched.append(f"{key}: expected torch shape {expected}, got {tuple(value.shape)}")
            continue
        want = np.dtype(current.dtype)
        if np.issubdtype(want, np.floating) and not np.issubdtype(value.dtype, np.floating):
            mismatched.append(f"{key}: expected a floating-point array, got dtype {value.dtype}")
            continue
        if np.issubdtype(want, np.integer):
            if not np.issubdtype(value.dtype, np.integer):
                mismatched.append(f"{key}: expected an integer array, got dtype {value.dtype}")
                continue
            info = np.iinfo(want)
            if value.size and (value.min() < info.min or value.max() > info.max):
                mismatched.append(f"{key}: value out of the {want} range: {value.min()}..{value.max()}")
                continue
        updates[key] = jnp.asarray(leaf.from_torch(value), dtype=current.dtype)
    return StateDictReport(tuple(missing), tuple(unexpected), tuple(mismatched)), updates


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
    NNX parameter filled; otherwise a ``ValueError`` lists all missing keys, unexpected keys and shape/dtype
    mismatches at once (nothing is modified in that case; see :func:`check_torch_state_dict`). Keys starting
    with an entry of ``ignore_unexpected`` (after the prefix) are skipped. ``module`` may be abstract
    (``nnx.eval_shape``): a strict load then makes every parameter and buffer concrete without running the
    initialisers.
    """
    report, updates = check_torch_state_dict(
        module, state_dict, prefix, strict=strict, ignore_unexpected=ignore_unexpected
    )
    if not report.ok:
        raise ValueError(report.message())
    table = torch_key_table(module, prefix)
    for key, value in updates.items():
        table[key].variable.set_value(value)


def export_torch_state_dict(module: nnx.Module, prefix: str = "") -> dict[str, np.ndarray]:
    """The torch-layout state_dict of ``module`` as NumPy arrays (exact copies, layouts transposed back; integer
    buffers, int32 here, as torch's int64)."""
    out = {}
    for key, leaf in torch_key_table(module, prefix).items():
        value = np.asarray(leaf.variable.get_value())
        if np.issubdtype(value.dtype, np.integer):  # torch's integer buffers (num_batches_tracked, vox_coords): int64
            value = value.astype(np.int64)
        out[key] = np.array(leaf.to_torch(value), order="C")  # not ascontiguousarray: it makes 0-d arrays 1-d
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
        for leaf, (attr, layout_name) in layout.items():
            g = flat.get(tuple(path) + (attr,))
            if g is None:
                continue
            to_t = layout_transforms(layout_name)[1]
            val = g.get_value() if hasattr(g, "get_value") else g
            key = prefix + (f"{base}.{leaf}" if base else leaf)
            out[key] = np.array(to_t(np.asarray(val)), order="C")  # not ascontiguousarray: it makes 0-d arrays 1-d
    return out


def _to_numpy(value):
    if hasattr(value, "detach"):  # a torch tensor
        return value.detach().cpu().numpy()
    return value
