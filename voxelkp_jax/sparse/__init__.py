"""Pure-JAX sparse voxel operators (the spconv replacement): padded fixed-capacity voxels, keys
sorted and searched instead of hash tables or dense grids, convolution as gathers over kernel
maps."""

from voxelkp_jax.sparse.conv import sparse_conv, subm_conv
from voxelkp_jax.sparse.neighbors import neighbor_table, output_shape
from voxelkp_jax.sparse.segment import bev_collapse, per_sample_mean, segment_softmax
from voxelkp_jax.sparse.tensor import SparseVoxels, concatenate, to_dense
from voxelkp_jax.sparse.voxelize import (
    VoxelizeStats,
    sparse_shape,
    voxel_index,
    voxelize,
    voxelize_batch,
)

__all__ = [
    "SparseVoxels", "VoxelizeStats", "bev_collapse", "concatenate", "neighbor_table",
    "output_shape", "per_sample_mean", "segment_softmax", "sparse_conv", "sparse_shape",
    "subm_conv", "to_dense", "voxel_index", "voxelize", "voxelize_batch",
]
