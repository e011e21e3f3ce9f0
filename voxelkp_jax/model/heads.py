"""The 2D neck and the prediction heads (SPEC section 4), and the model's output pytree."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax import sparse
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.nn.blocks import NormFactory
from voxelkp_jax.nn.conv import Initializer, SparseConv, SubMConv, kaiming_normal, map_rows
from voxelkp_jax.nn.norm import MaskedBatchNorm
from voxelkp_jax.sparse import SparseVoxels

HEAD_WIDTHS = {
    "hm": 1,                      # human-centre heatmap logit (sigmoid in the loss and decoder)
    "dim": 3,                     # log(l, w, h)
    "rot": 2,                     # cos, sin of heading
    "iou": 1,                     # predicted 3D IoU mapped to [-1, 1]
    "loc_x": 1 + NUM_KEYPOINTS,   # box centre then keypoint offsets, in head cells from the voxel
    "loc_y": 1 + NUM_KEYPOINTS,
    "loc_z": 1 + NUM_KEYPOINTS,   # absolute z in metres, box centre then keypoints
    "vis": NUM_KEYPOINTS,         # keypoint visibility, regressed towards 0 / 1 / 2
}
HEATMAP_BIAS = -2.19  # sigmoid(-2.19) = 0.1, CenterNet's prior


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Per-voxel outputs on the head tensor (the BEV grid, or the 3D grid for naive3d).

    Attributes:
      heads: {name: [cap, HEAD_WIDTHS[name]] float32}, zero on padding rows.
      coords: [cap, 3] int32 (b, y, x), or [cap, 4] (b, z, y, x) for naive3d.
      mask: [cap] bool, valid rows.
      overflow: {capacity name: int32 scalar}, active sites dropped because a capacity was too small
        (and, for "bev", sites aligned outside the grid); all zero when nothing was lost.
      spatial_shape: static (H, W) of the head grid ((Z, H, W) for naive3d).
      batch_size: static B.
    """

    heads: dict[str, jax.Array]
    coords: jax.Array
    mask: jax.Array
    overflow: dict[str, jax.Array]
    spatial_shape: tuple[int, ...]
    batch_size: int


jax.tree_util.register_dataclass(Predictions, data_fields=["heads", "coords", "mask", "overflow"],
                                 meta_fields=["spatial_shape", "batch_size"])


class Neck(nn.Module):
    """Regular sparse conv k3 s1 p1 (no bias; it dilates the active set), BN, ReLU, then SubM k3
    with
    bias, BN, ReLU. Returns (voxels, overflow, the 3x3 neighbour table of the output sites)."""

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
        return y, overflow, neighbors


def fused_head_init(names: tuple[str, ...]) -> Initializer:
    """Kernel init of the heads' fused 3x3 conv [..., C, len(names) * C]: each head's slice as the
    released code initialises it (heatmap: default init; the others: Kaiming normal)."""
    def init(key, shape, dtype=jnp.float32):
        slice_shape = (*shape[:-1], shape[-1] // len(names))
        keys = jax.random.split(key, len(names))
        return jnp.concatenate(
            [(nn.initializers.lecun_normal() if name == "hm" else kaiming_normal)(
                k, slice_shape, dtype) for name, k in zip(names, keys)], axis=-1)
    return init


class Heads(nn.Module):
    """The heads of HEAD_WIDTHS, each SubM k3 (with bias), BN, ReLU, then a 1x1 conv (a per-row
    Linear) to its outputs; returns {name: [cap, width]}.

    The heads' 3x3 convs run as one conv whose output channels are the heads' channels side by side
    (`conv`, [3, 3, C, 8 * C]): one gather and one compiled conv instead of eight, and since batch
    norm is per channel, one BN over the concatenation is each head's own BN. Head i owns output
    channels [i * C, (i + 1) * C) in HEAD_WIDTHS order. Initialisation as released: the heatmap
    output's bias is -2.19; the other heads are Kaiming normal with zero bias in both layers.
    """

    features: int
    norm: NormFactory = MaskedBatchNorm

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors: jax.Array, *, train: bool
                 ) -> dict[str, jax.Array]:
        names = tuple(HEAD_WIDTHS)
        y = SubMConv(self.features * len(names), 3, use_bias=True,
                     kernel_init=fused_head_init(names), name="conv")(x, neighbors)
        y = y.replace(features=nn.relu(self.norm(name="bn")(y.features, y.mask, train=train)))
        outputs = {}
        # One split rather than eight slices: the gradient of a split is one concatenate, while
        # each slice's gradient is a zero-padded copy of the whole [cap, 8 * C] tensor.
        for name, own_features in zip(names, jnp.split(y.features, len(names), axis=1),
                                      strict=True):
            own = y.replace(features=own_features)
            out = nn.Dense(HEAD_WIDTHS[name],
                           kernel_init=nn.initializers.lecun_normal() if name == "hm"
                           else kaiming_normal,
                           bias_init=nn.initializers.constant(HEATMAP_BIAS) if name == "hm"
                           else nn.initializers.zeros, name=name)
            outputs[name] = map_rows(own, out).features
        return outputs
