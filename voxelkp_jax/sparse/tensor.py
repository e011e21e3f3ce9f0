"""`SparseVoxels`: a batch of sparse voxel grids held as fixed-capacity padded arrays.

Rows are voxels. Valid rows have `mask` True; padding rows have `mask` False, zero features and zero
coordinates, and no operator ever reads them into a valid row. Capacity (the number of rows) is
static, so the number of valid voxels can change from step to step without recompiling.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class SparseVoxels:
    """Sparse voxels of `batch_size` samples on a grid of `spatial_shape`.

    Attributes:
      features: [cap, C] float, zero on padding rows.
      coords: [cap, 1 + D] int32, (b, z, y, x) for D = 3, (b, y, x) for D = 2; unique on valid rows.
      mask: [cap] bool, True for valid rows.
      spatial_shape: static grid extent, (z, y, x) or (y, x).
      batch_size: static number of samples B; valid rows have 0 <= b < B.
    """

    features: jax.Array
    coords: jax.Array
    mask: jax.Array
    spatial_shape: tuple[int, ...]
    batch_size: int

    @property
    def capacity(self) -> int:
        return self.features.shape[0]

    @property
    def num_dims(self) -> int:
        return len(self.spatial_shape)

    @property
    def num_channels(self) -> int:
        return self.features.shape[-1]

    def replace(self, **changes) -> SparseVoxels:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_coords(cls, coords, features, *, spatial_shape: Sequence[int], batch_size: int,
                    capacity: int) -> SparseVoxels:
        """Pads unpadded valid rows to `capacity`, keeping their order.

        Args:
          coords: [n, 1 + D] int, unique (b, z, y, x) / (b, y, x) rows inside the grid.
          features: [n, C] float.
          spatial_shape: (z, y, x) or (y, x).
          batch_size: B.
          capacity: number of rows of the result, >= n.
        Raises:
          ValueError: if n > capacity, or (for concrete inputs) a coordinate lies outside the grid.
        """
        spatial_shape = tuple(int(s) for s in spatial_shape)
        coords = jnp.asarray(coords, jnp.int32)
        features = jnp.asarray(features)
        chex.assert_rank([coords, features], 2)
        n = coords.shape[0]
        if coords.shape[1] != 1 + len(spatial_shape):
            raise ValueError(f"coords has {coords.shape[1]} columns; a {len(spatial_shape)}D grid "
                             f"needs 1 + {len(spatial_shape)} (batch index first)")
        if features.shape[0] != n:
            raise ValueError(f"{n} coordinate rows but {features.shape[0]} feature rows")
        if n > capacity:
            raise ValueError(f"{n} voxels do not fit capacity {capacity}; raise the capacity")
        if not isinstance(coords, jax.core.Tracer):
            _check_inside_grid(np.asarray(coords), spatial_shape, batch_size)
        pad = capacity - n
        return cls(
            features=jnp.pad(features, ((0, pad), (0, 0))),
            coords=jnp.pad(coords, ((0, pad), (0, 0))),
            mask=jnp.arange(capacity) < n,
            spatial_shape=spatial_shape,
            batch_size=int(batch_size),
        )


jax.tree_util.register_dataclass(SparseVoxels, data_fields=["features", "coords", "mask"],
                                 meta_fields=["spatial_shape", "batch_size"])


def _check_inside_grid(coords: np.ndarray, spatial_shape: tuple[int, ...], batch_size: int) -> None:
    upper = np.array((batch_size,) + spatial_shape)
    outside = np.any((coords < 0) | (coords >= upper), axis=1)
    if outside.any():
        row = int(np.argmax(outside))
        raise ValueError(f"{int(outside.sum())} coordinate rows lie outside batch x grid "
                         f"{tuple(upper)}, first row {row}: {coords[row].tolist()}")


def to_dense(x: SparseVoxels) -> jax.Array:
    """Zero-filled dense grid: [B, *spatial_shape, C], valid rows written at their coordinates."""
    index = tuple(jnp.where(x.mask, x.coords[:, a], x.batch_size if a == 0 else 0)
                  for a in range(1 + x.num_dims))
    dense = jnp.zeros((x.batch_size, *x.spatial_shape, x.num_channels), x.features.dtype)
    return dense.at[index].add(x.features, mode="drop")


def concatenate(xs: Sequence[SparseVoxels]) -> SparseVoxels:
    """Stacks the rows of tensors on the same grid: capacity = sum of capacities, order kept."""
    if not xs:
        raise ValueError("concatenate needs at least one SparseVoxels")
    first = xs[0]
    for x in xs[1:]:
        if (x.spatial_shape, x.batch_size, x.num_channels) != (
                first.spatial_shape, first.batch_size, first.num_channels):
            raise ValueError(
                "concatenate needs equal spatial_shape, batch_size and channels; got "
                f"{(first.spatial_shape, first.batch_size, first.num_channels)} and "
                f"{(x.spatial_shape, x.batch_size, x.num_channels)}")
    return first.replace(features=jnp.concatenate([x.features for x in xs]),
                         coords=jnp.concatenate([x.coords for x in xs]),
                         mask=jnp.concatenate([x.mask for x in xs]))
