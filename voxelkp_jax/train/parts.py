"""Body-part labels and loss of one backbone stage's rows (`model.part_stage`, `loss.part_weight`):
dense supervision of the backbone beside the heads' regression, which trains one row per human.
Not in the paper or the released code.

    labels = part_labels(predictions.parts, keypoints, visibility, box_mask, grid, radius=0.5)
    loss = part_loss(predictions.parts, labels)

A row's label is the keypoint (0..13, `voxelkp_jax.keypoints.NAMES`) nearest the centre of its
receptive field among the labelled keypoints of its own frame's humans, when one lies within
`radius` metres; otherwise background (class NUM_KEYPOINTS). Telling a left wrist from a right
one takes the side a person faces, so every row on a body is pushed to carry the front/back cue
that the probes saw fade through the strided stages (docs/results/learning.md, section 2).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import optax

from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.model.grid import HeadGrid

BACKGROUND = NUM_KEYPOINTS
_ROWS_PER_STEP = 4096  # rows whose distances to every keypoint of their frame exist at once


def part_labels(parts: dict[str, jax.Array], keypoints: jax.Array, visibility: jax.Array,
                box_mask: jax.Array, grid: HeadGrid, *, radius: float) -> jax.Array:
    """[cap_s] int32: each row's part class (padding rows: BACKGROUND; the loss skips them).

    Args:
      parts: `Predictions.parts` (its "cells" [cap_s, 3] and "batch" [cap_s] are read).
      keypoints: [B, M, 14, 3] float32 metres; visibility: [B, M, 14] codes, 0 = not labelled.
      box_mask: [B, M] bool, the objects that count.
      grid: its voxel_origin and voxel_size place the rows (`HeadGrid.from_voxelization`).
      radius: metres from a row's centre to the keypoint it is labelled with, at most.
    """
    if grid.voxel_origin is None or grid.voxel_size is None:
        raise ValueError("part labels need the input voxels' geometry: build the grid with "
                         "HeadGrid.from_voxelization (voxelkp_jax.build.head_grid)")
    b, m = box_mask.shape
    chex.assert_shape(keypoints, (b, m, NUM_KEYPOINTS, 3))
    chex.assert_shape(visibility, (b, m, NUM_KEYPOINTS))
    centres = (jnp.asarray(grid.voxel_origin, jnp.float32)
               + parts["cells"] * jnp.asarray(grid.voxel_size, jnp.float32))     # [cap_s, 3]
    points = jnp.asarray(keypoints, jnp.float32).reshape(b, m * NUM_KEYPOINTS, 3)
    usable = (jnp.asarray(box_mask, bool)[..., None] & (jnp.asarray(visibility) > 0)).reshape(
        b, m * NUM_KEYPOINTS)
    frame = jnp.clip(parts["batch"], 0, b - 1)

    def label(row):
        centre, f = row
        d2 = jnp.sum((points[f] - centre) ** 2, axis=-1)                          # [M * 14]
        d2 = jnp.where(usable[f], d2, jnp.inf)
        nearest = jnp.argmin(d2)
        return jnp.where(d2[nearest] <= radius ** 2, nearest % NUM_KEYPOINTS, BACKGROUND)

    labels = jax.lax.map(label, (centres, frame), batch_size=_ROWS_PER_STEP)
    return jax.lax.stop_gradient(labels.astype(jnp.int32))


def part_loss(parts: dict[str, jax.Array], labels: jax.Array, axis_name: str | None = None
              ) -> jax.Array:
    """Softmax cross-entropy of `parts["logits"]` [cap_s, PART_CLASSES] against `labels` [cap_s],
    the mean over valid rows (`parts["mask"]`; with `axis_name`, over every replica's rows, and
    each replica returns its share)."""
    mask = parts["mask"]
    chex.assert_shape(labels, mask.shape)
    per_row = optax.softmax_cross_entropy_with_integer_labels(parts["logits"], labels)
    count = jnp.sum(mask, dtype=jnp.float32)
    if axis_name is not None:
        count = jax.lax.psum(count, axis_name)
    return jnp.sum(jnp.where(mask, per_row, 0.0)) / jnp.maximum(count, 1.0)
