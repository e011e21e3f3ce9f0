"""Small random head grids and humans for the target and loss tests."""

import numpy as np

from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.model.predictions import HEAD_WIDTHS, HeadGrid, Predictions

GRID = HeadGrid(origin=(-4.8, -4.8), cell_size=(0.8, 0.8))
SHAPE = (12, 12)  # (H, W) head cells: 9.6 m square


def random_predictions(rng, batch=2, capacity=64, valid=50, head_scale=0.5, garbage=False):
    """Predictions with `valid` distinct (b, y, x) rows at random positions of the capacity; the
    other rows are padding (zero, or random values and coords with `garbage`)."""
    h, w = SHAPE
    flat = rng.choice(batch * h * w, valid, replace=False)
    coords = np.zeros((capacity, 3), np.int32)
    mask = np.zeros(capacity, bool)
    rows = rng.choice(capacity, valid, replace=False)
    coords[rows] = np.stack([flat // (h * w), flat % (h * w) // w, flat % w], axis=1)
    mask[rows] = True
    heads = {name: (rng.normal(size=(capacity, width)) * head_scale).astype(np.float32)
             for name, width in HEAD_WIDTHS.items()}
    if garbage:
        coords[~mask] = rng.integers(0, min(h, w), (capacity - valid, 3))
    else:
        heads = {name: np.where(mask[:, None], value, 0.0) for name, value in heads.items()}
    return Predictions(heads=heads, coords=coords, mask=mask, overflow={}, spatial_shape=SHAPE,
                       batch_size=batch)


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
