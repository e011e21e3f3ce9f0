"""Small random head grids and humans for the target and loss tests."""

import dataclasses

import numpy as np

from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.predictions import HEAD_WIDTHS, Predictions

GRID = HeadGrid(origin=(-4.8, -4.8), cell_size=(0.8, 0.8))
SHAPE = (12, 12)  # (H, W) head cells: 9.6 m square


def random_predictions(rng, batch=2, capacity=64, valid=50, head_scale=0.5):
    """Predictions with `valid` distinct (b, y, x) rows at random positions of the capacity; the
    other rows are zero padding."""
    h, w = SHAPE
    flat = rng.choice(batch * h * w, valid, replace=False)
    coords = np.zeros((capacity, 3), np.int32)
    mask = np.zeros(capacity, bool)
    rows = rng.choice(capacity, valid, replace=False)
    coords[rows] = np.stack([flat // (h * w), flat % (h * w) // w, flat % w], axis=1)
    mask[rows] = True
    heads = {name: np.where(mask[:, None], rng.normal(size=(capacity, width)) * head_scale, 0.0
                            ).astype(np.float32) for name, width in HEAD_WIDTHS.items()}
    return Predictions(heads=heads, coords=coords, mask=mask, overflow={}, spatial_shape=SHAPE,
                       batch_size=batch)


def with_garbage_padding(predictions, rng):
    """The same valid rows; random heads and coords (inside the grid) on the padding rows."""
    padding = ~np.asarray(predictions.mask)
    coords = np.array(predictions.coords)
    coords[padding] = rng.integers(0, min(SHAPE), (int(np.sum(padding)), 3))
    heads = {name: np.where(padding[:, None], rng.normal(size=value.shape), value
                            ).astype(np.float32) for name, value in predictions.heads.items()}
    return dataclasses.replace(predictions, heads=heads, coords=coords)


def with_garbage_objects(boxes, box_mask, rng):
    """The same valid boxes; random numbers in the padded objects' rows."""
    boxes = np.array(boxes)
    boxes[~box_mask] = rng.normal(size=(int(np.sum(~box_mask)), 7))
    return boxes


def random_humans(rng, batch=2, max_objects=5, valid=(4, 3)):
    """(boxes [B, M, 7], box_mask [B, M], keypoints [B, M, 14, 3], visibility [B, M, 14]) of
    human-sized boxes inside the grid; padded objects are zero."""
    m = max_objects
    sizes = np.stack([rng.uniform(0.5, 1.0, (batch, m)), rng.uniform(0.4, 0.9, (batch, m)),
                      rng.uniform(1.4, 1.9, (batch, m))], axis=-1)
    centres = np.concatenate([rng.uniform(-4.0, 4.0, (batch, m, 2)),
                              sizes[..., 2:] / 2 + rng.uniform(-0.2, 0.2, (batch, m, 1))], axis=-1)
    boxes = np.concatenate([centres, sizes, rng.uniform(-np.pi, np.pi, (batch, m, 1))], axis=-1)
    keypoints = centres[:, :, None] + rng.uniform(-0.4, 0.4, (batch, m, NUM_KEYPOINTS, 3))
    visibility = rng.integers(0, 3, (batch, m, NUM_KEYPOINTS))
    box_mask = np.arange(m)[None] < np.asarray(valid)[:, None]
    zero = ~box_mask
    boxes[zero], keypoints[zero], visibility[zero] = 0, 0, 0
    return (boxes.astype(np.float32), box_mask, keypoints.astype(np.float32),
            visibility.astype(np.int8))


def predictions_from_targets(predictions, targets, rng=None, noise=0.0, logit=20.0):
    """`predictions` with each positive row set to its object's targets (plus Gaussian `noise`),
    heatmap logits +`logit` at positives and -`logit` elsewhere, iou 1: a (nearly) perfect
    network."""
    positive = np.asarray(targets.positive)
    rows = np.asarray(targets.positive_index)[positive]
    heads = {name: np.array(value, np.float32) for name, value in predictions.heads.items()}
    for name, target in targets.regression.items():
        values = np.asarray(target)[positive]
        if noise:
            values = values + noise * rng.normal(size=values.shape)
        heads[name][rows] = values
    heads["iou"][rows] = 1.0
    heads["hm"][:, 0] = np.where(np.asarray(targets.positive_rows), logit, -logit)
    valid = np.asarray(predictions.mask)[:, None]
    heads = {name: np.where(valid, value, 0.0).astype(np.float32) for name, value in heads.items()}
    return dataclasses.replace(predictions, heads=heads)


def without_shared_positives(box_mask, targets):
    """`box_mask` without the objects whose positive row an earlier object already holds (a
    perfect network can only fit one object per row)."""
    index, positive = np.asarray(targets.positive_index), np.asarray(targets.positive)
    keep, taken = np.array(box_mask), set()
    for s, o in zip(*np.nonzero(positive), strict=True):
        keep[s, o] = index[s, o] not in taken
        taken.add(index[s, o])
    return keep
