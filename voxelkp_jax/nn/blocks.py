"""Residual and sparse selective kernel (SSK) blocks on submanifold convs
(docs/design.md, Network)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax import sparse
from voxelkp_jax.nn.conv import SubMConv
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.sparse import SparseVoxels


class SubMBN(nn.Module):
    """SubM conv (bias only with `use_bias`), masked BN, optional ReLU."""

    features: int
    kernel_size: int = 3
    relu: bool = True
    norm: NormFactory = MaskedBatchNorm
    use_bias: bool = False

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors: jax.Array | None, *, train: bool
                 ) -> SparseVoxels:
        y = SubMConv(self.features, self.kernel_size, use_bias=self.use_bias, name="conv")(
            x, neighbors)
        out = self.norm(name="bn")(y.features, y.mask, train=train)
        return y.replace(features=nn.relu(out) if self.relu else out)


class ResidualBlock(nn.Module):
    """SubM3-BN-ReLU-SubM3-BN, add identity, ReLU (spconv's SparseBasicBlock; `conv_bias`: its
    convs carry a bias, as the released SparseBasicBlock's do although BN follows)."""

    norm: NormFactory = MaskedBatchNorm
    conv_bias: bool = False

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors3: jax.Array, *, train: bool) -> SparseVoxels:
        """x: [cap, C] -> [cap, C]; neighbors3: the stage's 3x3x3 `neighbor_table`."""
        channels = x.num_channels
        y = SubMBN(channels, norm=self.norm, use_bias=self.conv_bias, name="conv1")(
            x, neighbors3, train=train)
        y = SubMBN(channels, relu=False, norm=self.norm, use_bias=self.conv_bias, name="conv2")(
            y, neighbors3, train=train)
        return y.replace(features=jnp.where(x.mask[:, None], nn.relu(y.features + x.features), 0))


class SelectiveKernelConv(nn.Module):
    """Two SubM branches (3 and 5) mixed per sample and channel by a softmax over the branches.

    The large branch ("branch5") reads the table it is given with a `large_kernel`^3 kernel: 5
    over the stage's 5x5x5 table (paper, released), or 3 over a dilation-2 table, SKNet's own
    cheaper form of its large kernel (the same 5-voxel reach with 27 taps instead of 125).

    The mixing weights come from the per-sample mean of the summed branches (sparse global average
    pooling over that sample's valid voxels), squeezed C -> Z (Linear, BN, ReLU) and expanded Z -> C
    once per branch. They are sown as `intermediates/branch_weights` [B, 2, C].

    The squeeze's batch norm normalises over the samples of its group: this application's, and
    every replica's with a norm across a mapped axis. A group of one sample normalises to the
    bias whatever the input, so the weights ignore it; the trainer refuses such a configuration
    (`voxelkp_jax.train.step.check_batch_norm_groups`).
    """

    squeeze_ratio: float
    norm: NormFactory = MaskedBatchNorm
    squeeze_norm: NormFactory | None = None  # the squeeze's BN (None: `norm`)
    large_kernel: int = 5

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors3: jax.Array, neighbors5: jax.Array, *,
                 train: bool) -> SparseVoxels:
        channels = x.num_channels
        squeezed = max(1, round(channels * self.squeeze_ratio))
        small = SubMBN(channels, 3, norm=self.norm, name="branch3")(x, neighbors3, train=train)
        large = SubMBN(channels, self.large_kernel, norm=self.norm, name="branch5")(
            x, neighbors5, train=train)

        pooled = sparse.per_sample_mean(small.replace(features=small.features + large.features))
        batch = jnp.where(x.mask, x.coords[:, 0], x.batch_size)
        has_voxels = jax.ops.segment_sum(x.mask.astype(jnp.int32), batch, x.batch_size) > 0
        z = nn.Dense(squeezed, use_bias=False, name="squeeze")(pooled)
        z = nn.relu((self.squeeze_norm or self.norm)(name="squeeze_bn")(z, has_voxels,
                                                                         train=train))
        logits = jnp.stack([nn.Dense(channels, use_bias=False, name=f"expand{k}")(z)
                            for k in (3, 5)], axis=1)
        weights = jax.nn.softmax(logits, axis=1)                                  # [B, 2, C]
        self.sow("intermediates", "branch_weights", weights)
        per_row = weights[jnp.clip(x.coords[:, 0], 0, x.batch_size - 1)]          # [cap, 2, C]
        mixed = per_row[:, 0] * small.features + per_row[:, 1] * large.features
        return x.replace(features=jnp.where(x.mask[:, None], mixed, 0))


class SSKBlock(nn.Module):
    """SubM3-BN-ReLU, selective kernel conv, SubM3-BN, add identity, ReLU (`conv_bias` and
    `squeeze_norm` as in ResidualBlock and SelectiveKernelConv; the SK branches have no bias)."""

    squeeze_ratio: float
    norm: NormFactory = MaskedBatchNorm
    conv_bias: bool = False
    squeeze_norm: NormFactory | None = None
    large_kernel: int = 5  # SelectiveKernelConv's

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors3: jax.Array, neighbors5: jax.Array, *,
                 train: bool) -> SparseVoxels:
        """x: [cap, C] -> [cap, C]; neighbors3 / neighbors5: the stage's 3^3 table and the SK
        conv's large-branch table."""
        channels = x.num_channels
        y = SubMBN(channels, norm=self.norm, use_bias=self.conv_bias, name="conv1")(
            x, neighbors3, train=train)
        y = SelectiveKernelConv(self.squeeze_ratio, norm=self.norm,
                                squeeze_norm=self.squeeze_norm, large_kernel=self.large_kernel,
                                name="sk")(
            y, neighbors3, neighbors5, train=train)
        y = SubMBN(channels, relu=False, norm=self.norm, use_bias=self.conv_bias, name="conv2")(
            y, neighbors3, train=train)
        return y.replace(features=jnp.where(x.mask[:, None], nn.relu(y.features + x.features), 0))
