"""Sparse convolution layers: parameters here, arithmetic in `voxelkp_jax.sparse`."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax import sparse
from voxelkp_jax.sparse import SparseVoxels
from voxelkp_jax.sparse.neighbors import as_tuple

Initializer = Callable[..., jax.Array]

# PyTorch's kaiming_normal_ (fan_in, ReLU gain, untruncated), used by the released heads.
kaiming_normal = nn.initializers.variance_scaling(2.0, "fan_in", "normal")


class SubMConv(nn.Module):
    """Submanifold conv; weight `kernel` [*kernel_size, C_in, features]."""

    features: int
    kernel_size: int | Sequence[int] = 3
    use_bias: bool = False
    kernel_init: Initializer = nn.initializers.lecun_normal()
    bias_init: Initializer = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors: jax.Array | None = None, *,
                 group: tuple[int, int] | None = None) -> SparseVoxels:
        """x: [cap, C_in]; neighbors: optional shared `sparse.neighbor_table(x, kernel_size)`.

        group: (i, g): only output channels [i * F / g, (i + 1) * F / g) of the F = `features`
        (the same kernel and bias; the conv of one group costs a g-th of the whole); i may be
        traced (a loop over the groups).
        """
        shape = (*as_tuple(self.kernel_size, x.num_dims, "kernel_size"), x.num_channels,
                 self.features)
        weight = self.param("kernel", self.kernel_init, shape)
        bias = self.param("bias", self.bias_init, (self.features,)) if self.use_bias else None
        if group is not None:
            index, groups = group
            if self.features % groups:
                raise ValueError(f"{self.features} output channels do not split into {groups} "
                                 f"groups")
            size = self.features // groups
            weight = jax.lax.dynamic_slice_in_dim(weight, index * size, size, axis=-1)
            bias = None if bias is None else jax.lax.dynamic_slice_in_dim(bias, index * size, size)
        return sparse.subm_conv(x, weight, bias, neighbors=neighbors)


class SparseConv(nn.Module):
    """Regular (strided) sparse conv with its own output capacity; returns (voxels, overflow)."""

    features: int
    kernel_size: int | Sequence[int]
    strides: int | Sequence[int]
    padding: int | Sequence[int]
    out_capacity: int
    use_bias: bool = False

    @nn.compact
    def __call__(self, x: SparseVoxels) -> tuple[SparseVoxels, jax.Array]:
        shape = (*as_tuple(self.kernel_size, x.num_dims, "kernel_size"), x.num_channels,
                 self.features)
        weight = self.param("kernel", nn.initializers.lecun_normal(), shape)
        bias = (self.param("bias", nn.initializers.zeros, (self.features,)) if self.use_bias
                else None)
        return sparse.sparse_conv(x, weight, stride=self.strides, padding=self.padding,
                                  out_capacity=self.out_capacity, bias=bias)


def map_rows(x: SparseVoxels, fn: Callable[[jax.Array], jax.Array]) -> SparseVoxels:
    """Applies a per-row function to the features, keeping padding rows at zero."""
    return x.replace(features=jnp.where(x.mask[:, None], fn(x.features), 0))
