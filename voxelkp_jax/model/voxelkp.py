"""VoxelKP assembled from config: stem, four stages, BEV fusion, neck and heads
(docs/design.md, Network).

    variables = model.init(rng, voxels)                  # voxels: SparseVoxels, (b, z, y, x)
    predictions = model.apply(variables, voxels)        # eval: running batch statistics
    predictions, updates = model.apply(variables, voxels, train=True, mutable=("batch_stats",))
    predictions, state = model.apply(variables, voxels, mutable=("intermediates",))
    # state["intermediates"][name]["output"]: SparseVoxels of each stage (conv1..conv6), the
    # fused BEV ("bev") and the neck ("neck", the heads' input); experiments.probe reads them

Every ablation of the paper is a config switch (`build_model(config.model, batch_size=B)`):
spatial BEV / VoxelNeXt collapse / naive 3D, SSK or plain residual blocks, box / stratified / no
attention, hybrid branch on or off, channel compensation on or off.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import chex
import flax.linen as nn
import jax.numpy as jnp
import ml_collections

from voxelkp_jax import sparse
from voxelkp_jax.model.heads import KEYPOINT_FRAMES, Heads, keypoints_from_heading_frame
from voxelkp_jax.model.neck import Neck
from voxelkp_jax.model.predictions import PART_CLASSES, Predictions
from voxelkp_jax.nn.bev import BEV_MODES, BEVFusion
from voxelkp_jax.nn.blocks import SubMBN
from voxelkp_jax.nn.conv import map_rows
from voxelkp_jax.nn.norm import MaskedBatchNorm, MaskedLayerNorm, norm_by_name
from voxelkp_jax.nn.remat import REMAT_KINDS, checkpointed
from voxelkp_jax.nn.stage import Stage
from voxelkp_jax.sparse import SparseVoxels

# Block layouts of the four stages conv3..conv6. "attn" becomes the configured attention kind (or is
# dropped without attention); "ssk" becomes a residual block when SSK is off.
BLOCK_LAYOUTS = {
    # The released code (docs/design.md, Network): SSK everywhere, attention alternating in conv5
    # and conv6.
    "released": ("ssk,ssk", "ssk,ssk", "ssk,attn,ssk,attn", "ssk,attn,ssk,attn"),
    # The paper's text: SSK in the first two stages, attention (with residual blocks) in the last
    # two.
    "paper": ("ssk,ssk", "ssk,ssk", "res,attn,res,attn", "res,attn,res,attn"),
}
ATTENTION_KINDS = ("none", "box", "stratified")
# The SSK squeeze's norm: a batch norm over the frames (paper, released) or a per-frame LayerNorm.
SQUEEZE_NORMS = ("batch", "layer")
STAGE_NAMES = ("conv3", "conv4", "conv5", "conv6")
NUM_FUSED = 3  # the last three stages feed the BEV fusion
# Stages whose rows `part_stage` may classify by body part ("": none, as released).
PART_STAGES = ("", "conv2", *STAGE_NAMES)


def stage_strides(stage_down_kernels: Sequence[int]) -> dict[str, int]:
    """Input voxels per row along x and y after conv2 and after each stage: conv2's k5 s2 always
    halves the grid, and so does each stage whose down kernel is not 0 (`nn.stage.Stage`)."""
    strides, stride = {"conv2": 2}, 2
    for name, kernel in zip(STAGE_NAMES, stage_down_kernels, strict=True):
        stride *= 2 if kernel else 1
        strides[name] = stride
    return strides


class VoxelKP(nn.Module):
    """The network; fields mirror `config.model` (see experiments/configs/default.py).

    stage_blocks: block kinds of conv3..conv6 (see `stage_blocks`); capacities: rows of the
    compiled tensors (all frames of one application together) after each strided conv
    ("conv2".."conv6"), of the fused tensor ("bev") and after the neck's conv ("neck").
    direction_classifier: add the "dir" head (OPTIONAL_HEAD_WIDTHS), SECOND's classifier of the
      heading's half turn, which decoding uses to choose between the regressed heading and its
      reverse. Not in the released model.
    block_conv_bias, hybrid_bias: biases the release keeps before a BN (docs/design.md,
      Network: paper and release): in the residual and SSK blocks' SubM convs, and in the hybrid
      branch's Linears.
    bn_momentum, bn_epsilon: the backbone's batch norms (OpenPCDet's norm_fn), in Flax's sense.
    plain_bn_momentum, plain_bn_epsilon: the batch norms the release builds with PyTorch's
      defaults (eps 1e-5, momentum 0.1): the SK squeeze, the hybrid branch, the neck's SubM and
      the heads.
    squeeze_norm: the SK squeeze's norm, one of SQUEEZE_NORMS: "batch" (a plain batch norm, as
      released) or "layer" (`MaskedLayerNorm`, each frame on its own, eps `plain_bn_epsilon`).
    ssk_large_kernel, ssk_large_dilation: the SK conv's large branch, a 5^3 kernel (paper,
      released) or a 3^3 kernel at dilation 2 (`voxelkp_jax.nn.blocks.SelectiveKernelConv`).
    bn_axis_name: the mapped axis (pmap / shard_map) whose replicas share batch statistics.
    remat: what the backward pass recomputes instead of keeping, one of REMAT_KINDS
      (`voxelkp_jax.nn.remat`); parameters and values are those of "none".
    part_stage: one of PART_STAGES: a per-row Linear ("parts") on that stage's output classifies
      each row by the keypoint nearest its cell (`Predictions.parts`, trained by the loss's
      `part_weight` term, `voxelkp_jax.train.parts`): dense supervision of the backbone, where
      the heads' regression supervises one row per human. Not in the paper or the release.
    keypoint_frame: one of KEYPOINT_FRAMES: the frame the keypoint heads regress offsets in,
      "vehicle" (paper, released), "heading" (the row's own regressed heading, turned into the
      vehicle frame before the heads are returned: `keypoints_from_heading_frame`) or
      "detached_heading" (the same turn by the heading's unit vector, its gradient stopped).
    """

    stage_blocks: Sequence[Sequence[str]]
    capacities: Mapping[str, int]
    stem_channels: int = 32
    conv2_channels: int = 64
    stem_blocks: int = 2
    stage_channels: Sequence[int] = (128, 256, 256, 256)
    stage_down_kernels: Sequence[int] = (5, 3, 3, 3)
    hybrid: bool = True
    hybrid_layers: int = 3
    squeeze_ratio: float = 0.25
    attention_heads: int = 4
    box_size: Sequence[int] = (6, 6, 6)
    stratified_window: Sequence[int] = (12, 12, 12)
    stratified_pool_stride: int = 2
    bev: str = "spatial"
    channel_compensation: bool = True
    compensated_channels: int = 384
    height_weights: Sequence[float] = (1.0, 2.0, 3.0)
    neck_channels: int = 384
    head_channels: int = 384
    direction_classifier: bool = False
    block_conv_bias: bool = False
    hybrid_bias: bool = False
    bn_momentum: float = 0.99
    bn_epsilon: float = 1e-3
    plain_bn_momentum: float = 0.99
    plain_bn_epsilon: float = 1e-3
    squeeze_norm: str = "batch"
    ssk_large_kernel: int = 5
    ssk_large_dilation: int = 1
    bn_axis_name: str | None = None
    remat: str = "none"
    part_stage: str = ""
    keypoint_frame: str = "vehicle"

    @property
    def bev_channels(self) -> int:
        """Channels of the height encoding: compensated, or the fused stages' own."""
        return self.compensated_channels if self.channel_compensation else self.stage_channels[-1]

    @nn.compact
    def __call__(self, voxels: SparseVoxels, train: bool = False) -> Predictions:
        """voxels: 3D SparseVoxels [cap, C_in] (b, z, y, x) -> Predictions on the head grid."""
        chex.assert_rank(voxels.features, 2)
        if voxels.num_dims != 3:
            raise ValueError(f"VoxelKP takes 3D voxels (b, z, y, x), got spatial shape "
                             f"{voxels.spatial_shape}")
        norm = functools.partial(MaskedBatchNorm, momentum=self.bn_momentum,
                                 epsilon=self.bn_epsilon, axis_name=self.bn_axis_name)
        plain_norm = functools.partial(MaskedBatchNorm, momentum=self.plain_bn_momentum,
                                       epsilon=self.plain_bn_epsilon, axis_name=self.bn_axis_name)
        bias = self.block_conv_bias
        if self.remat not in REMAT_KINDS:
            raise ValueError(f"remat must be one of {REMAT_KINDS}, got {self.remat!r}")
        if self.squeeze_norm not in SQUEEZE_NORMS:
            raise ValueError(f"squeeze_norm must be one of {SQUEEZE_NORMS}, got "
                             f"{self.squeeze_norm!r}")
        squeeze_norm = (functools.partial(MaskedLayerNorm, epsilon=self.plain_bn_epsilon)
                        if self.squeeze_norm == "layer" else None)
        if self.part_stage not in PART_STAGES:
            raise ValueError(f"part_stage must be one of {PART_STAGES}, got {self.part_stage!r}")
        if self.keypoint_frame not in KEYPOINT_FRAMES:
            raise ValueError(f"keypoint_frame must be one of {KEYPOINT_FRAMES}, got "
                             f"{self.keypoint_frame!r}")
        # "blocks" reaches into the stages; both settings rematerialise the parts after them
        by_stage, by_block, by_part = (self.remat == "stages", self.remat == "blocks",
                                       self.remat != "none")
        caps = self.capacities
        overflow = {}

        neighbors = sparse.neighbor_table(voxels, 3)
        x = SubMBN(self.stem_channels, norm=norm, name="conv_input")(voxels, neighbors, train=train)
        x, _ = checkpointed(by_stage, Stage(self.stem_channels, ("res",) * self.stem_blocks,
                                            norm=norm, conv_bias=bias, remat_blocks=by_block,
                                            name="conv1"), x, train=train, neighbors3=neighbors)
        x, overflow["conv2"] = checkpointed(
            by_stage, Stage(self.conv2_channels, ("res",) * self.stem_blocks, down_kernel=5,
                            out_capacity=caps["conv2"], norm=norm, conv_bias=bias,
                            remat_blocks=by_block, name="conv2"), x, train=train)
        strides = stage_strides(self.stage_down_kernels)
        parts = _part_logits(x, strides["conv2"]) if self.part_stage == "conv2" else None
        outputs = []
        for name, channels, kernel, blocks in zip(STAGE_NAMES, self.stage_channels,
                                                  self.stage_down_kernels, self.stage_blocks,
                                                  strict=True):
            x, overflow[name] = checkpointed(by_stage, Stage(
                channels, tuple(blocks), down_kernel=kernel, out_capacity=caps[name],
                hybrid=self.hybrid, hybrid_layers=self.hybrid_layers,
                squeeze_ratio=self.squeeze_ratio, attention_heads=self.attention_heads,
                box_size=tuple(self.box_size), window_size=tuple(self.stratified_window),
                pool_stride=self.stratified_pool_stride, norm=norm, conv_bias=bias,
                hybrid_bias=self.hybrid_bias, plain_norm=plain_norm, squeeze_norm=squeeze_norm,
                ssk_large_kernel=self.ssk_large_kernel,
                ssk_large_dilation=self.ssk_large_dilation, remat_blocks=by_block, name=name),
                x, train=train)
            outputs.append(x)
            if self.part_stage == name:
                parts = _part_logits(x, strides[name])

        fused, overflow["bev"] = checkpointed(
            by_part, BEVFusion(self.bev, self.bev_channels, tuple(self.height_weights),
                               caps["bev"], norm=norm, name="bev"),
            outputs[-NUM_FUSED:], train=train)
        x, overflow["neck"], neighbors = checkpointed(
            by_part, Neck(self.neck_channels, caps["neck"],
                          norm=norm_by_name(norm, subm_bn=plain_norm), name="neck"),
            fused, train=train)
        heads = Heads(self.head_channels, extra=("dir",) if self.direction_classifier else (),
                      norm=plain_norm, remat_each=by_part, name="heads")(x, neighbors, train=train)
        if self.keypoint_frame != "vehicle":
            heads = keypoints_from_heading_frame(
                heads, detached=self.keypoint_frame == "detached_heading")
        return Predictions(heads=heads, coords=x.coords, mask=x.mask,
                           overflow={k: jnp.asarray(v, jnp.int32) for k, v in overflow.items()},
                           spatial_shape=x.spatial_shape, batch_size=x.batch_size, parts=parts)


def _part_logits(x: SparseVoxels, stride: int) -> dict:
    """`Predictions.parts` of a stage's output `x`, `stride` input voxels a cell. A stride-2 conv
    of odd kernel k and padding k // 2 centres output q on input 2q, so a row's receptive field is
    centred on input voxel q * stride, whose centre is half a voxel further."""
    logits = map_rows(x, nn.Dense(PART_CLASSES, name="parts")).features
    cells = x.coords[:, :0:-1].astype(jnp.float32) * stride + 0.5        # (x, y, z) voxels
    return {"logits": logits, "cells": cells, "batch": x.coords[:, 0], "mask": x.mask}


MODEL_KEYS = frozenset({
    "stem_channels", "conv2_channels", "stem_blocks", "stage_channels", "stage_down_kernels",
    "block_layout", "ssk", "squeeze_ratio", "attention", "attention_heads", "box_size",
    "stratified_window", "stratified_pool_stride", "hybrid", "hybrid_layers", "bev",
    "channel_compensation", "compensated_channels", "height_weights", "neck_channels",
    "head_channels", "direction_classifier", "capacities", "block_conv_bias", "hybrid_bias",
    "bn_momentum", "bn_epsilon", "plain_bn_momentum", "plain_bn_epsilon", "squeeze_norm",
    "part_stage", "keypoint_frame", "ssk_large_kernel", "ssk_large_dilation"})
CAPACITY_KEYS = frozenset(("conv2", *STAGE_NAMES, "bev", "neck"))


def stage_blocks(layout: str, *, ssk: bool, attention: str) -> tuple[tuple[str, ...], ...]:
    """Block kinds per stage from a layout name (BLOCK_LAYOUTS) or an explicit
    "b,b;b,b;b,b,b,b;b,b,b,b" string, with the SSK and attention switches applied."""
    if attention not in ATTENTION_KINDS:
        raise ValueError(f"attention must be one of {ATTENTION_KINDS}, got {attention!r}")
    stages = BLOCK_LAYOUTS.get(layout) or tuple(layout.split(";"))
    if len(stages) != len(STAGE_NAMES):
        raise ValueError(f"block_layout {layout!r} must name {len(STAGE_NAMES)} stages "
                         f"(one of {sorted(BLOCK_LAYOUTS)} or 'a,b;c,d;...')")
    result = []
    for stage in stages:
        blocks = []
        for kind in stage.split(","):
            if kind not in ("ssk", "res", "attn"):
                raise ValueError(f"block {kind!r} in layout {layout!r}: use ssk, res or attn")
            if kind == "attn":
                if attention != "none":
                    blocks.append(attention)
            else:
                blocks.append("ssk" if kind == "ssk" and ssk else "res")
        result.append(tuple(blocks))
    return tuple(result)


def build_model(config: ml_collections.ConfigDict, *, batch_size: int,
                bn_axis_name: str | None = None, remat: str = "none") -> VoxelKP:
    """VoxelKP from `config.model`; unknown or missing keys and invalid choices raise ValueError.

    batch_size: frames in one application of the model (the per-device batch under pmap and
    shard_map, the whole batch under jit). `config.model.capacities` are rows per frame; the
    compiled capacities are these times `batch_size`, so a batch of dense frames keeps every
    frame's voxels instead of dropping the last frames' rows.
    bn_axis_name: the mapped axis whose replicas share batch statistics (None: this application's
    rows only).
    remat: what the backward pass recomputes (`train.remat`, REMAT_KINDS); any setting gives the
    same parameters and values.
    """
    if batch_size < 1:
        raise ValueError(f"build_model needs batch_size >= 1 (frames per application), got "
                         f"{batch_size}")
    keys, cap_keys = set(config.keys()), set(config.capacities.keys())
    if keys != MODEL_KEYS or cap_keys != CAPACITY_KEYS:
        raise ValueError(f"config.model has unknown keys {sorted(keys - MODEL_KEYS)} / capacities "
                         f"{sorted(cap_keys - CAPACITY_KEYS)}, missing "
                         f"{sorted(MODEL_KEYS - keys)} / "
                         f"{sorted(CAPACITY_KEYS - cap_keys)}")
    if config.bev not in BEV_MODES:
        raise ValueError(f"model.bev must be one of {BEV_MODES}, got {config.bev!r}")
    if len(set(config.stage_channels[-NUM_FUSED:])) != 1:
        raise ValueError(f"the fused stages need equal channels, got {config.stage_channels}")
    if config.channel_compensation:
        neck_channels, head_channels = config.neck_channels, config.head_channels
    else:
        # As released, one width sets the height encoding, the neck and the heads, so without
        # compensation all three run at the fused stages' width (docs/design.md, Network).
        neck_channels = head_channels = config.stage_channels[-1]
    return VoxelKP(
        stem_channels=config.stem_channels,
        conv2_channels=config.conv2_channels,
        stem_blocks=config.stem_blocks,
        stage_channels=tuple(config.stage_channels),
        stage_down_kernels=tuple(config.stage_down_kernels),
        stage_blocks=stage_blocks(config.block_layout, ssk=config.ssk, attention=config.attention),
        capacities={name: rows * batch_size for name, rows in config.capacities.items()},
        hybrid=config.hybrid,
        hybrid_layers=config.hybrid_layers,
        squeeze_ratio=config.squeeze_ratio,
        attention_heads=config.attention_heads,
        box_size=tuple(config.box_size),
        stratified_window=tuple(config.stratified_window),
        stratified_pool_stride=config.stratified_pool_stride,
        bev=config.bev,
        channel_compensation=config.channel_compensation,
        compensated_channels=config.compensated_channels,
        height_weights=tuple(config.height_weights),
        neck_channels=neck_channels,
        head_channels=head_channels,
        direction_classifier=config.direction_classifier,
        block_conv_bias=config.block_conv_bias,
        hybrid_bias=config.hybrid_bias,
        bn_momentum=config.bn_momentum,
        bn_epsilon=config.bn_epsilon,
        plain_bn_momentum=config.plain_bn_momentum,
        plain_bn_epsilon=config.plain_bn_epsilon,
        squeeze_norm=config.squeeze_norm,
        ssk_large_kernel=config.ssk_large_kernel,
        ssk_large_dilation=config.ssk_large_dilation,
        bn_axis_name=bn_axis_name,
        remat=remat,
        part_stage=config.part_stage,
        keypoint_frame=config.keypoint_frame,
    )
