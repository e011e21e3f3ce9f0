"""The prediction heads on the neck's output (docs/design.md, Heads)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.model.predictions import HEAD_WIDTHS, HEATMAP_BIAS, OPTIONAL_HEAD_WIDTHS
from voxelkp_jax.nn.conv import Initializer, SubMConv, kaiming_normal, map_rows
from voxelkp_jax.nn.norm import MaskedBatchNorm, NormFactory
from voxelkp_jax.nn.remat import POLICY as REMAT_POLICY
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


KEYPOINT_FRAMES = ("vehicle", "heading", "detached_heading")


def keypoints_from_heading_frame(heads: dict[str, jax.Array], *, detached: bool = False
                                 ) -> dict[str, jax.Array]:
    """Turns the keypoint offsets of `loc_x`, `loc_y` (channels 1-14, [..., 15]) from the row's own
    heading frame into the vehicle frame, by the (cos, sin) the row regresses in `rot` [..., 2]:
    x = cos u - sin v, y = sin u + cos v (`model.keypoint_frame = "heading"`).

    Why: in the vehicle frame a keypoint's offset is the body's pose turned by its heading, a
    product the convolutions must learn for every heading; in the heading frame the offsets are
    the pose alone, nearly the same for every human (the mean pose in the true box is the
    baseline). The product is bilinear, not normalised: it has no singularity where (cos, sin)
    hedges near 0, and the keypoint loss sends gradient into the heading, which turns the
    skeleton it predicts. Measured on two seeds, the network then never learns the front
    (docs/results/learning.md, section 17).

    detached (`"detached_heading"`): the turn is by the unit vector of (cos, sin) with its
    gradient stopped, so only the heading's own loss trains the heading (as in the vehicle
    frame) and the keypoint loss cannot pull it towards a hedge; a (cos, sin) of zero turns by
    nothing. Measured on two seeds, the front is then learned more than 1,500 steps later than in
    the vehicle frame (learning.md, section 18).

    The box-centre channel 0 and loc_z are unchanged; the offsets are in head cells, so the cells
    must be square (config check).
    """
    rot = heads["rot"]
    if detached:
        norm = jnp.sqrt(jnp.sum(jnp.square(rot), axis=-1, keepdims=True))
        unit = jnp.where(norm > 0, rot / jnp.maximum(norm, jnp.finfo(rot.dtype).tiny),
                         jnp.array([1.0, 0.0], rot.dtype))
        rot = jax.lax.stop_gradient(unit)
    cos, sin = rot[..., :1], rot[..., 1:2]
    u, v = heads["loc_x"][..., 1:], heads["loc_y"][..., 1:]
    return {**heads,
            "loc_x": jnp.concatenate([heads["loc_x"][..., :1], cos * u - sin * v], axis=-1),
            "loc_y": jnp.concatenate([heads["loc_y"][..., :1], sin * u + cos * v], axis=-1)}


class Heads(nn.Module):
    """The heads of HEAD_WIDTHS (then `extra` ones of OPTIONAL_HEAD_WIDTHS), each SubM k3 (with
    bias), BN, ReLU, then a 1x1 conv (a per-row Linear) to its outputs; returns {name: [cap,
    width]}.

    The heads' 3x3 convs run as one conv whose output channels are the heads' channels side by side
    (`conv`, [3, 3, C, 8 * C]): one gather and one compiled conv instead of eight, and since batch
    norm is per channel, one BN over the concatenation is each head's own BN. Head i owns output
    channels [i * C, (i + 1) * C) in HEAD_WIDTHS order. Initialisation as released: the heatmap
    output's bias is -2.19; the other heads are Kaiming normal with zero bias in both layers.

    remat_each (`train.remat` blocks and stages): the heads one at a time instead, a loop over
    head i's slice of the same conv and BN, each step rematerialised: the same parameters and
    values, and the backward holds one head's [cap, C] activations instead of all heads' [cap,
    8 * C] (the train step's largest arrays), for eight gathers instead of one.
    """

    features: int
    extra: tuple[str, ...] = ()
    norm: NormFactory = MaskedBatchNorm
    remat_each: bool = False

    def setup(self):
        # setup, not compact: the loop of `remat_each` reaches the layers through the module
        self.widths = {**HEAD_WIDTHS, **{name: OPTIONAL_HEAD_WIDTHS[name] for name in self.extra}}
        self.conv = SubMConv(self.features * len(self.widths), 3, use_bias=True,
                             kernel_init=fused_head_init(tuple(self.widths)))
        self.bn = self.norm()
        for name, width in self.widths.items():
            setattr(self, name, nn.Dense(
                width, kernel_init=nn.initializers.lecun_normal() if name == "hm"
                else kaiming_normal, bias_init=nn.initializers.constant(HEATMAP_BIAS)
                if name == "hm" else nn.initializers.zeros))

    def __call__(self, x: SparseVoxels, neighbors: jax.Array, *, train: bool
                 ) -> dict[str, jax.Array]:
        # init takes the fused path: the same variables, created outside any loop
        if self.remat_each and not self.is_initializing():
            return self._one_at_a_time(x, neighbors, train)
        names = tuple(self.widths)
        y = self.conv(x, neighbors)
        y = y.replace(features=nn.relu(self.bn(y.features, y.mask, train=train)))
        # One split rather than eight slices: the gradient of a split is one concatenate, while
        # each slice's gradient is a zero-padded copy of the whole [cap, 8 * C] tensor.
        return {name: map_rows(y.replace(features=own), getattr(self, name)).features
                for name, own in zip(names, jnp.split(y.features, len(names), axis=1),
                                     strict=True)}

    def _one_at_a_time(self, x: SparseVoxels, neighbors: jax.Array, train: bool
                       ) -> dict[str, jax.Array]:
        names, groups = tuple(self.widths), len(self.widths)
        widths = np.array([self.widths[name] for name in names])
        # head i's outputs are columns [first[i], first[i] + widths[i]) of all heads' side by side
        first, widest = np.concatenate([[0], np.cumsum(widths)[:-1]]), int(widths.max())

        def head(module, carry, index, x, neighbors):
            y = module.conv(x, neighbors, group=(index, groups))
            y = y.replace(features=nn.relu(module.bn(y.features, y.mask, train=train,
                                                     group=(index, groups))))
            # every Linear on head `index`'s features, and its own columns taken out: the
            # Linears are a 50th of the conv's cost, and the loop's step stays one program
            every = jnp.concatenate([map_rows(y, getattr(module, name)).features
                                     for name in names], axis=1)
            own = jax.lax.dynamic_slice_in_dim(jnp.pad(every, ((0, 0), (0, widest))),
                                               jnp.asarray(first)[index], widest, axis=1)
            return carry, own

        # A loop, not eight rematerialised calls: XLA orders independent parts freely and ran all
        # eight recomputations at once (the heads' gradient at 60k rows: 3.48 GiB of temporaries
        # against the fused heads' 3.56; the loop's 0.75), a loop's backward runs one step at a
        # time. Its outputs are [heads, cap, widest] (no carry to keep per step).
        # Inside a loop the CSE barriers are not needed (nn.remat's docs).
        loop = nn.scan(nn.remat(head, policy=REMAT_POLICY, prevent_cse=False),
                       variable_broadcast="params", variable_carry="batch_stats",
                       split_rngs={"params": False}, in_axes=(0, nn.broadcast, nn.broadcast),
                       length=groups)
        _, outputs = loop(self, (), jnp.arange(groups), x, neighbors)
        return {name: outputs[i, :, :width] for i, (name, width) in enumerate(zip(
            names, widths, strict=True))}
