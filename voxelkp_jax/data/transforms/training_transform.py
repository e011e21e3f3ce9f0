"""The whole per-frame training processing (docs/design.md, Data), as one `(frame, rng) -> frame`
transform.

Order, and why:
1. Remove the points inside boxes without keypoints, while those boxes are still known.
2. Paste database humans (when a database is given); every box of the scene, labelled or not, blocks
   a paste, so a human is never pasted into a vehicle.
3. Keep only humans with keypoints as training objects (`filters` says what happens to the others).
4. Augment (per-object, then whole-scene).
5. Drop boxes that augmentation moved out of the point range, and boxes left without points.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import ml_collections

from voxelkp_jax.data.transforms import filters
from voxelkp_jax.data.transforms.augment import (
    Transform,
    augment_config,
    compose,
    train_augmentation,
)
from voxelkp_jax.data.transforms.gt_database import GroundTruthSampler, GTDatabase

DEFAULT_AUGMENT = ml_collections.FrozenConfigDict(augment_config())  # the paper's numbers


def _without_rng(step):
    return lambda frame, rng: step(frame)


def training_transform(point_range: Sequence[float],
                       augment: ml_collections.ConfigDict | None = DEFAULT_AUGMENT,
                       database: GTDatabase | None = None, *, max_pasted: int = 10,
                       min_pasted_points: int = 5) -> Transform:
    """The training transform for frames voxelized over `point_range`.

    Args:
      point_range: (x0, y0, z0, x1, y1, z1) of the voxelizer; boxes whose centre leaves it go.
      augment: augmentation numbers (`augment_config()`, a run config's `input.augment`), or
        None for none (filters and pasting only).
      database: ground-truth database for pasting, or None to paste nothing.
      max_pasted: humans pasted per frame at most.
      min_pasted_points: fewest points a database human needs to be pasted.
    """
    steps = [_without_rng(filters.remove_points_in_unlabelled_boxes)]
    if database is not None:
        steps.append(GroundTruthSampler(database, max_objects=max_pasted,
                                        min_points=min_pasted_points))
    steps.append(_without_rng(filters.keep_training_objects))
    if augment is not None:
        steps.append(train_augmentation(augment))
    steps.append(_without_rng(functools.partial(filters.drop_boxes_outside_range,
                                                point_range=tuple(point_range))))
    steps.append(_without_rng(filters.drop_empty_boxes))
    return compose(steps)
