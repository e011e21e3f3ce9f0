"""The 2D neck between the BEV and the heads (docs/design.md, Network)."""

from __future__ import annotations

import flax.linen as nn

from voxelkp_jax import sparse
from voxelkp_jax.nn.conv import SparseConv, SubMConv
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.sparse import SparseVoxels


class Neck(nn.Module):
    """Regular sparse conv k3 s1 p1 (no bias; it dilates the active set), BN, ReLU, then SubM k3
    with bias, BN, ReLU. Returns (voxels, overflow, the 3x3 neighbour table of the output sites)."""

    features: int
    out_capacity: int
    norm: NormFactory = MaskedBatchNorm

    @nn.compact
    def __call__(self, x: SparseVoxels, *, train: bool):
        y, overflow = SparseConv(self.features, 3, 1, 1, self.out_capacity, name="conv")(x)
        y = y.replace(features=nn.relu(self.norm(name="bn")(y.features, y.mask, train=train)))
        neighbors = sparse.neighbor_table(y, 3)
        y = SubMConv(self.features, 3, use_bias=True, name="subm")(y, neighbors)
        y = y.replace(features=nn.relu(self.norm(name="subm_bn")(y.features, y.mask, train=train)))
        self.sow("intermediates", "output", y)
        return y, overflow, neighbors
