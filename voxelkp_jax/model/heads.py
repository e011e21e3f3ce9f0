"""The prediction heads on the neck's output (docs/design.md, Heads)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax.model.predictions import HEAD_WIDTHS, HEATMAP_BIAS, OPTIONAL_HEAD_WIDTHS
from voxelkp_jax.nn.conv import Initializer, SubMConv, kaiming_normal, map_rows
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.sparse import SparseVoxels


def fused_head_init(names: tuple[str, ...]) -> Initializer:
    """Kernel init of the heads' fused 3x3 conv [..., C, len(names) * C]: each head's slice as the
    released code initialises it (heatmap: default init; the others: Kaiming normal)."""
    def init(key, shape, dtype=jnp.float32):
        slice_shape = (*shape[:-1], shape[-1] // len(names))
        keys = jax.random.split(key, len(names))
        return jnp.concatenate(
            [(nn.initializers.lecun_normal() if name == "hm" else kaiming_normal)(
                k, slice_shape, dtype) for name, k in zip(names, keys, strict=True)], axis=-1)
    return init


class Heads(nn.Module):
    """The heads of HEAD_WIDTHS (then `extra` ones of OPTIONAL_HEAD_WIDTHS), each SubM k3 (with
    bias), BN, ReLU, then a 1x1 conv (a per-row Linear) to its outputs; returns {name: [cap,
    width]}.

    The heads' 3x3 convs run as one conv whose output channels are the heads' channels side by side
    (`conv`, [3, 3, C, 8 * C]): one gather and one compiled conv instead of eight, and since batch
    norm is per channel, one BN over the concatenation is each head's own BN. Head i owns output
    channels [i * C, (i + 1) * C) in HEAD_WIDTHS order. Initialisation as released: the heatmap
    output's bias is -2.19; the other heads are Kaiming normal with zero bias in both layers.
    """

    features: int
    extra: tuple[str, ...] = ()
    norm: NormFactory = MaskedBatchNorm

    @nn.compact
    def __call__(self, x: SparseVoxels, neighbors: jax.Array, *, train: bool
                 ) -> dict[str, jax.Array]:
        widths = {**HEAD_WIDTHS, **{name: OPTIONAL_HEAD_WIDTHS[name] for name in self.extra}}
        names = tuple(widths)
        y = SubMConv(self.features * len(names), 3, use_bias=True,
                     kernel_init=fused_head_init(names), name="conv")(x, neighbors)
        y = y.replace(features=nn.relu(self.norm(name="bn")(y.features, y.mask, train=train)))
        outputs = {}
        # One split rather than eight slices: the gradient of a split is one concatenate, while
        # each slice's gradient is a zero-padded copy of the whole [cap, 8 * C] tensor.
        for name, own_features in zip(names, jnp.split(y.features, len(names), axis=1),
                                      strict=True):
            own = y.replace(features=own_features)
            out = nn.Dense(widths[name],
                           kernel_init=nn.initializers.lecun_normal() if name == "hm"
                           else kaiming_normal,
                           bias_init=nn.initializers.constant(HEATMAP_BIAS) if name == "hm"
                           else nn.initializers.zeros, name=name)
            outputs[name] = map_rows(own, out).features
        return outputs
