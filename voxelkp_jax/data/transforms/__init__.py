"""Training-time transforms of frame records, each `(FrameRecord, np.random.Generator) ->
FrameRecord`.

`filters`: which points and boxes training keeps; `gt_database`: ground-truth sampling (pasting
labelled humans); `object_augment` and `global_augment`: per-object and whole-scene augmentation,
put together by `augment`; `training_transform`: all of it in training order (docs/design.md,
Data).
"""

from voxelkp_jax.data.transforms.augment import (
    AugmentConfig,
    Transform,
    compose,
    train_augmentation,
)
from voxelkp_jax.data.transforms.filters import frames_with_keypoints
from voxelkp_jax.data.transforms.gt_database import (
    GroundTruthSampler,
    GTDatabase,
    build_gt_database,
)
from voxelkp_jax.data.transforms.training_transform import training_transform

__all__ = ["AugmentConfig", "GTDatabase", "GroundTruthSampler", "Transform", "build_gt_database",
           "compose", "frames_with_keypoints", "train_augmentation", "training_transform"]
