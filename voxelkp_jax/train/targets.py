"""Ground truth -> training targets on the head grid (docs/design.md, Targets and losses).

Every object gets one positive: the valid head-grid voxel of its own sample nearest its box
centre, provided that voxel lies within the object's Gaussian radius; an object without one is
counted in `Targets.objects_without_positive` and contributes nothing to any loss. The heatmap
target of a valid voxel is the largest Gaussian of its sample's objects, each drawn around the
exact centre and around the positive voxel (so the positive is exactly 1), or, with
`gaussian_centre="positive"`, around the positive voxel alone (CenterPoint's one Gaussian at the
centre's own cell, here the nearest voxel: a steeper peak, lower targets on the neighbours).
Regression targets use the heads' encodings (docs/design.md, Heads).

Distances are measured in head cells in the (x, y) plane between the exact centre and the voxel's
index (a voxel at index ix stands for x = origin_x + ix * cell_x, the point decoding starts from).
The naive-3D head grid (coords (b, z, y, x)) is handled the same way: every z level of a column is
at the same (x, y) distance, the positive is the first such row in row order, and the heatmap is
drawn on every level.

Memory: assignment holds a few [B, M, cap] float32 arrays (batch 2, 32 objects, 30k rows: 7.7 MB
each), which is why the objects and voxels are compared all at once rather than per sample.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.data.batch import Batch
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.predictions import Predictions

MIN_OVERLAP = 0.1   # CenterNet gaussian_radius overlap
MIN_RADIUS = 2      # cells, after flooring
# Sizes below this (metres) are clamped before the log so that degenerate boxes stay finite.
MIN_BOX_SIZE = 1e-3
REGRESSED_HEADS = ("dim", "rot", "loc_x", "loc_y", "loc_z", "vis")
# Where an object's Gaussian is drawn around: its exact centre and its positive voxel (the larger
# of the two), or the positive voxel alone.
GAUSSIAN_CENTRES = ("centre_and_positive", "positive")


@dataclasses.dataclass(frozen=True)
class Targets:
    """What the losses compare the predictions with (a pytree).

    Attributes:
      heatmap: [cap] float32 in [0, 1], the Gaussian target; 0 on padding rows.
      positive_rows: [cap] bool, rows that are some object's positive.
      positive_index: [B, M] int32, the row of each object's positive (0 where it has none).
      positive: [B, M] bool, the object is valid and has a positive.
      regression: {name: [B, M, HEAD_WIDTHS[name]] float32} for dim, rot, loc_x, loc_y, loc_z and
        vis, in the heads' encodings relative to the positive voxel; 0 where `positive` is False.
      boxes: [B, M, 7] float32, ground-truth boxes (metres) for the IoU and DIoU losses.
      keypoints: [B, M, 14, 3] float32, ground-truth keypoints (metres) for the skeleton loss.
      visibility: [B, M, 14] int32, codes 0 missing / 1 occluded / 2 visible.
      objects_without_positive: [B] int32, valid objects of each sample without a positive.
      dense_weight: [cap] float32, for regression at every row of an object's Gaussian
        (TTFNet-style, `loss.dense_regression`): the row's heatmap target divided by the sum of
        the targets of the rows its object owns, so each object's rows weigh 1 together; 0 on rows
        no object owns and on padding rows. A row is owned by the object whose Gaussian is largest
        there if it lies within that object's radius of where its Gaussian is drawn (its centre
        or its positive; its positive alone under `gaussian_centre="positive"`).
      dense_regression: {name: [cap, width] float32}, the owning object's regression targets
        relative to each row (0 where `dense_weight` is 0).
      dense_boxes: [cap] int32 flat index b * M + m of each row's owner (0 where none).
    """

    heatmap: jax.Array
    positive_rows: jax.Array
    positive_index: jax.Array
    positive: jax.Array
    regression: dict[str, jax.Array]
    boxes: jax.Array
    keypoints: jax.Array
    visibility: jax.Array
    objects_without_positive: jax.Array
    dense_weight: jax.Array
    dense_regression: dict[str, jax.Array]
    dense_boxes: jax.Array


jax.tree_util.register_dataclass(
    Targets, data_fields=[f.name for f in dataclasses.fields(Targets)], meta_fields=[])


def gaussian_radius(length: jax.Array, width: jax.Array, min_overlap: float) -> jax.Array:
    """CenterNet's radius (cells, unfloored) for a box of `length` x `width` cells: the smallest
    of its three corner-shift cases' roots, in the form OpenPCDet and VoxelNeXt use (each root
    divided by 2 rather than by 2a)."""
    size_sum, area = length + width, length * width
    b1, c1 = size_sum, area * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + jnp.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2, c2 = 2 * size_sum, (1 - min_overlap) * area
    r2 = (b2 + jnp.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * size_sum, (min_overlap - 1) * area
    r3 = (b3 + jnp.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return jnp.minimum(jnp.minimum(r1, r2), r3)


def heatmap_radius(boxes: jax.Array, grid: HeadGrid, min_overlap: float = MIN_OVERLAP,
                   min_radius: int = MIN_RADIUS) -> jax.Array:
    """boxes [..., 7] -> [...] int32, the Gaussian radius in head cells, floored, at least
    `min_radius`."""
    length = boxes[..., 3] / grid.cell_size[0]
    width = boxes[..., 4] / grid.cell_size[1]
    radius = jnp.floor(gaussian_radius(length, width, min_overlap)).astype(jnp.int32)
    return jnp.maximum(radius, min_radius)


def bev_coords(coords: jax.Array) -> jax.Array:
    """Head-grid coords [..., 3] (b, y, x) or naive-3D [..., 4] (b, z, y, x) -> [..., 3] int32
    (b, y, x), the column each row lies in."""
    if coords.shape[-1] not in (3, 4):
        raise ValueError(f"head-grid coords must be (b, y, x) or (b, z, y, x), got a last axis "
                         f"of {coords.shape[-1]}")
    return jnp.asarray(coords[..., np.array([0, -2, -1])], jnp.int32)


def assign_targets(boxes: jax.Array, box_mask: jax.Array, keypoints: jax.Array,
                   visibility: jax.Array, predictions: Predictions, grid: HeadGrid, *,
                   min_overlap: float = MIN_OVERLAP, min_radius: int = MIN_RADIUS,
                   gaussian_centre: str = "centre_and_positive") -> Targets:
    """Targets of B samples' objects on the predictions' head grid.

    Args:
      boxes: [B, M, 7] float32 (cx, cy, cz, l, w, h, heading), metres.
      box_mask: [B, M] bool, valid objects.
      keypoints: [B, M, 14, 3] float32, metres.
      visibility: [B, M, 14] integer codes 0 / 1 / 2.
      predictions: only its coords [cap, 3 or 4], mask [cap] and batch_size are read.
      grid: where the head cells lie.
      min_overlap, min_radius: the Gaussian radius (`heatmap_radius`).
      gaussian_centre: one of GAUSSIAN_CENTRES.
    """
    if gaussian_centre not in GAUSSIAN_CENTRES:
        raise ValueError(f"gaussian_centre must be one of {GAUSSIAN_CENTRES}, got "
                         f"{gaussian_centre!r}")
    b, m = box_mask.shape
    chex.assert_shape(boxes, (b, m, 7))
    chex.assert_shape(keypoints, (b, m, NUM_KEYPOINTS, 3))
    chex.assert_shape(visibility, (b, m, NUM_KEYPOINTS))
    if predictions.batch_size != b:
        raise ValueError(f"the predictions hold {predictions.batch_size} samples but the ground "
                         f"truth {b}; pass the boxes of the batch the model was run on")
    boxes = jnp.asarray(boxes, jnp.float32)
    keypoints = jnp.asarray(keypoints, jnp.float32)
    origin = jnp.asarray(grid.origin, jnp.float32)
    cell = jnp.asarray(grid.cell_size, jnp.float32)

    columns = bev_coords(predictions.coords)                                    # [cap, 3]
    row_sample = columns[:, 0]
    row_xy = columns[:, :0:-1].astype(jnp.float32)                              # [cap, 2] (x, y)
    in_sample = (row_sample[None] == jnp.arange(b)[:, None]) & predictions.mask[None]  # [B, cap]
    centre = (boxes[..., :2] - origin) / cell                                   # [B, M, 2] cells
    exact_d2 = jnp.sum((row_xy - centre[:, :, None]) ** 2, axis=-1)             # [B, M, cap]
    exact_d2 = jnp.where(in_sample[:, None], exact_d2, jnp.inf)
    nearest_d2 = jnp.min(exact_d2, axis=-1)                                     # [B, M]
    radius = heatmap_radius(boxes, grid, min_overlap, min_radius)
    box_mask = jnp.asarray(box_mask, bool)
    positive = box_mask & (nearest_d2 <= (radius ** 2).astype(jnp.float32))
    positive_index = jnp.where(positive, jnp.argmin(exact_d2, axis=-1), 0).astype(jnp.int32)

    positive_xy = row_xy[positive_index]                                        # [B, M, 2]
    positive_d2 = jnp.sum((row_xy - positive_xy[:, :, None]) ** 2, axis=-1)     # [B, M, cap]
    sigma = (2 * radius + 1).astype(jnp.float32) / 6
    # max of the two Gaussians is the Gaussian of the smaller distance; the positive gets exp(0).
    near_d2 = (positive_d2 if gaussian_centre == "positive"
               else jnp.minimum(exact_d2, positive_d2))                         # [B, M, cap]
    gaussian = jnp.exp(-near_d2 / (2 * sigma[..., None] ** 2))
    gaussian = jnp.where(positive[..., None] & in_sample[:, None], gaussian, 0.0)
    heatmap = jnp.max(gaussian, axis=(0, 1))                                    # [cap]
    cap = predictions.mask.shape[0]
    owner = jnp.argmax(gaussian.reshape(b * m, cap), axis=0).astype(jnp.int32)  # [cap]
    # A row is owned within its owner's radius (the Gaussian itself never reaches 0).
    near_d2 = near_d2.reshape(b * m, cap)
    owner_radius = radius.reshape(b * m)[owner].astype(jnp.float32)
    owned = (heatmap > 0) & (jnp.take_along_axis(near_d2, owner[None], axis=0)[0]
                             <= owner_radius ** 2)
    owner_total = jnp.zeros(b * m).at[owner].add(jnp.where(owned, heatmap, 0.0))
    dense_weight = jnp.where(owned, heatmap / jnp.maximum(owner_total[owner], 1e-12), 0.0)
    positive_rows = jnp.zeros(cap, bool).at[positive_index].max(positive)

    def at_positive(x):
        return jnp.where(positive.reshape(b, m, *(1,) * (x.ndim - 2)), x, 0.0)

    keypoint_cells = (keypoints[..., :2] - origin) / cell                       # [B, M, 14, 2]
    points = jnp.concatenate([centre[:, :, None], keypoint_cells], axis=2)       # [B, M, 15, 2]
    regression = _regression(points - positive_xy[:, :, None], boxes, keypoints, visibility)
    flat = jax.tree.map(lambda x: x.reshape(b * m, *x.shape[2:]),
                        (points, boxes, keypoints, jnp.asarray(visibility, jnp.float32)))
    dense_points, dense_box, dense_keypoints, dense_visibility = jax.tree.map(
        lambda x: x[owner], flat)
    dense_regression = _regression(dense_points - row_xy[:, None], dense_box, dense_keypoints,
                                   dense_visibility)
    dense_regression = jax.tree.map(
        lambda x: jnp.where(owned.reshape(cap, *(1,) * (x.ndim - 1)), x, 0.0), dense_regression)
    return Targets(
        heatmap=heatmap, positive_rows=positive_rows, positive_index=positive_index,
        positive=positive, regression={k: at_positive(v) for k, v in regression.items()},
        boxes=at_positive(boxes), keypoints=at_positive(keypoints),
        visibility=jnp.where(positive[..., None], jnp.asarray(visibility, jnp.int32), 0),
        objects_without_positive=jnp.sum(box_mask & ~positive, axis=1, dtype=jnp.int32),
        dense_weight=dense_weight, dense_regression=dense_regression,
        dense_boxes=jnp.where(owned, owner, 0))


def _regression(offsets: jax.Array, boxes: jax.Array, keypoints: jax.Array,
                visibility: jax.Array) -> dict[str, jax.Array]:
    """The heads' encodings of objects [..., 7] seen from rows whose offsets (cells) to the box
    centre and the keypoints are `offsets` [..., 15, 2]."""
    heading = boxes[..., 6]
    return {
        "dim": jnp.log(jnp.maximum(boxes[..., 3:6], MIN_BOX_SIZE)),
        "rot": jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1),
        "loc_x": offsets[..., 0],
        "loc_y": offsets[..., 1],
        "loc_z": jnp.concatenate([boxes[..., 2:3], keypoints[..., 2]], axis=-1),
        "vis": jnp.asarray(visibility, jnp.float32),
    }


def target_options(loss_config) -> dict:
    """assign_targets' keywords from `config.loss`."""
    return dict(min_overlap=loss_config.gaussian_overlap,
                min_radius=loss_config.gaussian_min_radius,
                gaussian_centre=loss_config.gaussian_centre)


def targets_for_batch(batch: Batch, predictions: Predictions, grid: HeadGrid,
                      **options) -> Targets:
    """`assign_targets` of a `Batch`'s objects; `options` are assign_targets' keywords."""
    return assign_targets(batch.boxes, batch.box_mask, batch.keypoints, batch.visibility,
                          predictions, grid, **options)
