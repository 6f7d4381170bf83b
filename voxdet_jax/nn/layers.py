"""Basic layers with torch semantics and torch parameter names, channel-last; the modules that own parameters.

Every layer names its parameters like its torch counterpart (``weight``, ``bias``, ``running_mean``, ...) and
declares in ``TORCH_LAYOUT`` ``{torch leaf: (attribute, layout name)}``; :mod:`voxdet_jax.porting.torch_state`
walks a module tree with these (transforms in :mod:`voxdet_jax.porting.layouts`), so converting a checkpoint is a
table of renames and transposes. Weights are channel-last: conv ``(k..., I // groups, O)``, linear ``(I, O)``.
The array work lives in :mod:`voxdet_jax.ops` (:func:`~voxdet_jax.ops.conv.conv`,
:func:`~voxdet_jax.ops.norm.group_norm`). Hand-written rather than ``nnx.Conv`` / ``nnx.GroupNorm`` /
``nnx.BatchNorm`` for fidelity: torch's names and init, GroupNorm's two-pass variance, BatchNorm's unbiased
running variance with momentum 0.1 and masked statistics over padded points.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.choices import CONV_IMPLS, check_choice
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.conv import conv, conv_transpose, ntuple
from voxdet_jax.ops.norm import group_norm
from voxdet_jax.ops.schedule import after

# ----------------------------------------------------------------------------------------------------------
# initialisers (torch defaults)


def _torch_default_uniform(key, shape, fan_in, dtype=jnp.float32):
    """torch's default ``kaiming_uniform_(a=sqrt(5))`` == U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def _kaiming_normal_fan_out(key, shape, fan_out, dtype=jnp.float32):
    """mmcv ConvModule's init: ``kaiming_normal_(mode='fan_out', nonlinearity='relu')``."""
    std = math.sqrt(2.0 / fan_out)
    return std * jax.random.normal(key, shape, dtype)


# ----------------------------------------------------------------------------------------------------------
# convolutions


def _checked_weight(layer, x: jax.Array) -> jax.Array:
    """A conv layer's weight in ``x``'s dtype, after checking ``x`` is ``(B, *spatial, in_channels)``."""
    if x.ndim != layer.ndim + 2 or x.shape[-1] != layer.in_channels:
        raise ValueError(
            f"{type(layer).__name__} expects x of shape (B, {layer.ndim} spatial dims, {layer.in_channels}), "
            f"got {x.shape}"
        )
    return layer.weight[...].astype(x.dtype)


class Conv(nnx.Module):
    """N-d convolution, channel-last, torch ``nn.ConvNd`` semantics (zero padding, groups, dilation).

    Args:
      in_channels, out_channels: channel counts.
      kernel_size, stride, padding, dilation: ints or per-axis tuples (torch's integer padding).
      groups: grouped convolution (``in_channels`` and ``out_channels`` divisible by it).
      use_bias: torch ``bias=``.
      init: ``"torch"`` (nn.ConvNd default, weight and bias U(+-1/sqrt(fan_in))) or ``"kaiming_fan_out"``
        (mmcv ConvModule: normal with std sqrt(2/fan_out), bias 0).
      impl: how a 3-D conv runs, one of ``voxdet_jax.choices.CONV_IMPLS`` (``"xla"``, ``"fold"``,
        ``"winograd"``; the same numbers up to float32 reassociation): see :func:`voxdet_jax.ops.conv.conv`.

    Input ``(B, *spatial, in_channels)`` -> ``(B, *spatial_out, out_channels)``.
    torch counterpart: ``nn.Conv2d`` / ``nn.Conv3d`` (weight ``(O, I/groups, k...)`` there).
    """

    TORCH_LAYOUT = {
        "weight": ("weight", "conv"),
        "bias": ("bias", "identity"),
    }

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        *,
        ndim: int,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        groups: int = 1,
        use_bias: bool = True,
        init: str = "torch",
        impl: str = "xla",
        rngs: nnx.Rngs,
    ):
        if in_channels % groups or out_channels % groups:
            raise ValueError(
                f"in_channels ({in_channels}) and out_channels ({out_channels}) must be divisible by groups ({groups})"
            )
        check_choice("impl", impl, CONV_IMPLS)
        self.ndim = ndim
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = ntuple(kernel_size, ndim, "kernel_size")
        self.stride = ntuple(stride, ndim, "stride")
        self.padding = ntuple(padding, ndim, "padding")
        self.dilation = ntuple(dilation, ndim, "dilation")
        self.groups = groups
        self.impl = impl
        shape = (*self.kernel_size, in_channels // groups, out_channels)
        receptive = int(np.prod(self.kernel_size))
        fan_in = in_channels // groups * receptive
        key_w = rngs.params()
        if init == "torch":
            self.weight = nnx.Param(_torch_default_uniform(key_w, shape, fan_in))
            bias = _torch_default_uniform(rngs.params(), (out_channels,), fan_in) if use_bias else None
        elif init == "kaiming_fan_out":
            self.weight = nnx.Param(_kaiming_normal_fan_out(key_w, shape, out_channels * receptive))
            bias = jnp.zeros((out_channels,), jnp.float32) if use_bias else None
        else:
            raise ValueError(f"init must be 'torch' or 'kaiming_fan_out', got {init!r}")
        self.bias = nnx.Param(bias) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        w = _checked_weight(self, x)
        y = conv(
            x, w, stride=self.stride, padding=self.padding, dilation=self.dilation, groups=self.groups, impl=self.impl
        )
        if self.bias is not None:
            y = y + self.bias[...].astype(y.dtype)
        return y


class Conv2d(Conv):
    """2-D convolution on ``(B, H, W, C)``; torch ``nn.Conv2d``. See :class:`Conv`."""

    def __init__(self, in_channels, out_channels, kernel_size, **kw):
        super().__init__(in_channels, out_channels, kernel_size, ndim=2, **kw)


class Conv3d(Conv):
    """3-D convolution on ``(B, X, Y, Z, C)``; torch ``nn.Conv3d`` (``D, H, W`` = ``X, Y, Z``). See :class:`Conv`."""

    def __init__(self, in_channels, out_channels, kernel_size, **kw):
        super().__init__(in_channels, out_channels, kernel_size, ndim=3, **kw)


class ConvTranspose(nnx.Module):
    """N-d transposed convolution, channel-last, torch ``nn.ConvTranspose2d/3d`` semantics (groups 1, dilation 1).

    Args:
      in_channels, out_channels, kernel_size, stride, padding, output_padding: as torch.
      use_bias: torch ``bias=``.
      impl: the :func:`~voxdet_jax.ops.conv.conv` ``impl`` of the stride-1 phase convs a strided 3-D transposed
        conv runs as (see :func:`voxdet_jax.ops.conv.conv_transpose`).

    Weight ``(k..., I, O)`` here, ``(I, O, k...)`` in torch (layout ``"conv_transpose"``); torch's default init
    (U(+-1/sqrt(fan_in)) with torch's fan_in of the transposed weight, ``O * prod(k)``).
    Input ``(B, *spatial, I)`` -> ``(B, *spatial_out, O)``, see :func:`voxdet_jax.ops.conv.conv_transpose`.
    """

    TORCH_LAYOUT = {
        "weight": ("weight", "conv_transpose"),
        "bias": ("bias", "identity"),
    }

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        *,
        ndim: int,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        output_padding: int | Sequence[int] = 0,
        use_bias: bool = True,
        impl: str = "xla",
        rngs: nnx.Rngs,
    ):
        check_choice("impl", impl, CONV_IMPLS)
        self.impl = impl
        self.ndim = ndim
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = ntuple(kernel_size, ndim, "kernel_size")
        self.stride = ntuple(stride, ndim, "stride")
        self.padding = ntuple(padding, ndim, "padding")
        self.output_padding = ntuple(output_padding, ndim, "output_padding")
        fan_in = out_channels * int(np.prod(self.kernel_size))  # torch: weight.size(1) * receptive field
        shape = (*self.kernel_size, in_channels, out_channels)
        self.weight = nnx.Param(_torch_default_uniform(rngs.params(), shape, fan_in))
        self.bias = nnx.Param(_torch_default_uniform(rngs.params(), (out_channels,), fan_in)) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        w = _checked_weight(self, x)
        y = conv_transpose(
            x, w, stride=self.stride, padding=self.padding, output_padding=self.output_padding, impl=self.impl
        )
        if self.bias is not None:
            y = y + self.bias[...].astype(y.dtype)
        return y


class ConvTranspose2d(ConvTranspose):
    """2-D transposed convolution on ``(B, H, W, C)``; torch ``nn.ConvTranspose2d``. See :class:`ConvTranspose`."""

    def __init__(self, in_channels, out_channels, kernel_size, **kw):
        super().__init__(in_channels, out_channels, kernel_size, ndim=2, **kw)


class ConvTranspose3d(ConvTranspose):
    """3-D transposed convolution on ``(B, X, Y, Z, C)``; torch ``nn.ConvTranspose3d``. See :class:`ConvTranspose`."""

    def __init__(self, in_channels, out_channels, kernel_size, **kw):
        super().__init__(in_channels, out_channels, kernel_size, ndim=3, **kw)


class Linear(nnx.Module):
    """``y = x @ W + b`` on the last axis; torch ``nn.Linear`` (weight ``(O, I)`` there, ``(I, O)`` here)."""

    TORCH_LAYOUT = {
        "weight": ("weight", "linear"),
        "bias": ("bias", "identity"),
    }

    def __init__(self, in_features: int, out_features: int, *, use_bias: bool = True, rngs: nnx.Rngs):
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nnx.Param(_torch_default_uniform(rngs.params(), (in_features, out_features), in_features))
        self.bias = nnx.Param(_torch_default_uniform(rngs.params(), (out_features,), in_features)) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.shape[-1] != self.in_features:
            raise ValueError(f"Linear expects x with last axis {self.in_features}, got {x.shape}")
        y = x @ self.weight[...].astype(x.dtype)
        if self.bias is not None:
            y = y + self.bias[...].astype(y.dtype)
        return y


# ----------------------------------------------------------------------------------------------------------
# normalisation


class GroupNorm(nnx.Module):
    """GroupNorm over the channel-last axis; torch ``nn.GroupNorm(num_groups, C, eps=1e-5)``.

    Statistics per sample and group over all spatial positions and the group's channels, two-pass variance
    (mean first, then the mean squared deviation), computed in float32 whatever the input dtype.
    ``x (B, ..., C)`` -> same shape and dtype.
    """

    TORCH_LAYOUT = {
        "weight": ("weight", "identity"),
        "bias": ("bias", "identity"),
    }

    def __init__(self, num_groups: int, num_channels: int, *, eps: float = 1e-5, rngs: nnx.Rngs | None = None):
        if num_channels % num_groups:
            raise ValueError(f"num_channels ({num_channels}) must be divisible by num_groups ({num_groups})")
        self.num_groups = num_groups
        self.num_channels = num_channels
        self.eps = eps
        self.weight = nnx.Param(jnp.ones((num_channels,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_channels,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.shape[-1] != self.num_channels:
            raise ValueError(f"GroupNorm expects {self.num_channels} channels, got x of shape {x.shape}")
        return group_norm(x, self.weight[...], self.bias[...], self.num_groups, self.eps)


class LayerNorm(nnx.Module):
    """LayerNorm over the last axis; torch ``nn.LayerNorm(C, eps=1e-5)`` (biased variance, float32 statistics).

    ``x (..., C)`` -> same shape and dtype.
    """

    TORCH_LAYOUT = {
        "weight": ("weight", "identity"),
        "bias": ("bias", "identity"),
    }

    def __init__(self, num_features: int, *, eps: float = 1e-5, rngs: nnx.Rngs | None = None):
        self.num_features = num_features
        self.eps = eps
        self.weight = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.shape[-1] != self.num_features:
            raise ValueError(f"LayerNorm expects last axis {self.num_features}, got x of shape {x.shape}")
        xf = x.astype(jnp.float32)
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps) * self.weight[...] + self.bias[...]
        return y.astype(x.dtype)


class BatchNorm(nnx.Module):
    """BatchNorm over the channel-last axis with torch semantics (``nn.BatchNorm1d/3d``, eps 1e-5, momentum 0.1).

    Training (``use_running_average=False``, set by ``model.train()``): normalise with the biased batch
    variance over every axis but the last, and update ``running_mean``/``running_var`` with momentum and the
    *unbiased* variance, as torch does; ``num_batches_tracked`` counts updates. Eval (``model.eval()``): use the
    running statistics. ``mask`` (broadcastable to ``x.shape[:-1]``) restricts the batch statistics to valid
    entries (padded LiDAR points); under a sharded ``jit`` the statistics are global, i.e. SyncBatchNorm.
    """

    TORCH_LAYOUT = {
        "weight": ("weight", "identity"),
        "bias": ("bias", "identity"),
        "running_mean": ("running_mean", "identity"),
        "running_var": ("running_var", "identity"),
        "num_batches_tracked": ("num_batches_tracked", "identity"),
    }

    def __init__(
        self,
        num_features: int,
        *,
        eps: float = 1e-5,
        momentum: float = 0.1,
        use_running_average: bool = False,
        rngs: nnx.Rngs | None = None,
    ):
        self.num_features = num_features
        self.eps = eps
        self.momentum = momentum
        self.use_running_average = use_running_average
        self.weight = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))
        self.running_mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.running_var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))
        self.num_batches_tracked = nnx.BatchStat(jnp.zeros((), jnp.int32))

    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        if x.shape[-1] != self.num_features:
            raise ValueError(f"BatchNorm expects {self.num_features} channels, got x of shape {x.shape}")
        axes = tuple(range(x.ndim - 1))
        xf = x.astype(jnp.float32)
        if self.use_running_average:
            mean, var = self.running_mean[...], self.running_var[...]
        else:
            if mask is None:
                n = jnp.asarray(np.prod(x.shape[:-1]), jnp.float32)
                mean = jnp.mean(xf, axis=axes)
                var = jnp.mean(jnp.square(xf - mean), axis=axes)
            else:
                m = jnp.broadcast_to(mask, x.shape[:-1]).astype(jnp.float32)[..., None]
                n = jnp.maximum(jnp.sum(m), 1.0)
                mean = jnp.sum(xf * m, axis=axes) / n
                var = jnp.sum(jnp.square(xf - mean) * m, axis=axes) / n
            unbiased = var * n / jnp.maximum(n - 1.0, 1.0)
            mom = self.momentum
            self.running_mean[...] = (1 - mom) * self.running_mean[...] + mom * jax.lax.stop_gradient(mean)
            self.running_var[...] = (1 - mom) * self.running_var[...] + mom * jax.lax.stop_gradient(unbiased)
            self.num_batches_tracked[...] = self.num_batches_tracked[...] + 1
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps) * self.weight[...] + self.bias[...]
        return y.astype(x.dtype)


# ----------------------------------------------------------------------------------------------------------
# stochastic depth, containers


class DropPath(nnx.Module):
    """Stochastic depth per sample (timm ``DropPath``): zero whole samples with prob ``rate``, scale by 1/keep.

    Active only in training (``deterministic=False``, set by ``model.train()``); identity when ``rate == 0``.
    Uses the ``dropout`` RNG stream.
    """

    def __init__(self, rate: float, *, rngs: nnx.Rngs | None = None, deterministic: bool = False):
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"DropPath rate must be in [0, 1), got {rate}")
        self.rate = float(rate)
        self.deterministic = deterministic
        self.rngs = rngs["dropout"].fork() if (rngs is not None and rate > 0) else nnx.data(None)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.deterministic or self.rate == 0.0:
            return x
        if self.rngs is None:
            raise ValueError("DropPath with rate > 0 needs rngs (a 'dropout' stream) to train")
        keep = 1.0 - self.rate
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        mask = jax.random.bernoulli(self.rngs(), keep, shape)
        return jnp.where(mask, x / keep, 0).astype(x.dtype)


class Sequential(nnx.Module):
    """Calls its children in order; children are named ``"0"``, ``"1"``, ... as in torch ``nn.Sequential``.

    Entries may be parameter-free callables (e.g. ``relu``) so the indices of parametrised children match the
    torch state_dict keys (``bbox_convs.0.3.weight`` is child ``"3"``).
    """

    def __init__(self, *layers: Callable):
        self.num_layers = len(layers)
        for i, layer in enumerate(layers):
            setattr(self, str(i), layer)

    def __getitem__(self, i: int):
        return getattr(self, str(i))

    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.num_layers):
            x = getattr(self, str(i))(x)
        return x


def relu(x: jax.Array) -> jax.Array:
    """``nn.ReLU``."""
    return jax.nn.relu(x)


class ConvModule(nnx.Module):
    """mmcv ``ConvModule``: conv -> norm -> act, with torch key names ``conv``, ``bn`` / ``gn``.

    ``norm`` is ``"bn"`` (BatchNorm, eps 1e-5, momentum 0.1), ``"gn"`` (GroupNorm(``min(options.num_groups,
    out_channels)``), eps 1e-5) or ``None``. When a norm is present the conv has no bias. Conv weights use mmcv's
    init (kaiming normal, fan_out, relu), norms weight 1 bias 0. ``act`` is ``"relu"`` or ``None``. A 3-D conv
    runs with ``options.conv_impl`` (other ranks with ``"xla"``). ``x (B, *spatial, in_channels)`` ->
    ``(B, *spatial_out, out_channels)``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        *,
        ndim: int = 3,
        stride: int = 1,
        padding: int = 0,
        norm: str | None = "gn",
        act: str | None = "relu",
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        if norm not in ("bn", "gn", None):
            raise ValueError(f"norm must be 'bn', 'gn' or None, got {norm!r}")
        if act not in ("relu", None):
            raise ValueError(f"act must be 'relu' or None, got {act!r}")
        self.conv = Conv(
            in_channels,
            out_channels,
            kernel_size,
            ndim=ndim,
            stride=stride,
            padding=padding,
            use_bias=norm is None,
            init="kaiming_fan_out",
            impl=options.conv_impl if ndim == 3 else "xla",
            rngs=rngs,
        )
        self.norm_name = norm
        if norm == "bn":
            self.bn = BatchNorm(out_channels)
        elif norm == "gn":
            self.gn = GroupNorm(min(options.num_groups, out_channels), out_channels)
        self.act = act

    def __call__(self, x: jax.Array) -> jax.Array:
        x = self.conv(x)
        if self.norm_name == "bn":
            x = self.bn(x)
        elif self.norm_name == "gn":
            x = self.gn(x)
        if self.act == "relu":
            x = jax.nn.relu(x)
        return x


class Frozen(nnx.Variable):
    """A constant that is part of the torch state_dict but is not trained.

    torch counterpart: ``nn.Parameter(..., requires_grad=False)`` (the LSS ``frustum``, ``dx``, ``bx``, ``nx``) and
    registered buffers (``image_grid``). Not an ``nnx.Param``, so :func:`count_params`, gradients and the optimiser
    skip it; a layer lists it in ``TORCH_LAYOUT`` like any other leaf, so :mod:`voxdet_jax.porting.torch_state`
    loads and exports it. In a train state it travels with the remaining (``...``) state.
    """


def count_params(module: nnx.Module) -> int:
    """Number of trainable parameters (``nnx.Param`` leaves), like ``sum(p.numel() for p in m.parameters())``."""
    state = nnx.state(module, nnx.Param)
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(state)))


def assert_channels_last(x: jax.Array, rank: int, channels: int, name: str) -> None:
    """Raise ``ValueError`` unless ``x`` has ``rank`` dims and ``channels`` in the last one."""
    if x.ndim != rank or x.shape[-1] != channels:
        raise ValueError(f"{name} must have rank {rank} with {channels} channels last, got shape {x.shape}")
    chex.assert_rank(x, rank)


# ----------------------------------------------------------------------------------------------------------
# rematerialisation


def _remat_after_cotangent(fn: Callable) -> Callable:
    """``fn(*args) -> (y, aux)`` whose VJP recomputes ``fn``'s forward pass from its saved inputs, pinned after
    the cotangent of ``y`` (``aux``: non-differentiated outputs such as updated batch statistics).

    Same numbers as ``jax.checkpoint(fn)``; the difference is scheduling. ``jax.checkpoint`` only keeps XLA from
    merging the recomputation with the original forward pass (CSE); XLA:CPU's scheduler still runs every
    recomputation as early as its inputs allow -- i.e. during the forward pass -- and keeps all of their outputs
    alive until the backward pass, which undoes the memory saving (``docs/performance.md``). Here the saved inputs
    are made data-dependent on the incoming cotangent (:func:`~voxdet_jax.ops.schedule.after`), so no
    recomputation can start before the backward pass reaches it.
    """

    @jax.custom_vjp
    def call(*args):
        return fn(*args)

    def fwd(*args):
        return fn(*args), args

    def bwd(args, g):
        return jax.vjp(fn, *after(args, g[0]))[1](g)

    call.defvjp(fwd, bwd)
    return call


def remat_call(module: nnx.Module, *args: jax.Array, **kwargs) -> jax.Array:
    """``module(*args, **kwargs)`` with its activations recomputed in the backward pass (``jax.checkpoint``).

    Only the module's state and the array ``args`` are saved for the backward pass; the recomputation is pinned
    after the incoming cotangent (see :func:`_remat_after_cotangent`), so the saving survives XLA:CPU's
    scheduler -- ``nnx.remat`` / ``jax.checkpoint`` alone do not (their recomputations get hoisted into the
    forward pass). ``kwargs`` are static (e.g. ``sampler="official"``). State the call updates (BatchNorm
    running statistics in training) is written back to ``module`` as the plain call would; the recomputation
    runs from the state as it was before the call, so it sees the same inputs. Official counterpart:
    ``torch.utils.checkpoint.checkpoint`` (``with_cp=True``).
    """
    graphdef, params, rest = nnx.split(module, nnx.Param, ...)

    def apply(p, r, *xs):
        m = nnx.merge(graphdef, p, jax.tree.map(lambda v: v, r))  # fresh Variables at this trace level
        y = m(*xs, **kwargs)
        return y, nnx.split(m, nnx.Param, ...)[2]

    y, new_rest = _remat_after_cotangent(apply)(params, rest, *args)
    if jax.tree.leaves(rest):
        nnx.update(module, new_rest)
    return y


def maybe_remat(module: nnx.Module, *args: jax.Array, remat: bool, **kwargs) -> jax.Array:
    """:func:`remat_call` ``(module, *args, **kwargs)`` when ``remat``, else the plain ``module(*args, **kwargs)``."""
    return remat_call(module, *args, **kwargs) if remat else module(*args, **kwargs)
