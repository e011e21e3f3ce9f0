"""The input side of a run, built from its config: the data splits (procedural ones are made on
first use and cached), the batcher and the training and validation iterators.

The dataclasses of the data package are built here from the one run config: `BatchConfig` from
`config.data` and `config.input`, `AugmentConfig` from `config.input.augment`, `SyntheticConfig`
(with its `LidarConfig`) from `config.input.synthetic`.
"""

from __future__ import annotations

import json
from pathlib import Path

import ml_collections

from experiments.make_synthetic import make_dataset
from voxelkp_jax.data.batch import BatchConfig, Batcher
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.data.pipeline import InputIterator
from voxelkp_jax.data.sources.synthetic import SyntheticConfig
from voxelkp_jax.data.transforms import AugmentConfig, filters, training_transform

DATASET_KINDS = ("synthetic", "folder")
SPLITS = ("train", "val")


def batch_config(config: ml_collections.ConfigDict) -> BatchConfig:
    data = config.data
    return BatchConfig(point_range=tuple(data.point_range), voxel_size=tuple(data.voxel_size),
                       max_points_per_voxel=data.max_points_per_voxel,
                       max_voxels=data.max_voxels, point_capacity=config.input.point_capacity,
                       max_objects=config.input.max_objects)


def augment_config(input_config: ml_collections.ConfigDict) -> AugmentConfig | None:
    if not input_config.augment_enabled:
        return None
    values = input_config.augment.to_dict()
    return AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def synthetic_config(input_config: ml_collections.ConfigDict) -> SyntheticConfig:
    return SyntheticConfig.from_dict(input_config.synthetic.to_dict())


def _split_spec(input_config: ml_collections.ConfigDict, split: str) -> dict:
    """What a procedural split's index.json must record to be this config's split (as JSON
    values: tuples are lists there)."""
    return json.loads(json.dumps({"seed": input_config[f"{split}_seed"],
                                  "frames": input_config[f"{split}_frames"],
                                  "config": synthetic_config(input_config).to_dict()}))


def _recorded(dataset: Dataset) -> dict:
    info = dataset.info
    return {"seed": info.get("seed"), "frames": info.get("frames"), "config": info.get("config")}


def open_splits(input_config: ml_collections.ConfigDict, make_missing: bool = True
                ) -> dict[str, Dataset]:
    """{"train": Dataset, "val": Dataset} under `input.data_dir`. Procedural splits that are missing
    are generated (with a progress bar) when `make_missing`; an existing one must have been made
    from the same seed, frame count and generator config."""
    kind = input_config.dataset
    if kind not in DATASET_KINDS:
        raise ValueError(f"input.dataset must be one of {DATASET_KINDS}, got {kind!r}")
    if input_config.train_seed == input_config.val_seed and kind == "synthetic":
        raise ValueError("input.train_seed and input.val_seed must differ, or validation frames "
                         "would repeat training frames")
    root = Path(input_config.data_dir)
    splits = {}
    for split in SPLITS:
        folder = root / split
        if kind == "synthetic" and make_missing and not (folder / "index.json").exists():
            spec = _split_spec(input_config, split)
            make_dataset(str(folder), spec["frames"], spec["seed"], synthetic_config(input_config),
                         workers=input_config.generator_workers)
        splits[split] = Dataset(folder)
        if kind == "synthetic":
            wanted = _split_spec(input_config, split)
            recorded = _recorded(splits[split])
            if recorded != wanted:
                differing = sorted(k for k in wanted if recorded[k] != wanted[k])
                raise ValueError(f"{folder} was made with another {', '.join(differing)} than "
                                 f"input.{split}_seed / {split}_frames / synthetic ask for; "
                                 "delete it or point input.data_dir elsewhere")
    return splits


def train_iterator(config: ml_collections.ConfigDict, source: Dataset, batcher: Batcher, *,
                   batch_size: int, process_index: int, process_count: int) -> InputIterator:
    """Endless shuffled, augmented batches of `batch_size` frames (this process's share) of the
    frames with keypoint labels."""
    c = config.input
    transform = training_transform(config.data.point_range, augment_config(c))
    return InputIterator(source, batcher, batch_size=batch_size, seed=config.train.seed,
                         transform=transform, indices=filters.frames_with_keypoints(source),
                         process_index=process_index, process_count=process_count,
                         prefetch=c.prefetch, frame_workers=c.frame_workers)

