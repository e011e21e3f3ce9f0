"""Small random sparse tensors for the block and stage tests."""

import numpy as np

from voxelkp_jax.sparse import SparseVoxels


def random_voxels(seed: int, n_per_sample: int, capacity: int, channels: int = 8,
                  shape=(6, 10, 10), batch_size: int = 2) -> SparseVoxels:
    """`n_per_sample` distinct random sites in each of `batch_size` samples of a `shape` grid,
    with standard normal features [capacity, channels] (padding rows after the valid ones)."""
    rng = np.random.default_rng(seed)
    coords = []
    for b in range(batch_size):
        flat = rng.choice(np.prod(shape), size=n_per_sample, replace=False)
        coords.append(np.column_stack([np.full(n_per_sample, b), *np.unravel_index(flat, shape)]))
    coords = np.concatenate(coords)
    features = rng.normal(size=(len(coords), channels)).astype(np.float32)
    return SparseVoxels.from_coords(coords, features, spatial_shape=shape, batch_size=batch_size,
                                    capacity=capacity)
