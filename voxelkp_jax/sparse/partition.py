"""Box partitions of a sparse voxel set, for attention inside non-overlapping boxes.

A box is a block of `box_size` voxels of the stage's grid; box index = coordinate // box_size per
axis, together with the batch index, so boxes never span two samples. The partition packs the voxels
of each non-empty box into one row of a `[num_boxes, box_volume]` table, a voxel at its cell inside
the box. Box attention then runs as dense masked attention over each table row, which is exactly a
softmax over the variable-size set of that box's voxels (a segment softmax), without a pair list
whose length depends on the data. The table depends only on the voxel set, not on row order, and is
computed once per stage.

Both bounds are static and exact, so nothing can overflow: a stage has at most
min(capacity, number of boxes in the grid) non-empty boxes, and a box holds at most `box_volume`
voxels.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp

from voxelkp_jax.sparse import keys
from voxelkp_jax.sparse.saved import kept_index


@dataclasses.dataclass(frozen=True)
class BoxPartition:
    """Voxels grouped by box.

    Attributes:
      box_ids: [cap] int32, compact box id in [0, num_boxes) of each valid row (the segment id);
        `num_boxes` on padding rows. Ids follow the (b, z, y, x) order of the boxes.
      cells: [cap] int32, the row's cell inside its box, in [0, box_volume) (0 on padding rows).
      table: [num_boxes, box_volume] int32, the row held by each cell of each box; `cap` where the
        cell is empty (and for every cell of unused box slots).
      box_shape: static box extent per axis after clipping to the grid.
    """

    box_ids: jax.Array
    cells: jax.Array
    table: jax.Array
    box_shape: tuple[int, ...]

    @property
    def num_boxes(self) -> int:
        return self.table.shape[0]

    @property
    def box_volume(self) -> int:
        return self.table.shape[1]

    def gather(self, values: jax.Array) -> jax.Array:
        """Packs per-row values [cap, ...] into [num_boxes, box_volume, ...], zero in empty
        cells."""
        return jnp.take(values, self.table, axis=0, mode="fill", fill_value=0)

    def scatter(self, packed: jax.Array) -> jax.Array:
        """Reads packed values [num_boxes, box_volume, ...] back to rows [cap, ...], zero on
        padding."""
        return packed.at[self.box_ids, self.cells].get(mode="fill", fill_value=0)


jax.tree_util.register_dataclass(BoxPartition, data_fields=["box_ids", "cells", "table"],
                                 meta_fields=["box_shape"])


@dataclasses.dataclass(frozen=True)
class StratifiedPartition:
    """Dense boxes plus pooled cells in larger windows, the key sets of stratified attention.

    Attributes:
      boxes: the dense partition (each voxel's own box).
      pooled_ids: [cap] int32, id in [0, num_pooled) of the `pool_stride`-sized cell holding each
      valid
        row; `num_pooled` on padding rows. Pooled features are means over these cells.
      pooled_windows: a BoxPartition of the pooled cells (as rows) by window.
      window_of_box: [num_boxes] int32, the window containing each dense box (windows are whole
      multiples
        of boxes, so a box lies in exactly one); `pooled_windows.num_boxes` for unused box slots.
    """

    boxes: BoxPartition
    pooled_ids: jax.Array
    pooled_windows: BoxPartition
    window_of_box: jax.Array

    @property
    def num_pooled(self) -> int:
        return self.pooled_windows.box_ids.shape[0]


jax.tree_util.register_dataclass(
    StratifiedPartition, data_fields=["boxes", "pooled_ids", "pooled_windows", "window_of_box"],
    meta_fields=[])


def box_partition(coords: jax.Array, mask: jax.Array, *, spatial_shape: Sequence[int],
                  batch_size: int, box_size: Sequence[int]) -> BoxPartition:
    """Partitions valid rows into non-overlapping boxes of `box_size` voxels.

    Args:
      coords: [cap, 1 + D] int32, (b, z, y, x) or (b, y, x); unique on valid rows.
      mask: [cap] bool.
      spatial_shape: static grid extent (D values).
      batch_size: static B.
      box_size: box extent in voxels per axis (D positive ints); clipped to the grid.
    Returns:
      The BoxPartition.
    """
    spatial_shape = tuple(int(s) for s in spatial_shape)
    num_dims = len(spatial_shape)
    chex.assert_shape(coords, (None, 1 + num_dims))
    chex.assert_shape(mask, (coords.shape[0],))
    box_shape = tuple(min(int(b), s) for b, s in zip(box_size, spatial_shape, strict=True))
    if min(box_shape) < 1:
        raise ValueError(f"box_size must be positive per axis, got {tuple(box_size)}")
    grid = tuple(math.ceil(s / b) for s, b in zip(spatial_shape, box_shape, strict=True))
    capacity = coords.shape[0]
    num_boxes = min(capacity, batch_size * math.prod(grid))

    spatial = coords[:, 1:]
    box_coords = spatial // jnp.array(box_shape, jnp.int32)
    hi, lo = keys.pack_keys(coords[:, 0], box_coords, mask, grid, batch_size)
    sorted_hi, sorted_lo, order = keys.sort_by_keys(hi, lo)
    sorted_ids, _, _ = keys.unique_slots(sorted_hi, sorted_lo, num_boxes)
    box_ids = jnp.zeros(capacity, jnp.int32).at[order].set(sorted_ids)

    inside = spatial % jnp.array(box_shape, jnp.int32)
    cells = jnp.zeros(capacity, jnp.int32)
    for axis, extent in enumerate(box_shape):
        cells = cells * extent + inside[:, axis]
    cells = jnp.where(mask, cells, 0)
    table = jnp.full((num_boxes, math.prod(box_shape)), capacity, jnp.int32).at[box_ids, cells].set(
        jnp.arange(capacity, dtype=jnp.int32), mode="drop")
    return kept_index(BoxPartition(box_ids=box_ids, cells=cells, table=table,
                                   box_shape=box_shape))


def stratified_partition(coords: jax.Array, mask: jax.Array, *, spatial_shape: Sequence[int],
                         batch_size: int, box_size: Sequence[int], window_size: Sequence[int],
                         pool_stride: int) -> StratifiedPartition:
    """Dense boxes of `box_size` and, per box, the `pool_stride`-pooled cells of its larger window.

    Args:
      coords, mask, spatial_shape, batch_size, box_size: as for `box_partition`.
      window_size: the wider window per axis, in voxels; each a multiple of `box_size` and of
        `pool_stride` on that axis.
      pool_stride: edge of the pooled cells, in voxels.
    Returns:
      The StratifiedPartition.
    """
    spatial_shape = tuple(int(s) for s in spatial_shape)
    for box, window in zip(box_size, window_size, strict=True):
        if window % box or window % pool_stride:
            raise ValueError(f"window_size {tuple(window_size)} must be a multiple of box_size "
                             f"{tuple(box_size)} and of pool_stride {pool_stride} on every axis")
    boxes = box_partition(coords, mask, spatial_shape=spatial_shape, batch_size=batch_size,
                          box_size=box_size)
    capacity = coords.shape[0]
    pooled_shape = tuple(math.ceil(s / pool_stride) for s in spatial_shape)
    pooled_coords = jnp.concatenate([coords[:, :1], coords[:, 1:] // pool_stride], axis=1)
    hi, lo = keys.pack_keys(pooled_coords[:, 0], pooled_coords[:, 1:], mask, pooled_shape,
                            batch_size)
    sorted_hi, sorted_lo, order = keys.sort_by_keys(hi, lo)
    sorted_ids, _, _ = keys.unique_slots(sorted_hi, sorted_lo, capacity)
    pooled_ids = jnp.zeros(capacity, jnp.int32).at[order].set(sorted_ids)

    cell_coords = jnp.zeros_like(coords).at[pooled_ids].set(pooled_coords, mode="drop")
    cell_mask = jnp.zeros(capacity, bool).at[pooled_ids].set(True, mode="drop")
    # A window at least as wide as the grid is clipped to the whole pooled grid, so boxes still
    # nest.
    pooled_windows = box_partition(
        cell_coords, cell_mask, spatial_shape=pooled_shape, batch_size=batch_size,
        box_size=tuple(w // pool_stride for w in window_size))
    window_of_row = pooled_windows.box_ids.at[pooled_ids].get(
        mode="fill", fill_value=pooled_windows.num_boxes)
    window_of_box = jnp.full(boxes.num_boxes, pooled_windows.num_boxes, jnp.int32).at[
        boxes.box_ids].set(window_of_row, mode="drop")
    return kept_index(StratifiedPartition(boxes=boxes, pooled_ids=pooled_ids,
                                          pooled_windows=pooled_windows,
                                          window_of_box=window_of_box))
