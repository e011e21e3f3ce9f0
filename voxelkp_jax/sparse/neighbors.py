"""Kernel maps: for every output site and kernel tap, the input row it reads (no dense grid).

The input's keys are sorted once, with a directory of where each (b, z, y) row of keys starts. For
each output site and each tap of the leading axes (z, y), one binary search within that row finds
the first input at or after the window's start on the last axis (x); the kernel's x-window then
spans at most `(k - 1) * d + 1` consecutive sorted rows, which are read and matched to taps. So a
3x3x3 table costs 9 short searches per site, not 27, and memory stays O(voxels + B * Z * Y): the
1504 x 1504 x 61 grid needs 92k directory entries per sample. Taps are numbered row-major over the
kernel axes (last fastest), matching `weight.reshape(K, C_in, C_out)`.

A regular (strided) conv's pairs are listed from the input side instead (`reach_map`): an input
row reaches at most `strided_reach` outputs per axis (3 x 3 x 3 for k5 s2, where an output has
125 taps), each found by one search among the sorted outputs.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.sparse.keys import (
    lower_bound,
    pack_hi,
    pack_keys,
    row_starts,
    sort_keys,
    sort_rows,
    unique_slots,
    unpack_hi,
)
from voxelkp_jax.sparse.saved import kept_index
from voxelkp_jax.sparse.tensor import SparseVoxels


def as_tuple(value: int | Sequence[int], num_dims: int, name: str) -> tuple[int, ...]:
    """Broadcasts an int to `num_dims` axes, or checks a per-axis sequence's length."""
    values = (int(value),) * num_dims if np.ndim(value) == 0 else tuple(int(v) for v in value)
    if len(values) != num_dims:
        raise ValueError(f"{name} {value!r} must have {num_dims} entries, one per spatial axis")
    return values


def kernel_map(x: SparseVoxels, out_coords: jax.Array, out_mask: jax.Array, *,
               kernel_size: Sequence[int], stride: Sequence[int], padding: Sequence[int],
               dilation: Sequence[int], num_lead_taps: int | None = None) -> jax.Array:
    """Input row read by each output site and tap: input `h = q * stride - padding + r * dilation`.

    Args:
      x: input voxels, capacity `cap`.
      out_coords: [M, 1 + D] int32 output sites (batch index first).
      out_mask: [M] bool, valid output sites.
      kernel_size, stride, padding, dilation: per-axis ints (D entries each).
      num_lead_taps: search only the first this many taps of the leading axes (row-major), giving
        the first `num_lead_taps * kernel_size[-1]` taps; all of them when None.
    Returns:
      [M, K] int32, K = prod(kernel_size) (or fewer, see `num_lead_taps`), row of `x` or `cap`
      where the input site is empty, outside the grid, or the output site is invalid.
    """
    cap, dims = x.capacity, x.num_dims
    kernel, stride, padding, dilation = (np.array(v) for v in
                                         (kernel_size, stride, padding, dilation))
    sorted_hi, sorted_lo, order = sort_rows(
        *pack_keys(x.coords[:, 0], x.coords[:, 1:], x.mask, x.spatial_shape, x.batch_size),
        x.spatial_shape, x.batch_size)

    lead_taps = np.array(list(itertools.product(*(range(k) for k in kernel[:-1]))), np.int32)
    lead_taps = lead_taps.reshape(-1, dims - 1)[:num_lead_taps]                      # [P, D - 1]
    lead = (out_coords[:, None, 1:dims] * stride[:-1] - padding[:-1]
            + lead_taps * dilation[:-1])                                             # [M, P, D - 1]
    inside = out_mask[:, None] & jnp.all((lead >= 0) & (lead < np.array(x.spatial_shape[:-1])), -1)
    batch = jnp.broadcast_to(out_coords[:, None, 0], inside.shape)
    query_hi = pack_hi(batch, lead, inside, x.spatial_shape, x.batch_size)          # [M, P]
    window_start = out_coords[:, -1] * stride[-1] - padding[-1]                      # [M]
    num_rows = x.batch_size * int(np.prod(x.spatial_shape[:-1]))
    first = lower_bound(sorted_lo, row_starts(sorted_hi, num_rows), jnp.where(inside, query_hi, 0),
                        jnp.clip(window_start, 0, x.spatial_shape[-1] - 1)[:, None],
                        max_row_length=min(x.spatial_shape[-1], cap))

    width = (kernel[-1] - 1) * dilation[-1] + 1
    window = jnp.minimum(first[..., None] + np.arange(width), cap - 1)              # [M, P, W]
    same_row = inside[..., None] & (sorted_hi[window] == query_hi[..., None])
    tap_x = window_start[:, None] + np.arange(kernel[-1]) * dilation[-1]            # [M, kx]
    hit = same_row[..., None] & (sorted_lo[window][..., None] == tap_x[:, None, None, :])
    row = jnp.max(jnp.where(hit, order[window][..., None], -1), axis=-2)             # [M, P, kx]
    return jnp.where(row < 0, cap, row).reshape(out_coords.shape[0], -1)


def half_neighbor_table(x: SparseVoxels, kernel_size: int | Sequence[int],
                        dilation: int | Sequence[int] = 1) -> jax.Array:
    """The taps before the centre of `neighbor_table`: [cap, K // 2] int32, its first columns.

    Those determine the rest: q's neighbour p at offset o has q as its neighbour at -o, so tap
    K - 1 - r holds the pairs of tap r reversed, and the centre is the row itself. Searching only
    the leading taps up to the centre's halves the search.
    """
    kernel = as_tuple(kernel_size, x.num_dims, "kernel_size")
    if any(k % 2 == 0 for k in kernel):
        raise ValueError(f"submanifold kernels must be odd, got {kernel}")
    dilation = as_tuple(dilation, x.num_dims, "dilation")
    num_lead_taps = math.prod(kernel[:-1]) // 2 + 1
    table = kernel_map(x, x.coords, x.mask, kernel_size=kernel, stride=(1,) * x.num_dims,
                       padding=tuple(k // 2 * d for k, d in zip(kernel, dilation, strict=True)),
                       dilation=dilation, num_lead_taps=num_lead_taps)
    return table[:, :math.prod(kernel) // 2]


def neighbor_table(x: SparseVoxels, kernel_size: int | Sequence[int],
                   dilation: int | Sequence[int] = 1) -> jax.Array:
    """Submanifold neighbours: [cap, K] int32, entry (q, r) = row at `q + (r - k // 2) * dilation`.

    `cap` marks an empty neighbour (or an invalid row q). Compute once per stage and pass to every
    `subm_conv` with this kernel and dilation. Built from `half_neighbor_table`: the centre is the
    row itself and the taps after it are the reversed pairs of the taps before it (a scatter).
    """
    half = half_neighbor_table(x, kernel_size, dilation)
    cap, num_half = half.shape
    rows = jnp.arange(cap, dtype=jnp.int32)
    # entry (p, r) = q where half[q, r] = p; empty entries go to a trash row
    reversed_pairs = jnp.full((cap + 1, num_half), cap, jnp.int32).at[
        half, jnp.arange(num_half)].set(jnp.broadcast_to(rows[:, None], half.shape))[:cap]
    centre = jnp.where(x.mask, rows, cap)
    return jnp.concatenate([half, centre[:, None], reversed_pairs[:, ::-1]], axis=1)


def output_shape(spatial_shape, kernel_size, stride, padding, dilation) -> tuple[int, ...]:
    """spconv's output extent per axis: `(in + 2p - d(k - 1) - 1) // s + 1`."""
    shape = tuple((n + 2 * p - d * (k - 1) - 1) // s + 1
                  for n, k, s, p, d in zip(spatial_shape, kernel_size, stride, padding, dilation,
                                           strict=True))
    if min(shape) < 1:
        raise ValueError(f"kernel {kernel_size} stride {stride} padding {padding} dilation "
                         f"{dilation} leaves no output on grid {tuple(spatial_shape)}")
    return shape


def strided_reach(kernel_size, stride, dilation) -> tuple[int, ...]:
    """Per axis, the most outputs of a regular sparse conv one input site reaches (one tap
    each): `(k - 1) * d // s + 1`. Their product bounds the conv's pairs per input row."""
    return tuple(int(r) for r in (np.array(kernel_size) - 1) * np.array(dilation)
                 // np.array(stride) + 1)


def _reach_candidates(x: SparseVoxels, kernel_size, stride, padding, dilation,
                      out_shape: Sequence[int]) -> tuple[jax.Array, jax.Array]:
    """The outputs each input row reaches, one per step of `strided_reach` (row-major):
    sites `q` [cap, J, D] int32 and whether each is one, [cap, J] bool.

    Per axis an input coordinate c reaches the outputs `(c + p) // s - j` for
    `j < (k - 1) * d // s + 1` that satisfy the tap equation `c = q*s - p + r*d`, `0 <= r < k`.
    """
    reach = strided_reach(kernel_size, stride, dilation)
    kernel, stride, padding, dilation = (np.array(v) for v in
                                         (kernel_size, stride, padding, dilation))
    steps = np.array(list(itertools.product(*(range(j) for j in reach))), np.int32)  # [J, D]
    shifted = x.coords[:, None, 1:] + padding                                       # [cap, 1, D]
    q = shifted // stride - steps                                                    # [cap, J, D]
    offset = shifted - q * stride
    valid = x.mask[:, None] & jnp.all(
        (q >= 0) & (q < np.array(out_shape)) & (offset % dilation == 0)
        & (offset // dilation < kernel), axis=-1)
    return q, valid


def strided_output_sites(x: SparseVoxels, *, kernel_size, stride, padding, dilation,
                         out_shape: Sequence[int], out_capacity: int
                         ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Active outputs of a regular sparse conv: sites `q` with an active `h = q*s - p + r*d`.

    Every output an input reaches (`_reach_candidates`) is listed, sorted (keys only, see
    `sort_keys`) and de-duplicated.

    Returns:
      coords: [out_capacity, 1 + D] int32, sorted by (b, z, y, x), zero on padding rows.
      mask: [out_capacity] bool.
      overflow: int32 scalar, active output sites that did not fit `out_capacity`.
    """
    q, valid = _reach_candidates(x, kernel_size, stride, padding, dilation, out_shape)
    batch = jnp.broadcast_to(x.coords[:, None, 0], valid.shape)
    sorted_hi, sorted_lo = sort_keys(
        *(k.reshape(-1) for k in pack_keys(batch, q, valid, out_shape, x.batch_size)),
        out_shape, x.batch_size)
    slot, is_first, num_unique = unique_slots(sorted_hi, sorted_lo, out_capacity)
    rows = jnp.concatenate([unpack_hi(sorted_hi, out_shape), sorted_lo[:, None]], axis=1)
    coords = jnp.zeros((out_capacity, rows.shape[1]), jnp.int32).at[
        jnp.where(is_first, slot, out_capacity)].set(rows, mode="drop")
    mask = jnp.arange(out_capacity) < num_unique
    return (*kept_index((coords, mask)), jnp.maximum(num_unique - out_capacity, 0))


def reach_taps(kernel_size, stride, dilation) -> np.ndarray:
    """[G, J] int32: the tap through which an input row of residue class g reaches the output of
    its j-th reach step (`_reach_candidates`), -1 where that step reaches none.

    An input's residue class is `(c + p) mod s` per axis, numbered row-major (G = prod(stride)
    classes); within a class the offset `c - q*s + p` of the j-th step, and so its tap, is the
    same for every input. Taps are numbered as in `kernel_map`.
    """
    reach = strided_reach(kernel_size, stride, dilation)
    kernel, stride, dilation = (np.array(v) for v in (kernel_size, stride, dilation))
    residues = np.array(list(itertools.product(*(range(s) for s in stride))))       # [G, D]
    steps = np.array(list(itertools.product(*(range(j) for j in reach))))          # [J, D]
    offset = residues[:, None] + steps * stride                                   # [G, J, D]
    valid = np.all((offset % dilation == 0) & (offset // dilation < kernel), axis=-1)
    tap = np.ravel_multi_index(tuple(np.moveaxis(np.minimum(offset // dilation, kernel - 1),
                                                 -1, 0)), tuple(kernel))
    return np.where(valid, tap, -1).astype(np.int32)


class ReachMap(NamedTuple):
    """A regular sparse conv's pairs listed from the input side: each input row reaches at most
    J = prod(`strided_reach`) outputs (27 for k5 s2), where the output side has K taps per
    output row (125).

    Attributes:
      out_rows: [cap, J] int32, the output row input row i reaches at its j-th reach step, M
        (the output capacity) where it reaches none.
      order: [cap] int32, the input rows sorted by residue class (`reach_taps`), then by
        (b, z, y, x); within a class that is also the order of the outputs each step reaches.
      class_start: [G + 1] int32, where each class starts in `order`, and its end.
    """

    out_rows: jax.Array
    order: jax.Array
    class_start: jax.Array


def reach_map(x: SparseVoxels, out_coords: jax.Array, out_mask: jax.Array, *, kernel_size,
              stride, padding, dilation) -> ReachMap:
    """The pairs of a regular sparse conv from `x` to the outputs of `strided_output_sites`.

    Each reached site is looked up among the outputs (sorted, valid rows first, as
    `strided_output_sites` writes them) with one binary search within its (b, z, y) row, so the
    map costs `cap * J` searches and `[cap, J]` arrays, where `kernel_map`'s output-side
    [M, K] map for the same pairs is K/J x M/cap larger (125/27 x 1.7 = 7.7 x for k5 s2 at the
    paper's conv2: 500k outputs of 300k inputs). J counts every reach step, also those a
    dilation skips, so a dilated stride-1 regular conv is better served by `kernel_map`.

    Args:
      x: input voxels, capacity `cap`.
      out_coords: [M, 1 + D] int32 output sites, sorted by (b, z, y, x), valid rows first.
      out_mask: [M] bool.
      kernel_size, stride, padding, dilation: per-axis ints (D entries each).
    """
    geometry = (kernel_size, stride, padding, dilation)
    out_shape = output_shape(x.spatial_shape, *geometry)
    num_outputs = out_coords.shape[0]
    q, valid = _reach_candidates(x, *geometry, out_shape)
    out_hi, out_lo = pack_keys(out_coords[:, 0], out_coords[:, 1:], out_mask, out_shape,
                               x.batch_size)
    starts = row_starts(out_hi, x.batch_size * int(np.prod(out_shape[:-1])))
    batch = jnp.broadcast_to(x.coords[:, None, 0], valid.shape)
    query_hi = jnp.where(valid, pack_hi(batch, q[..., :-1], valid, out_shape, x.batch_size), 0)
    position = lower_bound(out_lo, starts, query_hi, q[..., -1],
                           max_row_length=min(out_shape[-1], num_outputs))
    found = (valid & (position < starts[query_hi + 1])
             & (out_lo[jnp.minimum(position, num_outputs - 1)] == q[..., -1]))
    out_rows = jnp.where(found, position, num_outputs).astype(jnp.int32)

    _, _, key_order = sort_rows(
        *pack_keys(x.coords[:, 0], x.coords[:, 1:], x.mask, x.spatial_shape, x.batch_size),
        x.spatial_shape, x.batch_size)
    residue = (x.coords[key_order, 1:] + np.array(padding)) % np.array(stride)   # [cap, D]
    group = jnp.zeros(x.capacity, jnp.int32)
    for axis, s in enumerate(stride):
        group = group * s + residue[:, axis]
    # a stable partition of the key order by class: a running count per class, no sort
    member = group[:, None] == np.arange(math.prod(stride))                        # [cap, G]
    rank = jnp.cumsum(member, axis=0, dtype=jnp.int32)
    class_start = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(rank[-1])]).astype(
        jnp.int32)
    slot = class_start[group] + jnp.take_along_axis(rank, group[:, None], 1)[:, 0] - 1
    order = jnp.zeros(x.capacity, jnp.int32).at[slot].set(key_order, unique_indices=True)
    return ReachMap(out_rows, order, class_start)
