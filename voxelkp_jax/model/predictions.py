"""What the model hands to training and decoding: `Predictions`, the per-voxel head outputs on the
head grid (`voxelkp_jax.model.grid.HeadGrid` says where its cells lie in the vehicle frame).

The head encodings (docs/design.md, "Heads"): a voxel at head-grid index (ix, iy) predicts the box
centre and each keypoint as x = origin_x + (ix + loc_x) * cell_x (same for y), absolute z in metres,
log(l, w, h), (cos, sin) of the heading, the 3D IoU mapped to [-1, 1] and a visibility regressed
towards 0 / 1 / 2.
"""

from __future__ import annotations

import dataclasses
import math

import jax

from voxelkp_jax.keypoints import NUM_KEYPOINTS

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
# Heads a config may add (`model.direction_classifier`); the released model has none of them.
OPTIONAL_HEAD_WIDTHS = {
    "dir": 2,                     # SECOND's direction classifier: logits of the heading's half-turn
}
# A per-row classifier on one backbone stage (`model.part_stage`, training only): which of the 14
# keypoints a row's cell centre lies nearest, or none within `loss.part_radius` (the last class).
PART_CLASSES = NUM_KEYPOINTS + 1
# SECOND's dir_offset: bin 0 holds headings in [offset, offset + pi), bin 1 the other half turn.
DIRECTION_OFFSET = math.pi / 4


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Per-voxel outputs on the head tensor (the BEV grid, or the 3D grid for naive3d).

    Attributes:
      heads: {name: [cap, width] float32} for every head of HEAD_WIDTHS and the configured ones of
        OPTIONAL_HEAD_WIDTHS, zero on padding rows.
      coords: [cap, 3] int32 (b, y, x), or [cap, 4] (b, z, y, x) for naive3d.
      mask: [cap] bool, valid rows.
      overflow: {capacity name: int32 scalar}, active sites dropped because a capacity was too small
        (and, for "bev", sites aligned outside the grid); all zero when nothing was lost.
      spatial_shape: static (H, W) of the head grid ((Z, H, W) for naive3d).
      batch_size: static B.
      parts: with `model.part_stage`, that stage's rows (capacity cap_s): "logits" [cap_s,
        PART_CLASSES] float32; "cells" [cap_s, 3] float32, the centre (x, y, z) of each row's
        receptive field in input voxels (0.5 is the first voxel's centre); "batch" [cap_s]
        int32, its frame; "mask" [cap_s] bool. None without.
    """

    heads: dict[str, jax.Array]
    coords: jax.Array
    mask: jax.Array
    overflow: dict[str, jax.Array]
    spatial_shape: tuple[int, ...]
    batch_size: int
    parts: dict[str, jax.Array] | None = None


jax.tree_util.register_dataclass(Predictions,
                                 data_fields=["heads", "coords", "mask", "overflow", "parts"],
                                 meta_fields=["spatial_shape", "batch_size"])
