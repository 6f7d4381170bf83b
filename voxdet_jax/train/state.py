"""The train state: plain pytrees from ``nnx.split``, so orbax saves them and shardings annotate them."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct


@struct.dataclass
class TrainState:
    """Everything that changes during training, as one pytree.

    Attributes:
      step: int32 scalar, the number of optimiser updates done (the schedule's 0-based update count).
      params: ``nnx.State`` of the model's ``nnx.Param`` variables (float32).
      opt_state: the optax state (AdamW moments, counts).
      batch_stats: ``nnx.State`` of ``nnx.BatchStat`` variables (BatchNorm running statistics).
      other: the remaining model state (RNG keys/counts of the ``dropout`` stream for DropPath).
    """

    step: jax.Array
    params: Any
    opt_state: Any
    batch_stats: Any
    other: Any


@struct.dataclass
class ModelDefs:
    """Static halves of ``nnx.split``: the graph in training mode and in evaluation mode."""

    train: Any = struct.field(pytree_node=False)
    eval: Any = struct.field(pytree_node=False)


def split_model(model: nnx.Module) -> tuple[ModelDefs, Any, Any, Any]:
    """``model`` -> (graph defs for train/eval, params, batch_stats, other state)."""
    model.train()
    gdef_train, params, batch_stats, other = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    model.eval()
    gdef_eval, _, _, _ = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    model.train()
    return ModelDefs(gdef_train, gdef_eval), params, batch_stats, other


def create_train_state(
    model: nnx.Module, tx: optax.GradientTransformation, *, abstract: bool = False
) -> tuple[ModelDefs, TrainState]:
    """Split ``model`` and initialise the optimiser on its parameters.

    ``abstract``: ``model`` comes from ``nnx.eval_shape`` and the optimiser state is only shaped
    (``jax.eval_shape(tx.init, params)``): no array is allocated and nothing is compiled (an eager ``tx.init`` on
    abstract parameters compiles one ``zeros`` program per distinct leaf shape).
    """
    defs, params, batch_stats, other = split_model(model)
    state = TrainState(
        step=jax.ShapeDtypeStruct((), jnp.int32) if abstract else jnp.zeros((), jnp.int32),
        params=params,
        opt_state=jax.eval_shape(tx.init, params) if abstract else tx.init(params),
        batch_stats=batch_stats,
        other=other,
    )
    return defs, state


def merge_model(defs: ModelDefs, state: TrainState, *, train: bool) -> nnx.Module:
    """Rebuild the NNX model (train or eval mode) from a state."""
    gdef = defs.train if train else defs.eval
    return nnx.merge(gdef, state.params, state.batch_stats, state.other)
