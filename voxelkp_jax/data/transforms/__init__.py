"""Training-time transforms of frame records, each `(FrameRecord, np.random.Generator) ->
FrameRecord`.

`filters`: which points and boxes training keeps; `gt_database`: ground-truth sampling (pasting
labelled humans); `object_augment` and `global_augment`: per-object and whole-scene augmentation,
put together by `augment`; `training_transform`: all of it in training order (docs/design.md,
Data).
"""

from voxelkp_jax.data.transforms.augment import (
    Transform,
    augment_config,
    check_augment_config,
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

__all__ = ["GTDatabase", "GroundTruthSampler", "Transform", "augment_config", "build_gt_database",
           "check_augment_config", "compose", "frames_with_keypoints", "train_augmentation",
           "training_transform"]
