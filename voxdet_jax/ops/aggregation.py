"""Offset-guided aggregation (paper Eq. "adaptive"), as pure functions, channel-last.

The regression head predicts sigmoid offsets ``(B, X, Y, Z, 6)`` ordered (x+, x-, y+, y-, z+, z-). Each voxel
attends over 6 features sampled at the positions the offsets point to:

* :func:`official_sampling_grids` -- the released ``generate_grid`` (det_head.py), verbatim;
* :func:`sample_directions` -- the 6 sampled feature volumes, with the ``official`` sampler (``generate_grid`` +
  ``F.grid_sample(align_corners=False)``, axis swap and (N-1) rescale included, spec §1.6/§10.1/§11.1) or the
  ``paper`` sampler (each direction moves along its own axis);
* :func:`direction_attention` -- ``softmax_d(<q, k_d> / sqrt(C))``-weighted sum of the 6 values.

The projections (W_q, W_k, W_v, W_o), GroupNorms, the x0.5 downsampling and the residual upsampling belong to the
NNX module (``VoxelAttentionAggregation``) built on these.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

from voxdet_jax.choices import SAMPLERS, check_choice
from voxdet_jax.ops.sampling import gather_combine, grid_sample, linear_taps, source_coordinate

__all__ = [
    "DIRECTIONS",
    "OFFICIAL_IMPLS",
    "PAPER_IMPLS",
    "SAMPLERS",
    "direction_attention",
    "official_sampling_grids",
    "sample_directions",
]

DIRECTIONS = ("x+", "x-", "y+", "y-", "z+", "z-")
PAPER_IMPLS = ("gather", "matrix")
OFFICIAL_IMPLS = ("separable", "grid_sample")
# Default implementations, chosen by measured forward+backward time (see sample_directions' docstring).
DEFAULT_PAPER_IMPL = "gather"
DEFAULT_OFFICIAL_IMPL = "separable"


def _torch_clamp(v: jax.Array, lo: float, hi: float) -> jax.Array:
    """``torch.clamp`` including its gradient (passed through where ``lo <= v <= hi``, limits inclusive)."""
    return jnp.where(v < lo, jnp.asarray(lo, v.dtype), jnp.where(v > hi, jnp.asarray(hi, v.dtype), v))


def _check_offsets(offsets: jax.Array, name: str = "offsets") -> None:
    if offsets.ndim != 5 or offsets.shape[-1] != 6:
        raise ValueError(f"{name} must be (B, X, Y, Z, 6) ordered (x+, x-, y+, y-, z+, z-), got {offsets.shape}")
    if not jnp.issubdtype(offsets.dtype, jnp.floating):
        raise ValueError(f"{name} must be floating (sigmoid outputs in [0, 1]), got dtype {offsets.dtype}")


def official_sampling_grids(offsets: jax.Array) -> jax.Array:
    """The released ``generate_grid(output_bbox)``: 6 normalised sampling grids.

    Args:
      offsets: ``(B, X, Y, Z, 6)`` float sigmoid outputs ``s`` in ``[0, 1]``, ordered (x+, x-, y+, y-, z+, z-)
        (torch: ``output_bbox`` ``(B, 6, X, Y, Z)``).

    Returns:
      ``(6, B, X, Y, Z, 3)``: for direction ``d`` on axis ``a`` with sign ``±``, the voxel coordinate
      ``(i, j, k)`` with its ``a`` component replaced by ``clamp(idx_a ± s_d * (N_a - 1), 0, N_a - 1)``, each
      component normalised ``2 c / (N - 1) - 1`` (align_corners=True style) and stacked in (x, y, z) order -- so
      ``grid_sample`` (which reads component 0 as the LAST axis) swaps X and Z: the released quirk, spec §10.1.
      Differentiable w.r.t. ``offsets`` with torch's clamp gradient.

    Raises ValueError for an axis of size 1 (the official normalisation divides by ``N - 1``).
    """
    offsets = jnp.asarray(offsets)
    _check_offsets(offsets)
    b, nx, ny, nz, _ = offsets.shape
    sizes = (nx, ny, nz)
    if min(sizes) < 2:
        raise ValueError(f"official_sampling_grids needs every spatial axis >= 2 (it divides by N-1), got {sizes}")
    dt = offsets.dtype
    base = [
        jnp.broadcast_to(jnp.arange(n, dtype=dt).reshape([n if a == ax else 1 for a in range(3)]), (nx, ny, nz))[None]
        for ax, n in enumerate(sizes)
    ]
    grids = []
    for d in range(6):
        ax, sign = d // 2, (1.0 if d % 2 == 0 else -1.0)
        comps = []
        for a in range(3):
            n1 = float(sizes[a] - 1)
            c = jnp.broadcast_to(base[a], (b, nx, ny, nz))
            if a == ax:
                c = _torch_clamp(c + sign * offsets[..., d] * n1, 0.0, n1)
            comps.append(2.0 * c / n1 - 1.0)
        grids.append(jnp.stack(comps, axis=-1))
    out = jnp.stack(grids, axis=0)
    chex.assert_shape(out, (6, b, nx, ny, nz, 3))
    return out


def _fixed_axis_taps(n_out: int, n_src: int, dtype) -> list[tuple[jax.Array, jax.Array]]:
    """The two linear taps ``(index (n_out,), weight (n_out,))`` of a released grid's NON-moving component.

    Output voxel ``i`` on an axis of ``n_out`` voxels has the normalised coordinate ``2 i / (n_out - 1) - 1``
    (``generate_grid``), which ``grid_sample(align_corners=False)`` reads on a source axis of ``n_src`` voxels --
    a fixed fractional position (the ``N - 1`` vs ``N`` mismatch, and ``n_src != n_out`` for the swapped x / z),
    computed with the same float ops as the grids; zeros padding.
    """
    g = 2.0 * jnp.arange(n_out, dtype=dtype) / float(n_out - 1) - 1.0
    return linear_taps(source_coordinate(g, n_src, "zeros", False), n_src)


def _fixed_axis_matrix(n_out: int, n_src: int, dtype) -> jax.Array:
    """:func:`_fixed_axis_taps` as an ``(n_out, n_src)`` interpolation matrix (row ``i``: its two taps)."""
    cols = jnp.arange(n_src, dtype=jnp.int32)
    return sum(w[:, None] * (i[:, None] == cols).astype(dtype) for i, w in _fixed_axis_taps(n_out, n_src, dtype))


def _official_separable(features: jax.Array, offsets: jax.Array, precision) -> jax.Array:
    """``official`` sampler, factorised per axis (same numbers as ``grid_sample`` on the released grids).

    Each released grid moves ONE component (direction ``d`` moves output axis ``a = d // 2``); the other two are
    the voxel's own index, so their source positions are data-independent (:func:`_fixed_axis_matrix`). The
    trilinear weight is a product over source axes, so ``grid_sample``'s 8-tap gather factors into

    1. the fixed axes applied to the features as small dense matrices (``dot_general``; their VJP is matmuls),
       giving one table per moving axis, and
    2. a gather along the moving source axis (``2 - a``, the x / z swap): 2 taps for the x and y directions;
       4 taps for the z directions, whose fixed out-x -> src-z taps stay in the gather (applying them to the
       table would make it 8x the features).

    So the VJP scatters 2 / 2 / 4 taps per sampled row instead of 8 (:func:`gather_combine`). Hand-written for
    speed and memory (``docs/performance.md``, ``experiments/bench_ops.py --cases official_sampler``); the literal
    ``grid_sample`` (``impl="grid_sample"``) is kept as the reference, and the tests check that both agree,
    gradients included.
    The tables are ``dot_general`` outputs in their natural layout, and the gather rows are indexed to match: XLA
    fuses a transposed table into the gather that reads it, which is several times slower.
    """
    grids = official_sampling_grids(offsets)  # (6, B, X, Y, Z, 3); raises for an axis of size 1
    b, nx, ny, nz, c = features.shape
    sizes = (nx, ny, nz)
    cdt = offsets.dtype  # coordinates in the grids' dtype (>= float32), values in the common dtype (grid_sample's)
    dt = jnp.result_type(features.dtype, cdt)
    f = features.astype(dt)
    # Output axis a is read as source axis 2 - a (torch's grid component order): m[a] is (N_a, N_{2-a}).
    m = [_fixed_axis_matrix(sizes[a], sizes[2 - a], cdt).astype(dt) for a in range(3)]

    def resample(mat, t, axis):  # contract t's `axis` with mat's columns; output (mat rows, t's other axes)
        return jax.lax.dot_general(mat, t, (((1,), (axis,)), ((), ())), precision=precision)

    zx = resample(m[2], f, 1)  # (Z, B, Ys, Zs, C): out z -> src x
    tables = (
        resample(m[1], zx, 2),  # (Y, Z, B, Zs, C): x+/x- move along src z
        resample(m[0], zx, 3),  # (X, Z, B, Ys, C): y+/y- move along src y
        resample(m[1], f, 2),  # (Y, B, Xs, Zs, C): z+/z- move along src x; out x -> src z is gathered
    )
    shape = (b, nx, ny, nz)
    bi, ii, jj, kk = (
        jnp.arange(n, dtype=jnp.int32).reshape([n if q == a else 1 for q in range(4)]) for a, n in enumerate(shape)
    )
    # out x -> src z taps of the z directions (the rows of m[0]), as index / weight pairs
    x_to_z = [(i.reshape(1, nx, 1, 1), w.reshape(1, nx, 1, 1)) for i, w in _fixed_axis_taps(nx, nz, cdt)]
    outs = []
    for ax, table in enumerate(tables):
        n_src = sizes[2 - ax]
        idx_d, w_d = [], []
        for d in (2 * ax, 2 * ax + 1):
            moving = linear_taps(source_coordinate(grids[d, ..., ax], n_src, "zeros", False), n_src)
            if ax == 0:
                taps = [(((jj * nz + kk) * b + bi) * nz + i, w) for i, w in moving]
            elif ax == 1:
                taps = [(((ii * nz + kk) * b + bi) * ny + i, w) for i, w in moving]
            else:
                taps = [((((jj * b + bi) * nx + i) * nz + zi), w * zw) for zi, zw in x_to_z for i, w in moving]
            idx_d.append(jnp.stack([jnp.broadcast_to(i, shape) for i, _ in taps], -1))
            w_d.append(jnp.stack([jnp.broadcast_to(w, shape) for _, w in taps], -1))
        k = idx_d[0].shape[-1]
        idx = jnp.stack(idx_d, axis=1).reshape(-1, k)  # rows (b, d, x, y, z)
        w = jnp.stack(w_d, axis=1).reshape(-1, k).astype(dt)
        outs.append(gather_combine(table.reshape(-1, c), idx, w).reshape(b, 2, nx, ny, nz, c))
    return jnp.concatenate(outs, axis=1).astype(features.dtype)


def _paper_taps(offsets: jax.Array, sizes: tuple[int, int, int]):
    """Per direction: the axis, the float position ``idx_a ± s_d (N_a - 1)``, as a list of 6 ``(B, X, Y, Z)``."""
    dt = offsets.dtype
    pos = []
    for d in range(6):
        ax, sign = d // 2, (1.0 if d % 2 == 0 else -1.0)
        n = sizes[ax]
        i = jnp.arange(n, dtype=dt).reshape([n if a == ax else 1 for a in range(3)])
        pos.append(i[None] + sign * offsets[..., d] * float(n - 1))
    return pos


def _paper_gather(features: jax.Array, offsets: jax.Array) -> jax.Array:
    """``paper`` sampler as a 2-tap row gather (VJP: scatter-add)."""
    b, nx, ny, nz, c = features.shape
    sizes = (nx, ny, nz)
    strides = (ny * nz, nz, 1)
    table = features.reshape(-1, c)
    flat = jnp.arange(b * nx * ny * nz, dtype=jnp.int32).reshape(b, nx, ny, nz)
    pos = _paper_taps(offsets, sizes)
    idx_all, w_all = [], []
    for d in range(6):
        ax = d // 2
        n = sizes[ax]
        i_self = jnp.arange(n, dtype=jnp.int32).reshape([n if a == ax else 1 for a in range(3)])[None]
        p = pos[d]
        i0 = jnp.floor(jax.lax.stop_gradient(p))
        f = p - i0
        taps_i, taps_w = [], []
        for off, wt in ((0, 1.0 - f), (1, f)):
            i = i0 + off
            ok = (i >= 0) & (i <= n - 1)
            ii = jnp.clip(i, 0, n - 1).astype(jnp.int32)
            taps_i.append(flat + (ii - i_self) * strides[ax])
            taps_w.append(jnp.where(ok, wt, 0.0))
        idx_all.append(jnp.stack(taps_i, -1))
        w_all.append(jnp.stack(taps_w, -1))
    idx = jnp.stack(idx_all, axis=1).reshape(-1, 2)  # (B, 6, X, Y, Z, 2) -> rows
    w = jnp.stack(w_all, axis=1).reshape(-1, 2).astype(features.dtype)
    return gather_combine(table, idx, w).reshape(b, 6, nx, ny, nz, c)


def _paper_matrix(features: jax.Array, offsets: jax.Array, precision) -> jax.Array:
    """``paper`` sampler as a banded interpolation matrix per line along the direction's axis (VJP: matmuls)."""
    b, nx, ny, nz, c = features.shape
    sizes = (nx, ny, nz)
    pos = _paper_taps(offsets, sizes)
    outs = []
    for d in range(6):
        ax = d // 2
        n = sizes[ax]
        p = jnp.moveaxis(pos[d], ax + 1, -1)  # (B, ..., N_out)
        i0 = jnp.floor(jax.lax.stop_gradient(p))
        f = p - i0
        j = jnp.arange(n, dtype=p.dtype)
        # m[..., i, j]: weight of input j for output i; taps outside [0, N-1] match no column, i.e. contribute 0.
        m = (1.0 - f)[..., None] * (j == i0[..., None]) + f[..., None] * (j == (i0 + 1.0)[..., None])
        xf = jnp.moveaxis(features, ax + 1, -2)  # (B, ..., N_in, C)
        y = jnp.einsum("...ij,...jc->...ic", m.astype(features.dtype), xf, precision=precision)
        outs.append(jnp.moveaxis(y, -2, ax + 1))
    return jnp.stack(outs, axis=1)


def sample_directions(
    features: jax.Array,
    offsets: jax.Array,
    *,
    sampler: str = "official",
    impl: str | None = None,
    precision=jax.lax.Precision.HIGHEST,
) -> jax.Array:
    """The 6 direction-sampled feature volumes that serve as keys/values.

    Args:
      features: ``(B, X, Y, Z, C)`` float, at the offsets' resolution (the head passes the x0.5-downsampled
        features, 64×64×8 in the released config).
      offsets: ``(B, X, Y, Z, 6)`` float sigmoid outputs in ``[0, 1]``, ordered (x+, x-, y+, y-, z+, z-).
      sampler:
        * ``"official"``: ``grid_sample(features, official_sampling_grids(offsets)[d], bilinear, zeros,
          align_corners=False)`` for each ``d`` -- the released code, axis swap and (N-1) rescale included (spec
          §1.6, §10.1, §11.1), needed for converted checkpoints. Torch: ``F.grid_sample`` on ``generate_grid``.
        * ``"paper"``: what the paper describes: direction ``d`` on axis ``a`` samples voxel ``(i, j, k)`` at
          ``idx_a ± s_d * (N_a - 1)`` along axis ``a`` only -- the regressed distance ``s_d`` times the voxel count
          of the grid minus one (the same de-normalisation as ``generate_grid``, so ``s = 1`` spans the axis) --
          with linear interpolation between the two neighbouring voxels along ``a`` and zeros for taps outside
          ``[0, N_a - 1]`` (no clamping, no renormalisation).
      impl: for ``official``: ``"separable"`` (default; the fixed axes as small matmuls, then a 2-4 tap gather
        along the moving axis -- see :func:`_official_separable`) or ``"grid_sample"`` (the literal
        :func:`~voxdet_jax.ops.sampling.grid_sample` on :func:`official_sampling_grids`, 8-tap gather). Same
        numbers up to float rounding; the separable one is faster (``docs/performance.md``).
        For ``paper``: ``"gather"`` (2-tap row gather; its VJP is a scatter-add) or ``"matrix"`` (a
        banded ``N_a × N_a`` interpolation matrix per line, applied with einsum; its VJP is matmuls -- no scatter,
        which should matter on GPU with jaxlib < 0.11.1, whose f32 scatter-add is a CAS loop; not measured on a
        GPU here). ``None`` picks ``DEFAULT_PAPER_IMPL = "gather"``, the faster one on CPU
        (``docs/performance.md``). Both are tested to agree, gradients included.
      precision: matmul precision of the ``matrix`` and ``separable`` impls (HIGHEST keeps the f32 weights
        exact on accelerators; no effect on CPU).

    Returns:
      ``(B, 6, X, Y, Z, C)`` in ``features.dtype``, direction-major in DIRECTIONS order (torch's
      ``(B*6, C, X, Y, Z)`` key/value input is this, reshaped, with index ``b * 6 + d``).
    """
    features = jnp.asarray(features)
    offsets = jnp.asarray(offsets)
    if features.ndim != 5:
        raise ValueError(f"features must be (B, X, Y, Z, C), got shape {features.shape}")
    if not jnp.issubdtype(features.dtype, jnp.floating):
        raise ValueError(f"features must be floating, got dtype {features.dtype}")
    _check_offsets(offsets)
    if offsets.shape[:4] != features.shape[:4]:
        raise ValueError(
            f"offsets (B, X, Y, Z) = {offsets.shape[:4]} must match features' {features.shape[:4]} "
            f"(features {features.shape}, offsets {offsets.shape})"
        )
    check_choice("sampler", sampler, SAMPLERS)
    impls = OFFICIAL_IMPLS if sampler == "official" else PAPER_IMPLS
    if impl is not None and impl not in impls:
        raise ValueError(f"impl must be one of {impls} for sampler={sampler!r}, got impl={impl!r}")
    # Sampling positions are computed in at least float32 whatever the feature dtype (a bfloat16 coordinate on a
    # 64-voxel axis would be off by up to a quarter voxel); the sampled values come back in features.dtype.
    offsets = offsets.astype(jnp.promote_types(offsets.dtype, jnp.float32))
    b, nx, ny, nz, c = features.shape
    if sampler == "official":
        if (DEFAULT_OFFICIAL_IMPL if impl is None else impl) == "separable":
            return _official_separable(features, offsets, precision)
        grids = official_sampling_grids(offsets)  # (6, B, X, Y, Z, 3)
        # One grid_sample over the 6 grids stacked along the first output axis (same maths, one gather).
        g = jnp.moveaxis(grids, 0, 1).reshape(b, 6 * nx, ny, nz, 3)
        out = grid_sample(features, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out.reshape(b, 6, nx, ny, nz, c)
    impl = DEFAULT_PAPER_IMPL if impl is None else impl
    if impl == "gather":
        return _paper_gather(features, offsets)
    return _paper_matrix(features, offsets, precision)


def direction_attention(
    query: jax.Array,
    keys: jax.Array,
    values: jax.Array,
    *,
    precision=None,
) -> jax.Array:
    """Softmax attention of each voxel over its 6 sampled directions.

    ``a_d = <q, k_d>_C / sqrt(C)``, softmax over ``d`` (6 keys; the voxel itself is not a key), output
    ``sum_d a_d v_d`` (official ``VoxelAttentionAggregation`` steps 4-5, spec §1.6).

    Args:
      query: ``(B, X, Y, Z, C)`` float.
      keys: ``(B, D, X, Y, Z, C)`` float (``D = 6`` directions from :func:`sample_directions` after W_k/GN).
      values: ``(B, D, X, Y, Z, Cv)`` float.
      precision: einsum precision (None: the default; parity tests run under ``default_matmul_precision
        ("highest")``).

    Returns:
      ``(B, X, Y, Z, Cv)``. Torch: ``(softmax((q.unsqueeze(1) * k).sum(2) / sqrt(C), 1).unsqueeze(2) * v).sum(1)``.
    """
    query, keys, values = jnp.asarray(query), jnp.asarray(keys), jnp.asarray(values)
    if query.ndim != 5:
        raise ValueError(f"query must be (B, X, Y, Z, C), got shape {query.shape}")
    if keys.ndim != 6 or keys.shape[:1] + keys.shape[2:] != query.shape:
        raise ValueError(f"keys must be (B, D, X, Y, Z, C) matching query {query.shape}, got {keys.shape}")
    if values.ndim != 6 or values.shape[:5] != keys.shape[:5]:
        raise ValueError(f"values must be (B, D, X, Y, Z, Cv) matching keys {keys.shape}, got {values.shape}")
    for name, a in (("query", query), ("keys", keys), ("values", values)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"{name} must be floating, got dtype {a.dtype}")
    c = query.shape[-1]
    logits = jnp.einsum("bxyzc,bdxyzc->bdxyz", query, keys, precision=precision) / math.sqrt(c)
    attn = jax.nn.softmax(logits, axis=1)
    return jnp.einsum("bdxyz,bdxyzc->bxyzc", attn.astype(values.dtype), values, precision=precision)
