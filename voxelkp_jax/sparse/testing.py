"""Test support: random sparse voxels and the dense-convolution oracle they are checked against."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from voxelkp_jax.sparse.tensor import SparseVoxels, to_dense


def random_voxels(seed: int, *, spatial_shape: Sequence[int], batch_size: int, num_active: int,
                  capacity: int, channels: int) -> SparseVoxels:
    """`num_active` distinct random sites per sample, rows shuffled among `capacity` rows.

    Padding rows get random features and coordinates on purpose (the contract says zeros): they
    prove that no operator reads padding rows.
    """
    rng = np.random.default_rng(seed)
    spatial_shape = tuple(spatial_shape)
    if batch_size * num_active > capacity:
        raise ValueError("capacity too small for the requested active sites")
    coords = []
    for b in range(batch_size):
        linear = rng.choice(int(np.prod(spatial_shape)), size=num_active, replace=False)
        sites = np.unravel_index(linear, spatial_shape)
        coords.append(np.column_stack([np.full(num_active, b), *sites]))
    coords = np.concatenate(coords)
    rows = rng.permutation(capacity)[:len(coords)]
    all_coords = rng.integers(0, 3, size=(capacity, 1 + len(spatial_shape)))
    all_coords[rows] = coords
    mask = np.zeros(capacity, bool)
    mask[rows] = True
    features = rng.normal(size=(capacity, channels)).astype(np.float32)
    return SparseVoxels(jnp.asarray(features), jnp.asarray(all_coords, jnp.int32),
                        jnp.asarray(mask), spatial_shape, batch_size)


def dense_conv(x: SparseVoxels, features: jax.Array, weight: jax.Array, *, stride: Sequence[int],
               padding: Sequence[int], dilation: Sequence[int]) -> jax.Array:
    """`lax.conv_general_dilated` on the zero-filled grid of x with `features`: [B, *out, C_out]."""
    dims = {2: "NHWC", 3: "NDHWC"}[x.num_dims]
    kernel_dims = dims[1:-1] + "IO"
    dense = to_dense(x.replace(features=features))
    return lax.conv_general_dilated(dense, weight, window_strides=tuple(stride),
                                    padding=[(p, p) for p in padding], rhs_dilation=tuple(dilation),
                                    dimension_numbers=(dims, kernel_dims, dims),
                                    precision=lax.Precision.HIGHEST)


def read_sites(dense: jax.Array, coords: jax.Array) -> jax.Array:
    """dense [B, *shape, C] at coords [M, 1 + D] -> [M, C]."""
    return dense[tuple(coords[:, a] for a in range(coords.shape[1]))]
