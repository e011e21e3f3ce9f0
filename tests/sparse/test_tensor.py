"""SparseVoxels construction, dense conversion, concatenation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxelkp_jax import sparse


def _example():
    coords = np.array([[0, 1, 2, 3], [1, 0, 0, 0], [0, 2, 1, 0]])
    features = np.arange(6.0).reshape(3, 2)
    return sparse.SparseVoxels.from_coords(coords, features, spatial_shape=(3, 4, 5), batch_size=2,
                                           capacity=5)


def test_from_coords_pads_and_to_dense_places_rows():
    x = _example()
    assert (x.capacity, x.num_dims, x.num_channels) == (5, 3, 2)
    np.testing.assert_array_equal(x.mask, [True, True, True, False, False])
    assert not x.features[3:].any()
    dense = np.asarray(sparse.to_dense(x))
    assert dense.shape == (2, 3, 4, 5, 2)
    np.testing.assert_array_equal(dense[0, 1, 2, 3], [0, 1])
    np.testing.assert_array_equal(dense[1, 0, 0, 0], [2, 3])
    np.testing.assert_array_equal(dense[0, 2, 1, 0], [4, 5])
    assert dense.sum() == 15


def test_sparse_voxels_is_a_pytree_with_static_shape():
    x = _example()
    leaves, tree = jax.tree_util.tree_flatten(x)
    assert len(leaves) == 3
    y = jax.jit(lambda v: v.replace(features=v.features * 2))(x)
    assert y.spatial_shape == (3, 4, 5) and y.batch_size == 2
    assert jax.tree_util.tree_unflatten(tree, leaves).spatial_shape == x.spatial_shape


def test_concatenate_stacks_rows():
    x = _example()
    both = sparse.concatenate([x, x])
    assert both.capacity == 10
    np.testing.assert_array_equal(both.coords[5:], x.coords)
    with pytest.raises(ValueError, match="equal spatial_shape"):
        sparse.concatenate([x, x.replace(spatial_shape=(3, 4, 6))])


@pytest.mark.parametrize("coords,message", [
    (np.zeros((6, 4)), "capacity"), (np.array([[0, 3, 0, 0]]), "outside"),
    (np.array([[2, 0, 0, 0]]), "outside"), (np.zeros((2, 3)), "columns"),
])
def test_from_coords_rejects_bad_rows(coords, message):
    with pytest.raises(ValueError, match=message):
        sparse.SparseVoxels.from_coords(coords, jnp.ones((len(coords), 2)), spatial_shape=(3, 4, 5),
                                        batch_size=2, capacity=5)
