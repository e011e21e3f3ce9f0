"""The training augmentation: per-object transforms, then whole-scene ones (docs/design.md, Data).

Every step is a pure function `(FrameRecord, np.random.Generator) -> FrameRecord`; all randomness
comes from the generator passed in, so a frame's augmentation is fixed by its seed. The defaults are
the paper's and the released config's numbers. Setting a probability to 0 (or a range to its
identity) switches a step off.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import ml_collections
import numpy as np

from voxelkp_jax import settings
from voxelkp_jax.data.frame import FrameRecord
from voxelkp_jax.data.transforms import global_augment, object_augment

Transform = Callable[[FrameRecord, np.random.Generator], FrameRecord]


def augment_config(**overrides) -> ml_collections.ConfigDict:
    """Probabilities and ranges of the training augmentation (angles in radians; the paper's
    numbers), `overrides` applied and checked."""
    config = settings.section(dict(
        mirror_x_prob=0.5,
        mirror_y_prob=0.5,
        max_rotation=float(np.pi / 4),
        scale_range=(0.95, 1.05),
        max_object_rotation=float(np.pi / 20),
        object_scale_range=(0.95, 1.05),
        frustum_dropout_prob=0.05,
        frustum_dropout_max_fraction=0.2,
        inter_object_noise_prob=0.3,
        inter_object_noise_fraction=0.1,
        jitter_prob=0.3,
        jitter_fraction=0.2,
        jitter_sigma=0.2,
    ), overrides, "augment")
    check_augment_config(config)
    return config


def check_augment_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first augmentation setting out of its range."""
    for name in ("mirror_x_prob", "mirror_y_prob", "frustum_dropout_prob",
                 "inter_object_noise_prob", "jitter_prob", "frustum_dropout_max_fraction",
                 "inter_object_noise_fraction", "jitter_fraction"):
        if not 0.0 <= config[name] <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {config[name]}")
    for name in ("scale_range", "object_scale_range"):
        low, high = config[name]
        if not 0 < low <= high:
            raise ValueError(f"{name} must be (low, high) with 0 < low <= high, "
                             f"got {tuple(config[name])}")


def compose(transforms: Sequence[Transform]) -> Transform:
    """One transform that applies `transforms` in order, all drawing from the same generator."""
    transforms = tuple(transforms)

    def apply(frame: FrameRecord, rng: np.random.Generator) -> FrameRecord:
        for transform in transforms:
            frame = transform(frame, rng)
        return frame

    return apply


def train_augmentation(config: ml_collections.ConfigDict | None = None) -> Transform:
    """The augmentation of docs/design.md, Data, with `config`'s numbers (`augment_config()`
    or a run config's `input.augment`; the paper's when None).

    Order: object rotation, object scaling, frustum dropout, inter-object noise, point jitter
    (while the objects stand where the labels put them), then mirror, rotation and scaling of the
    whole scene.
    """
    c = augment_config() if config is None else config
    check_augment_config(c)
    return compose([
        functools.partial(object_augment.random_object_rotation, max_angle=c.max_object_rotation),
        functools.partial(object_augment.random_object_scaling, low=c.object_scale_range[0],
                          high=c.object_scale_range[1]),
        functools.partial(object_augment.frustum_dropout, prob=c.frustum_dropout_prob,
                          max_fraction=c.frustum_dropout_max_fraction),
        functools.partial(object_augment.inter_object_noise, prob=c.inter_object_noise_prob,
                          fraction=c.inter_object_noise_fraction),
        functools.partial(object_augment.point_jitter, prob=c.jitter_prob,
                          fraction=c.jitter_fraction, sigma=c.jitter_sigma),
        functools.partial(global_augment.random_mirror, prob_x=c.mirror_x_prob,
                          prob_y=c.mirror_y_prob),
        functools.partial(global_augment.random_rotation, max_angle=c.max_rotation),
        functools.partial(global_augment.random_scaling, low=c.scale_range[0],
                          high=c.scale_range[1]),
    ])
