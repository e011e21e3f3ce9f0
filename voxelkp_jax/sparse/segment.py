"""Reductions over groups of rows: per-sample mean, segment softmax, BEV collapse."""

from __future__ import annotations

from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp

from voxelkp_jax.sparse.keys import pack_keys, sort_by_keys, unique_slots
from voxelkp_jax.sparse.saved import kept_index
from voxelkp_jax.sparse.tensor import SparseVoxels


def per_sample_mean(x: SparseVoxels) -> jax.Array:
    """Mean of each sample's valid rows: [B, C] in the features' dtype (zero for a sample without
    voxels), summed in float32 (or wider)."""
    batch = jnp.where(x.mask, x.coords[:, 0], x.batch_size)
    dtype = jnp.promote_types(x.features.dtype, jnp.float32)
    total = jax.ops.segment_sum(x.features.astype(dtype), batch, num_segments=x.batch_size)
    count = jax.ops.segment_sum(x.mask.astype(dtype), batch, num_segments=x.batch_size)
    return (total / jnp.maximum(count, 1)[:, None]).astype(x.features.dtype)


def segment_softmax(logits: jax.Array, segment_ids: jax.Array, num_segments: int,
                    mask: jax.Array) -> jax.Array:
    """Softmax over the valid rows of each segment, per column.

    Args:
      logits: [cap, H].
      segment_ids: [cap] int32 in [0, num_segments) on valid rows.
      num_segments: static number of segments.
      mask: [cap] bool; masked rows take no part and get 0.
    Returns:
      [cap, H], summing to 1 over the valid rows of every non-empty segment.
    """
    chex.assert_rank(logits, 2)
    chex.assert_shape([segment_ids, mask], (logits.shape[0],))
    ids = jnp.where(mask, segment_ids, num_segments)
    masked = jnp.where(mask[:, None], logits, -jnp.inf)
    peak = jax.ops.segment_max(masked, ids, num_segments=num_segments)
    peak = jax.lax.stop_gradient(jnp.where(jnp.isfinite(peak), peak, 0))
    exp = jnp.where(mask[:, None], jnp.exp(masked - peak.at[ids].get(mode="fill", fill_value=0)), 0)
    total = jax.ops.segment_sum(exp, ids, num_segments=num_segments)
    return exp / jnp.maximum(total.at[ids].get(mode="fill", fill_value=1), 1e-30)


def bev_collapse(xs: Sequence[SparseVoxels], *, scales: Sequence[int], offsets: Sequence[int],
                 weights: Sequence[float | jax.Array] | None = None, spatial_shape: Sequence[int],
                 out_capacity: int) -> tuple[SparseVoxels, jax.Array]:
    """Projects 3D voxels onto one 2D grid and sums features that land on the same (b, y, x).

    Input i's row at (b, z, y, x) goes to
    (b, y * scales[i] + offsets[i], x * scales[i] + offsets[i]) with features times `weights[i]`
    (a scalar or per-row [cap_i]; default 1).

    Args:
      xs: 3D voxels with equal channels and batch size.
      spatial_shape: (H, W) of the output grid.
      out_capacity: rows of the output.
    Returns:
      (2D voxels [out_capacity, C], rows sorted by (b, y, x);
       overflow: int32 scalar = valid rows mapped outside (H, W) + output sites over out_capacity).
    """
    if not xs or len(scales) != len(xs) or len(offsets) != len(xs):
        raise ValueError(f"bev_collapse needs one scale and offset per input: {len(xs)} inputs, "
                         f"{len(scales)} scales, {len(offsets)} offsets")
    weights = [1.0] * len(xs) if weights is None else list(weights)
    if len(weights) != len(xs):
        raise ValueError(f"{len(xs)} inputs but {len(weights)} weights")
    if any(x.num_dims != 3 for x in xs) or len({(x.num_channels, x.batch_size) for x in xs}) != 1:
        raise ValueError("bev_collapse takes 3D voxels with equal channels and batch size")
    spatial_shape = tuple(int(s) for s in spatial_shape)
    batch_size = xs[0].batch_size

    rows, features, valid = [], [], []
    for x, scale, offset, weight in zip(xs, scales, offsets, weights, strict=True):
        weight = jnp.asarray(weight, x.features.dtype)
        chex.assert_rank(weight, {0, 1})
        yx = x.coords[:, 2:] * scale + offset
        rows.append(jnp.concatenate([x.coords[:, :1], yx], -1))
        features.append(x.features * (weight[:, None] if weight.ndim else weight))
        valid.append(x.mask)
    rows, features, valid = (jnp.concatenate(v) for v in (rows, features, valid))
    inside = jnp.all((rows[:, 1:] >= 0) & (rows[:, 1:] < jnp.array(spatial_shape)), -1)
    sorted_hi, sorted_lo, order = sort_by_keys(
        *pack_keys(rows[:, 0], rows[:, 1:], valid & inside, spatial_shape, batch_size))
    slot, is_first, num_unique = kept_index(unique_slots(sorted_hi, sorted_lo, out_capacity))
    order = kept_index(order)
    out_features = jnp.zeros((out_capacity, features.shape[1]), features.dtype).at[slot].add(
        features[order], mode="drop")
    coords = jnp.zeros((out_capacity, 3), jnp.int32).at[
        jnp.where(is_first, slot, out_capacity)].set(rows[order], mode="drop")
    mask = jnp.arange(out_capacity) < num_unique
    overflow = jnp.sum(valid & ~inside, dtype=jnp.int32) + jnp.maximum(num_unique - out_capacity, 0)
    return SparseVoxels(out_features, coords, mask, spatial_shape, batch_size), overflow
