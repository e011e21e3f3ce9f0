"""Voxel keys: (b, z, y, x) order, sorting and binary search without int64.

A coordinate row packs into two int32 keys, `hi` = linear index of (b, all axes but the last) and
`lo` = the last axis, compared lexicographically. A single packed int32 would overflow on the Waymo
grid (61 x 1504 x 1504) at 16 samples; the pair only when B * 61 * 1504 reaches 2^31 (23,000
samples), which `pack_keys` checks statically. Invalid rows get `INVALID_KEY` in both halves, so
they sort after every valid row.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

INVALID_KEY = np.iinfo(np.int32).max


def pack_hi(batch: jax.Array, leading: jax.Array, valid: jax.Array, spatial_shape: Sequence[int],
            batch_size: int) -> jax.Array:
    """High key of (batch, *leading): [...] int32, INVALID_KEY where not valid.

    Args:
      batch: [...] int32 batch index.
      leading: [..., D - 1] int32 coordinates on all axes but the last, inside the grid where
        `valid`.
      valid: [...] bool.
    """
    extent = int(np.prod(spatial_shape[:-1], dtype=np.int64))
    if batch_size * extent >= INVALID_KEY:
        raise ValueError(f"batch size {batch_size} x grid {tuple(spatial_shape)} is too large for "
                         f"int32 voxel keys; split the batch")
    hi = batch
    for axis, size in enumerate(spatial_shape[:-1]):
        hi = hi * size + leading[..., axis]
    return jnp.where(valid, hi, INVALID_KEY).astype(jnp.int32)


def pack_keys(batch: jax.Array, coords: jax.Array, valid: jax.Array, spatial_shape: Sequence[int],
              batch_size: int) -> tuple[jax.Array, jax.Array]:
    """Keys (hi, lo) of (batch, *coords) rows, coords [..., D]; [...] int32 each, INVALID_KEY where
    not valid."""
    return (pack_hi(batch, coords[..., :-1], valid, spatial_shape, batch_size),
            jnp.where(valid, coords[..., -1], INVALID_KEY).astype(jnp.int32))


def sort_by_keys(hi: jax.Array, lo: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Sorts [n] keys: (sorted hi, sorted lo, order), `order` [n] int32 the source rows."""
    return lax.sort((hi, lo, jnp.arange(hi.shape[0], dtype=jnp.int32)), num_keys=2)


def _fits_one_key(spatial_shape: Sequence[int], batch_size: int) -> bool:
    return batch_size * int(np.prod(spatial_shape, dtype=np.int64)) < INVALID_KEY


def _sort_packed(hi: jax.Array, lo: jax.Array, width: int, *payload: jax.Array) -> tuple:
    packed, *payload = lax.sort((jnp.where(hi == INVALID_KEY, INVALID_KEY, hi * width + lo),
                                 *payload), num_keys=1)
    valid = packed != INVALID_KEY
    return (jnp.where(valid, packed // width, INVALID_KEY),
            jnp.where(valid, packed % width, INVALID_KEY), *payload)


def sort_keys(hi: jax.Array, lo: jax.Array, spatial_shape: Sequence[int], batch_size: int
              ) -> tuple[jax.Array, jax.Array]:
    """Sorts keys [n] without their source order: (sorted hi, sorted lo).

    XLA sorts a single int32 operand several times faster than a lexicographic pair (0.12 s against
    0.63 s for 2.4M keys on 2 CPU cores), so when B * prod(spatial_shape) fits int32 the pair is
    packed into one key for the sort.
    """
    if not _fits_one_key(spatial_shape, batch_size):
        return lax.sort((hi, lo), num_keys=2)
    return _sort_packed(hi, lo, spatial_shape[-1])


def _partition_sorted(hi: jax.Array, lo: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`sort_by_keys` of keys whose valid rows are already in order: the valid rows move to the
    front (keeping their order) and the invalid ones after them, a scatter instead of a sort.
    Invalid rows are those with `hi == INVALID_KEY` (`pack_keys` gives them INVALID_KEY in both
    halves)."""
    valid = hi != INVALID_KEY
    num_valid = jnp.sum(valid, dtype=jnp.int32)
    position = jnp.where(valid, jnp.cumsum(valid, dtype=jnp.int32) - 1,
                         num_valid + jnp.cumsum(~valid, dtype=jnp.int32) - 1)
    order = jnp.zeros_like(hi).at[position].set(jnp.arange(hi.shape[0], dtype=jnp.int32),
                                                unique_indices=True)
    return hi[order], lo[order], order


def _in_order(hi: jax.Array, lo: jax.Array) -> jax.Array:
    """Whether the valid rows' keys never decrease down the rows (invalid rows in between or not):
    bool scalar."""
    valid = hi != INVALID_KEY
    # the previous valid row's keys, found by carrying its index down the rows
    previous = lax.cummax(jnp.where(valid, jnp.arange(hi.shape[0], dtype=jnp.int32), -1))
    previous = jnp.concatenate([jnp.full((1,), -1, jnp.int32), previous[:-1]])
    prev_hi, prev_lo = hi[jnp.maximum(previous, 0)], lo[jnp.maximum(previous, 0)]
    ordered = (prev_hi < hi) | ((prev_hi == hi) & (prev_lo <= lo))
    return jnp.all(~valid | (previous < 0) | ordered)


def sort_rows(hi: jax.Array, lo: jax.Array, spatial_shape: Sequence[int], batch_size: int
              ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`sort_by_keys` with the pair packed into one key where it fits, as in `sort_keys` (about
    twice as fast on 82k rows); rows with equal keys come in no particular order.

    Voxels usually arrive in order already (the voxelizer and the strided convs write their rows
    sorted, a batch's frames one after another, padding between them): then only the padding
    rows move, without a sort (on a dense 85k-voxel frame 1 ms against 15 ms). Which way it goes
    is decided on the device, so any rows are sorted correctly.
    """
    order = jnp.arange(hi.shape[0], dtype=jnp.int32)
    if not _fits_one_key(spatial_shape, batch_size):
        sort = lambda hi, lo: lax.sort((hi, lo, order), num_keys=2)
    else:
        sort = lambda hi, lo: _sort_packed(hi, lo, spatial_shape[-1], order)
    if hi.shape[0] < 2:
        return sort(hi, lo)
    return lax.cond(_in_order(hi, lo), _partition_sorted, sort, hi, lo)


def unpack_hi(hi: jax.Array, spatial_shape: Sequence[int]) -> jax.Array:
    """Inverse of `pack_hi` on valid keys: [...] -> [..., D] (batch, all axes but the last)."""
    columns = []
    for size in reversed(spatial_shape[:-1]):
        columns.append(hi % size)
        hi = hi // size
    return jnp.stack([hi, *reversed(columns)], axis=-1)


def row_starts(sorted_hi: jax.Array, num_rows: int) -> jax.Array:
    """[num_rows + 1] int32: position of the first sorted key with hi >= h, for every h.

    Keys sharing `hi` (one x-row of one sample) are contiguous once sorted, so this directory turns
    a search over all keys into a search within one row. It is dense over (b, z, y) only: 92k
    entries per sample on the Waymo grid.
    """
    counts = jnp.zeros((num_rows,), jnp.int32).at[sorted_hi].add(1, mode="drop")
    return jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts, dtype=jnp.int32)])


def lower_bound(sorted_lo: jax.Array, row_start: jax.Array, hi: jax.Array, lo: jax.Array,
                max_row_length: int) -> jax.Array:
    """Position of the first sorted key >= (hi, lo), searching only row `hi`.

    Args:
      sorted_lo: [n] int32 low keys in sorted order.
      row_start: [num_rows + 1] from `row_starts`.
      hi: [...] int32 valid high keys (< num_rows); lo: int32, broadcastable to `hi`.
      max_row_length: static bound on the keys per row (the grid's last extent).
    Returns:
      [...] int32 in [row_start[hi], row_start[hi + 1]].
    """
    begin, end = row_start[hi], row_start[hi + 1]
    levels = max(int(max_row_length).bit_length(), 1)

    def halve(level, pos):
        candidate = pos + (1 << (levels - 1 - level))
        less = sorted_lo[jnp.minimum(candidate, end) - 1] < lo
        return jnp.where((candidate <= end) & less, candidate, pos)

    return lax.fori_loop(0, levels, halve, begin)


def unique_slots(sorted_hi: jax.Array, sorted_lo: jax.Array, capacity: int
                 ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Gives each sorted row the output row of its distinct key, keeping the first `capacity` keys.

    Args:
      sorted_hi, sorted_lo: [n] int32 keys in sorted order (invalid rows last).
      capacity: number of output rows.
    Returns:
      slot: [n] int32 output row in [0, capacity), or `capacity` for invalid or dropped rows.
      is_first: [n] bool, True on the first row of each kept key.
      num_unique: int32 scalar, number of distinct valid keys (kept or not).
    """
    valid = sorted_hi != INVALID_KEY
    differs = (sorted_hi != jnp.roll(sorted_hi, 1)) | (sorted_lo != jnp.roll(sorted_lo, 1))
    is_new = valid & differs.at[0].set(True)
    rank = jnp.cumsum(is_new, dtype=jnp.int32) - 1
    kept = valid & (rank < capacity)
    return jnp.where(kept, rank, capacity), is_new & kept, jnp.sum(is_new, dtype=jnp.int32)
