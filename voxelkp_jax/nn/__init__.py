"""Flax modules over `voxelkp_jax.sparse`: the layers VoxelKP is built from (docs/design.md,
Network). Parameters live here; the sparse arithmetic stays in `sparse`."""

from voxelkp_jax.nn.attention import AttentionBlock, BoxSelfAttention, StratifiedSelfAttention
from voxelkp_jax.nn.bev import BEV_MODES, BEVFusion, HeightEncoding
from voxelkp_jax.nn.blocks import ResidualBlock, SelectiveKernelConv, SSKBlock, SubMBN
from voxelkp_jax.nn.conv import SparseConv, SubMConv, map_rows
from voxelkp_jax.nn.hybrid import PerVoxelMLP
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.nn.stage import BLOCK_KINDS, Stage

__all__ = [
    "BEV_MODES", "BLOCK_KINDS", "AttentionBlock", "BEVFusion", "BoxSelfAttention",
    "HeightEncoding", "MaskedBatchNorm", "NormFactory", "PerVoxelMLP", "ResidualBlock", "SSKBlock",
    "SelectiveKernelConv", "SparseConv", "Stage", "StratifiedSelfAttention", "SubMBN", "SubMConv",
    "map_rows",
]
