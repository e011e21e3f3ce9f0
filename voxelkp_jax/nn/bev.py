"""From the 3D backbone to the 2D head grid (docs/design.md, Network): spatially aware multi-scale
BEV fusion, the VoxelNeXt collapse, and the naive-3D ablation that skips the projection.

Scale r (r = 0, 1, 2 for conv4, conv5, conv6) moves a voxel's (y, x) to (y * 2^r + o_r, x * 2^r +
o_r) on the finest input's grid, with o_r = r in the spatially aware fusion (so scales never share a
cell they would otherwise overwrite) and o_r = 0 in VoxelNeXt.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax import sparse
from voxelkp_jax.nn.conv import SparseConv
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.sparse import SparseVoxels

BEV_MODES = ("spatial", "voxelnext", "naive3d")


class HeightEncoding(nn.Module):
    """Height-collapse conv: kernel (Z, 1, 1) over the tensor's whole z extent, no bias, BN, ReLU.

    Every output has z = 0 and comes from at least one input row, so the input capacity suffices.
    """

    features: int
    norm: NormFactory = MaskedBatchNorm

    @nn.compact
    def __call__(self, x: SparseVoxels, *, train: bool) -> SparseVoxels:
        """x: 3D [cap, C] on (Z, Y, X) -> 3D [cap, features] on (1, Y, X)."""
        y, _ = SparseConv(self.features, (x.spatial_shape[0], 1, 1), 1, 0, x.capacity,
                          name="conv")(x)
        return y.replace(features=nn.relu(self.norm(name="bn")(y.features, y.mask, train=train)))


class BEVFusion(nn.Module):
    """Fuses 3D stage outputs (finest first, each half the previous extent) into one head tensor.

    Attributes:
      mode: "spatial" (height encoding, offsets, height weights), "voxelnext" (sum over z, no
        offsets) or "naive3d" (stay 3D: the scales are aligned in all three axes and summed).
      features: channels of the height encoding (384 with channel compensation, else the input's).
      height_weights: per-scale factors of the spatial collapse (released code: 1, 2, 3).
      out_capacity: rows of the fused tensor.
    Aligned sites fall inside the finest grid when each coarser extent is half the finer one (Waymo:
    188, 94, 47 and, for naive3d, z 8, 4, 2); sites that do not are counted in the overflow.
    Returns from __call__: (fused SparseVoxels, 2D (b, y, x) or for naive3d 3D, overflow int32).
    """

    mode: str
    features: int
    height_weights: Sequence[float]
    out_capacity: int
    norm: NormFactory = MaskedBatchNorm

    @nn.compact
    def __call__(self, xs: Sequence[SparseVoxels], *, train: bool
                 ) -> tuple[SparseVoxels, jax.Array]:
        if self.mode not in BEV_MODES:
            raise ValueError(f"unknown BEV mode {self.mode!r}; expected one of {BEV_MODES}")
        if len(self.height_weights) != len(xs):
            raise ValueError(f"{len(xs)} fused scales need {len(xs)} height weights, got "
                             f"{tuple(self.height_weights)}")
        scales = tuple(2 ** r for r in range(len(xs)))
        grid = xs[0].spatial_shape
        if self.mode == "naive3d":
            fused, overflow = _fuse_3d(xs, scales, self.out_capacity)
        elif self.mode == "voxelnext":
            fused, overflow = sparse.bev_collapse(xs, scales=scales, offsets=(0,) * len(xs),
                                                  spatial_shape=grid[1:],
                                                  out_capacity=self.out_capacity)
        else:
            encoded = [HeightEncoding(self.features, norm=self.norm, name=f"height{r}")(
                x, train=train) for r, x in enumerate(xs)]
            fused, overflow = sparse.bev_collapse(
                encoded, scales=scales, offsets=tuple(range(len(xs))),
                weights=tuple(self.height_weights), spatial_shape=grid[1:],
                out_capacity=self.out_capacity)
        self.sow("intermediates", "output", fused)
        return fused, overflow


def _fuse_3d(xs: Sequence[SparseVoxels], scales: Sequence[int], out_capacity: int
             ) -> tuple[SparseVoxels, jax.Array]:
    """Aligns every scale onto the finest 3D grid, (z, y, x) -> (z, y, x) * 2^r + r, and sums rows
    sharing a site. The sum over coinciding sites is `bev_collapse` on a grid whose y axis
    enumerates (z, y): folding z into y keeps the sites distinct, and the sorted (b, z*Y + y, x)
    rows unfold to
    sorted (b, z, y, x)."""
    depth, height, width = xs[0].spatial_shape
    folded = []
    for r, (x, scale) in enumerate(zip(xs, scales, strict=True)):
        zyx = x.coords[:, 1:] * scale + r
        inside = x.mask & jnp.all(zyx < jnp.array((depth, height, width)), axis=1)
        fold_y = jnp.where(inside, zyx[:, 0] * height + zyx[:, 1], depth * height)
        coords = jnp.stack([x.coords[:, 0], jnp.zeros_like(fold_y), fold_y, zyx[:, 2]], axis=1)
        folded.append(SparseVoxels(x.features, coords, x.mask, (1, depth * height + 1, width),
                                   x.batch_size))
    flat, overflow = sparse.bev_collapse(folded, scales=(1,) * len(xs), offsets=(0,) * len(xs),
                                         spatial_shape=(depth * height, width),
                                         out_capacity=out_capacity)
    fold_y = flat.coords[:, 1]
    coords = jnp.stack([flat.coords[:, 0], fold_y // height, fold_y % height, flat.coords[:, 2]], 1)
    fused = SparseVoxels(flat.features, jnp.where(flat.mask[:, None], coords, 0), flat.mask,
                         (depth, height, width), flat.batch_size)
    return fused, overflow
