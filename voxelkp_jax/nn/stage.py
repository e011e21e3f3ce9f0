"""A backbone stage: optional strided downsampling, then blocks sharing one set of neighbour tables
and
one box partition, with the hybrid MLP branch around the blocks (the downsampling conv stays
outside)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax import sparse
from voxelkp_jax.nn.attention import AttentionBlock
from voxelkp_jax.nn.blocks import ResidualBlock, SSKBlock
from voxelkp_jax.nn.conv import SparseConv
from voxelkp_jax.nn.hybrid import PerVoxelMLP
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.nn.remat import checkpointed
from voxelkp_jax.sparse import SparseVoxels
from voxelkp_jax.sparse.partition import box_partition, stratified_partition

BLOCK_KINDS = ("res", "ssk", "box", "stratified")


class Stage(nn.Module):
    """Downsample (regular sparse conv, BN, ReLU) if `down_kernel`, then `blocks` in order.

    The blocks run as `repeats` passes of their shortest repeating unit under `nn.scan` (released
    conv5: 2 x (SSK, attention)), so their parameters sit under `blocks/block{i}_{kind}` with a
    leading axis of length `repeats`.

    Attributes:
      features: channels of the stage.
      blocks: block kinds in order, each one of BLOCK_KINDS.
      down_kernel: kernel of the stride-2 downsampling conv (padding kernel // 2); 0 for none.
      out_capacity: rows after downsampling.
      hybrid: add a PerVoxelMLP of the blocks' input to their output.
      squeeze_ratio: SSK squeeze Z / C.
      attention_heads, box_size: attention heads and box extent in voxels of this stage.
      window_size, pool_stride: stratified attention's wider window and pooled cell edge.
      conv_bias: the blocks' SubM convs (not the SK branches) carry a bias, as released.
      hybrid_bias: the MLP branch's Linears carry a bias, as released.
      plain_norm: the norm of the SK squeeze and the MLP branch, which the release builds with
        PyTorch's BatchNorm1d defaults rather than the backbone's (None: `norm`).
      squeeze_norm: the SK squeeze's norm when not `plain_norm` (`model.squeeze_norm`).
      ssk_large_kernel, ssk_large_dilation: the SK conv's large branch, 5 at dilation 1 (paper,
        released) or 3 at dilation 2 (`SelectiveKernelConv`).
      remat_blocks: rematerialise the downsampling conv, its batch norm, each block and the MLP
        branch, each as its own part (`voxelkp_jax.nn.remat`).
    """

    features: int
    blocks: Sequence[str]
    down_kernel: int = 0
    out_capacity: int = 0
    hybrid: bool = False
    hybrid_layers: int = 3
    squeeze_ratio: float = 0.25
    attention_heads: int = 4
    box_size: Sequence[int] = (6, 6, 6)
    window_size: Sequence[int] = (12, 12, 12)
    pool_stride: int = 2
    norm: NormFactory = MaskedBatchNorm
    conv_bias: bool = False
    hybrid_bias: bool = False
    plain_norm: NormFactory | None = None
    squeeze_norm: NormFactory | None = None
    ssk_large_kernel: int = 5
    ssk_large_dilation: int = 1
    remat_blocks: bool = False

    @nn.compact
    def __call__(self, x: SparseVoxels, *, train: bool, neighbors3: jax.Array | None = None
                 ) -> tuple[SparseVoxels, jax.Array]:
        """x: [cap_in, C_in] -> ([out_capacity, features], overflow int32 of the downsampling).

        neighbors3: the 3x3x3 table of `x`, if the caller already has it (stages without
        downsampling).
        """
        unknown = set(self.blocks) - set(BLOCK_KINDS)
        if unknown:
            raise ValueError(f"unknown block kinds {sorted(unknown)}; expected {BLOCK_KINDS}")
        overflow = jnp.zeros((), jnp.int32)
        if self.down_kernel:
            # Rematerialised with the blocks: the strided conv's pair schedule and its batch
            # norm's activations are a third of what "blocks" would otherwise keep on the paper
            # config (docs/performance.md, Training memory).
            x, overflow = checkpointed(
                self.remat_blocks, SparseConv(self.features, self.down_kernel, 2,
                                              self.down_kernel // 2, self.out_capacity,
                                              name="down"), x)
            x = x.replace(features=nn.relu(checkpointed(
                self.remat_blocks, self.norm(name="down_bn"), x.features, x.mask, train=train)))
            neighbors3 = None
        elif x.num_channels != self.features:
            raise ValueError(f"a stage without downsampling keeps its {x.num_channels} channels; "
                             f"it cannot produce {self.features}")

        if neighbors3 is None:
            neighbors3 = sparse.neighbor_table(x, 3)
        neighbors5 = (sparse.neighbor_table(x, self.ssk_large_kernel, self.ssk_large_dilation)
                      if "ssk" in self.blocks else None)
        geometry = dict(spatial_shape=x.spatial_shape, batch_size=x.batch_size,
                        box_size=self.box_size)
        boxes = box_partition(x.coords, x.mask, **geometry) if "box" in self.blocks else None
        strata = (stratified_partition(x.coords, x.mask, **geometry, window_size=self.window_size,
                                       pool_stride=self.pool_stride)
                  if "stratified" in self.blocks else None)

        unit, repeats = repeating_unit(tuple(self.blocks))
        # Repeats of the same blocks run as one scanned body: XLA compiles each distinct block once.
        scanned = nn.scan(BlockGroup, variable_axes={"params": 0, "batch_stats": 0,
                                                     "intermediates": 0},
                          split_rngs={"params": True}, in_axes=nn.broadcast, length=repeats)
        plain_norm = self.plain_norm or self.norm
        y, _ = scanned(unit, train, self.squeeze_ratio, self.attention_heads, self.norm,
                       self.conv_bias, self.squeeze_norm or plain_norm, self.remat_blocks,
                       self.ssk_large_kernel, name="blocks")(
            x, (neighbors3, neighbors5, boxes, strata))
        if self.hybrid:
            branch = checkpointed(self.remat_blocks,
                                  PerVoxelMLP(self.hybrid_layers, norm=plain_norm,
                                              use_bias=self.hybrid_bias, name="mlp_branch"),
                                  x, train=train)
            y = y.replace(features=jnp.where(y.mask[:, None], y.features + branch.features, 0))
        self.sow("intermediates", "output", y)
        return y, overflow


def repeating_unit(blocks: tuple[str, ...]) -> tuple[tuple[str, ...], int]:
    """The shortest unit whose repeats make up `blocks`, and the repeat count."""
    for period in range(1, len(blocks) + 1):
        if len(blocks) % period == 0 and blocks == blocks[:period] * (len(blocks) // period):
            return blocks[:period], len(blocks) // period
    return blocks, 1


class BlockGroup(nn.Module):
    """One pass over `unit`, the scanned body of a stage: (x, shared tables) -> (x, None)."""

    unit: tuple[str, ...]
    train: bool
    squeeze_ratio: float
    attention_heads: int
    norm: NormFactory
    conv_bias: bool
    squeeze_norm: NormFactory
    remat: bool  # rematerialise each block
    ssk_large_kernel: int

    @nn.compact
    def __call__(self, x: SparseVoxels, shared) -> tuple[SparseVoxels, None]:
        neighbors3, neighbors5, boxes, strata = shared
        for i, kind in enumerate(self.unit):
            name = f"block{i}_{kind}"
            if kind == "res":
                block, tables = (ResidualBlock(norm=self.norm, conv_bias=self.conv_bias,
                                               name=name), (neighbors3,))
            elif kind == "ssk":
                block, tables = (SSKBlock(self.squeeze_ratio, norm=self.norm,
                                          conv_bias=self.conv_bias,
                                          squeeze_norm=self.squeeze_norm,
                                          large_kernel=self.ssk_large_kernel, name=name),
                                 (neighbors3, neighbors5))
            else:
                block, tables = (AttentionBlock(self.attention_heads,
                                                stratified=kind == "stratified", name=name),
                                 (boxes if kind == "box" else strata,))
            keywords = {} if kind in ("box", "stratified") else {"train": self.train}
            x = checkpointed(self.remat, block, x, *tables, in_scan=True, **keywords)
        return x, None
