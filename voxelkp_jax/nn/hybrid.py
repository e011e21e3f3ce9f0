"""Hybrid feature learning: a per-voxel MLP branch beside a stage's blocks
(docs/design.md, Network)."""

from __future__ import annotations

import flax.linen as nn

from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.sparse import SparseVoxels


class PerVoxelMLP(nn.Module):
    """`num_layers` x (Linear C->C, BN, ReLU) on each voxel alone; the stage adds it to its blocks'
    output (no activation after the sum). The Linear has a bias only with `use_bias` (the
    release's nn.Linear keeps its default bias although BN follows)."""

    num_layers: int = 3
    norm: NormFactory = MaskedBatchNorm
    use_bias: bool = False

    @nn.compact
    def __call__(self, x: SparseVoxels, *, train: bool) -> SparseVoxels:
        """x: [cap, C] -> [cap, C]."""
        features = x.features
        for i in range(self.num_layers):
            features = nn.Dense(x.num_channels, use_bias=self.use_bias, name=f"linear{i}")(features)
            features = nn.relu(self.norm(name=f"bn{i}")(features, x.mask, train=train))
        return x.replace(features=features)
