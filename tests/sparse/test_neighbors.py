"""neighbor_table against brute force, on small grids and on the full Waymo grid."""

import jax
import numpy as np
import pytest

from voxelkp_jax import sparse
from voxelkp_jax.sparse.testing import random_voxels

WAYMO_SHAPE = (61, 1504, 1504)


def _brute_force(x, kernel, dilation):
    coords, mask = np.asarray(x.coords), np.asarray(x.mask)
    row_of = {tuple(c): i for i, c in enumerate(coords) if mask[i]}
    offsets = np.stack(np.meshgrid(*[np.arange(k) - k // 2 for k in kernel], indexing="ij"), -1)
    offsets = offsets.reshape(-1, len(kernel)) * np.array(dilation)
    table = np.full((x.capacity, len(offsets)), x.capacity)
    for q in np.flatnonzero(mask):
        for r, offset in enumerate(offsets):
            table[q, r] = row_of.get((coords[q, 0], *(coords[q, 1:] + offset)), x.capacity)
    return table


@pytest.mark.parametrize("shape,kernel,dilation", [
    ((9, 10, 11), (3, 3, 3), (1, 1, 1)), ((9, 10, 11), (5, 3, 5), (1, 2, 2)),
    ((17, 19), (3, 3), (2, 1)),
])
def test_neighbor_table_matches_brute_force(shape, kernel, dilation):
    x = random_voxels(0, spatial_shape=shape, batch_size=2, num_active=300, capacity=700,
                      channels=1)
    np.testing.assert_array_equal(jax.jit(sparse.neighbor_table, static_argnums=(1, 2))(
        x, kernel, dilation), _brute_force(x, kernel, dilation))


def test_neighbor_table_on_the_waymo_grid_with_more_samples_than_one_int32_key_allows():
    # 20 samples x 61 x 1504 x 1504 sites exceed 2^31: keys must not be a single packed int32
    rng = np.random.default_rng(1)
    centres = rng.integers(2, np.array(WAYMO_SHAPE) - 2, size=(40, 3))
    blobs = (centres[:, None] + rng.integers(-2, 3, size=(40, 12, 3))).reshape(-1, 3)
    coords = np.unique(np.column_stack([rng.integers(0, 20, len(blobs)), blobs]), axis=0)
    coords = coords[rng.permutation(len(coords))]
    x = sparse.SparseVoxels.from_coords(coords, np.ones((len(coords), 1)),
                                        spatial_shape=WAYMO_SHAPE, batch_size=20,
                                        capacity=len(coords) + 17)
    table = jax.jit(sparse.neighbor_table, static_argnums=1)(x, 3)
    np.testing.assert_array_equal(table, _brute_force(x, (3, 3, 3), (1, 1, 1)))
    assert (np.asarray(table) < x.capacity).sum() > len(coords), "the blobs have neighbours"


def test_even_kernels_are_rejected():
    x = random_voxels(0, spatial_shape=(5, 5), batch_size=1, num_active=3, capacity=4, channels=1)
    with pytest.raises(ValueError, match="odd"):
        sparse.neighbor_table(x, 2)
