"""BEV fusion modes against dense NumPy references on a three-scale pyramid."""

import jax
import numpy as np
import pytest

from voxelkp_jax.nn.bev import BEVFusion
from voxelkp_jax.nn.norm import BN_EPSILON
from voxelkp_jax.sparse import SparseVoxels

SHAPES = ((4, 8, 8), (2, 4, 4), (1, 2, 2))   # conv4, conv5, conv6 of a tiny grid
C, B = 3, 2


def pyramid(seed):
    rng = np.random.default_rng(seed)
    xs, dense = [], []
    for shape, n in zip(SHAPES, (40, 10, 4), strict=True):
        grid = np.zeros((B, *shape, C), np.float32)
        flat = rng.choice(B * np.prod(shape), size=n, replace=False)
        coords = np.column_stack(np.unravel_index(flat, (B, *shape))).astype(np.int32)
        features = rng.normal(size=(n, C)).astype(np.float32)
        grid[tuple(coords.T)] = features
        xs.append(SparseVoxels.from_coords(coords, features, spatial_shape=shape, batch_size=B,
                                           capacity=n + 5))
        dense.append(grid)
    return xs, dense


def run(mode, xs, features=C, weights=(1.0, 2.0, 3.0)):
    module = BEVFusion(mode, features, weights, out_capacity=120)
    variables = jax.jit(lambda xs: module.init(jax.random.key(0), xs, train=False))(xs)
    fused, overflow = jax.jit(lambda v, xs: module.apply(v, xs, train=False))(variables, xs)
    assert int(overflow) == 0
    return fused, variables.get("params", {})


def read_back(fused):
    """Dense grid of the fused rows, and a check that valid rows are sorted and unique."""
    mask = np.asarray(fused.mask)
    coords = np.asarray(fused.coords)[mask]
    keys = [tuple(c) for c in coords]
    assert keys == sorted(set(keys))
    grid = np.zeros((B, *fused.spatial_shape, fused.num_channels), np.float32)
    grid[tuple(coords.T)] = np.asarray(fused.features)[mask]
    return grid, set(keys)


def test_voxelnext_sums_over_z_at_scaled_positions_without_offsets():
    xs, dense = pyramid(0)
    fused, _ = run("voxelnext", xs)
    expected = np.zeros((B, 8, 8, C), np.float32)
    occupied = np.zeros((B, 8, 8), bool)
    for r, grid in enumerate(dense):
        s = 2 ** r
        expected[:, ::s, ::s][:, :grid.shape[2], :grid.shape[3]] += grid.sum(1)
        occupied[:, ::s, ::s][:, :grid.shape[2], :grid.shape[3]] |= np.any(grid != 0, axis=(1, 4))
    grid, keys = read_back(fused)
    np.testing.assert_allclose(grid, expected, rtol=1e-5, atol=1e-6)
    assert keys == {tuple(k) for k in np.argwhere(occupied)}


@pytest.mark.parametrize("weights", [(1.0, 2.0, 3.0), (1 / 3, 2 / 3, 1.0)])
def test_spatial_fusion_height_encodes_offsets_and_weights_each_scale(weights):
    xs, dense = pyramid(1)
    fused, params = run("spatial", xs, features=5, weights=weights)
    expected = np.zeros((B, 8, 8, 5), np.float32)
    occupied = np.zeros((B, 8, 8), bool)
    for r, grid in enumerate(dense):
        kernel = np.asarray(params[f"height{r}"]["conv"]["kernel"])[:, 0, 0]      # [Z, C, 5]
        encoded = np.einsum("bzyxc,zco->byxo", grid, kernel)
        # Eval-mode BN with fresh statistics (mean 0, var 1), then ReLU, on active columns only.
        active = np.any(grid != 0, axis=(1, 4))
        encoded = np.maximum(encoded / np.sqrt(1 + BN_EPSILON), 0) * active[..., None]
        s = 2 ** r
        expected[:, r::s, r::s][:, :grid.shape[2], :grid.shape[3]] += weights[r] * encoded
        occupied[:, r::s, r::s][:, :grid.shape[2], :grid.shape[3]] |= active
    grid, keys = read_back(fused)
    np.testing.assert_allclose(grid, expected, rtol=1e-4, atol=1e-5)
    assert keys == {tuple(k) for k in np.argwhere(occupied)}


def test_naive3d_aligns_all_three_axes_and_stays_3d():
    xs, dense = pyramid(2)
    fused, _ = run("naive3d", xs)
    assert fused.spatial_shape == SHAPES[0]
    expected = np.zeros((B, *SHAPES[0], C), np.float32)
    occupied = np.zeros((B, *SHAPES[0]), bool)
    for r, grid in enumerate(dense):
        s = 2 ** r
        target = expected[:, r::s, r::s, r::s][:, :grid.shape[1], :grid.shape[2], :grid.shape[3]]
        target += grid
        occupied[:, r::s, r::s, r::s][:, :grid.shape[1], :grid.shape[2], :grid.shape[3]] |= np.any(
            grid != 0, axis=-1)
    grid, keys = read_back(fused)
    np.testing.assert_allclose(grid, expected, rtol=1e-5, atol=1e-6)
    assert keys == {tuple(k) for k in np.argwhere(occupied)}
