"""The input side of a run, built from its config: the data splits (procedural ones are made on
first use and cached, or by `experiments.make_synthetic`) and the training iterator (the batcher is
`voxelkp_jax.build.batcher`). Every command opens a run's splits here, and so can a notebook:

    splits = voxelkp_jax.inputs.open_splits(config.input, make_missing=False)   # {"train", "val"}

The generator and the augmentation read their sections of the run config as they are
(`config.input.synthetic`, `config.input.augment`: `synthetic_config()` and `augment_config()`
give the defaults), as the model reads `config.model`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

import voxelkp_jax
from voxelkp_jax.data.batch import Batcher
from voxelkp_jax.data.frame import (
    INDEX_FILE,
    Dataset,
    FrameFileError,
    check_dataset_target,
    write_dataset,
)
from voxelkp_jax.data.pipeline import InputIterator
from voxelkp_jax.data.transforms import filters, training_transform
from voxelkp_jax.synthetic import check_synthetic_config, dataset_frame_seed, generate_frame
from voxelkp_jax.synthetic.given_poses import check_poses

DATASET_KINDS = ("synthetic", "folder")
SPLITS = ("train", "val")


def augmentation(input_config: ml_collections.ConfigDict) -> ml_collections.ConfigDict | None:
    """The training augmentation's section `input.augment` (`train_augmentation` checks it); None
    when `input.augment_enabled` is off."""
    return input_config.augment if input_config.augment_enabled else None


def _frame(index: int, seed: int, config: ml_collections.ConfigDict, poses: np.ndarray | None):
    return generate_frame(dataset_frame_seed(seed, index), config, poses)


def make_dataset(out: str, frames: int, seed: int, config: ml_collections.ConfigDict,
                 workers: int = 1, poses: np.ndarray | None = None,
                 poses_source: str | None = None, overwrite: bool = False) -> Dataset:
    """Generates and writes `frames` procedural frames of `config` (`synthetic_config()`, a run
    config's `input.synthetic`) in `workers` processes (same result for any count); frame i gets
    seed `seed * 2**32 + i`, so datasets of different seeds share no frame. With `poses`
    ([P, 14, 3], read from `poses_source`) every person takes one of them. `out` must be missing
    or empty unless `overwrite` (`write_dataset`)."""
    for name, value, low in (("frames", frames, 1), ("seed", seed, 0), ("workers", workers, 1)):
        check_integer(name, value, low)
    check_synthetic_config(config)
    check_dataset_target(out, overwrite)  # before the workers start, not after the first frame
    info = {"source": "synthetic", "generator": "voxelkp_jax.synthetic",
            "version": voxelkp_jax.__version__, "seed": seed, "frames": frames,
            "frame_seed": "seed * 2**32 + index", "config": config.to_dict()}
    if poses is not None:
        poses = check_poses(poses)
        info["poses"] = poses_record(poses, poses_source)
    make = functools.partial(_frame, seed=seed, config=config, poses=poses)
    bar = dict(total=frames, desc="frames", unit="frame")
    if workers == 1:
        return write_dataset(out, tqdm(map(make, range(frames)), **bar), info, overwrite)
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return write_dataset(out, tqdm(pool.imap(make, range(frames)), **bar), info, overwrite)


def check_integer(name: str, value, low: int) -> None:
    """Raises ValueError unless `value` (a generator's count or seed) is an integer >= `low`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} is {value!r}; it must be an integer of at least {low}")


def poses_record(poses: np.ndarray | None, source: str | None) -> dict | None:
    """What a dataset's index records of the poses its people were drawn in."""
    if poses is None:
        return None
    return {"file": source, "count": len(poses),
            "sha256": hashlib.sha256(np.ascontiguousarray(poses).tobytes()).hexdigest()}


def split_folder(input_config: ml_collections.ConfigDict, split: str) -> Path:
    """Where a split's dataset lives: `input.data_dir/<split>`."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {SPLITS}")
    return Path(input_config.data_dir) / split


def _split_spec(input_config: ml_collections.ConfigDict, split: str, poses=None) -> dict:
    """What a procedural split's index.json must record to be this config's split (as JSON
    values: tuples are lists there)."""
    return json.loads(json.dumps({"seed": input_config[f"{split}_seed"],
                                  "frames": input_config[f"{split}_frames"],
                                  "config": input_config.synthetic.to_dict(),
                                  "poses": poses}))


def _recorded(dataset: Dataset) -> dict:
    info = dataset.info
    return {"seed": info.get("seed"), "frames": info.get("frames"), "config": info.get("config"),
            "poses": info.get("poses")}


def check_split_config(input_config: ml_collections.ConfigDict, split: str) -> None:
    """Raises ValueError naming the key when a value generating the split would use is wrong."""
    check_integer(f"input.{split}_frames", input_config[f"{split}_frames"], 1)
    check_integer(f"input.{split}_seed", input_config[f"{split}_seed"], 0)
    check_integer("input.generator_workers", input_config.generator_workers, 1)
    check_synthetic_config(input_config.synthetic)
    if input_config.train_seed == input_config.val_seed:
        raise ValueError("input.train_seed and input.val_seed must differ, or validation frames "
                         "would repeat training frames")


def existing_split(input_config: ml_collections.ConfigDict, split: str, make_missing: bool = True,
                   poses: np.ndarray | None = None, poses_source: str | None = None,
                   overwrite: bool = False) -> Dataset | None:
    """The split's Dataset when it is there and is this config's, or None when it is to be made;
    raises, before anything is written, when it can be neither.

    A procedural split is to be made when it is missing and `make_missing`, or when it is another
    split and `overwrite`; a missing split is refused when not `make_missing` (a reader must not
    spend minutes writing one), another split is refused unless `overwrite`, and so is a folder
    holding other files (`check_dataset_target`).
    """
    kind = input_config.dataset
    if kind not in DATASET_KINDS:
        raise ValueError(f"input.dataset must be one of {DATASET_KINDS}, got {kind!r}")
    folder = split_folder(input_config, split)
    if kind != "synthetic":
        return Dataset(folder)
    check_split_config(input_config, split)
    if not (folder / INDEX_FILE).exists():
        if not make_missing:
            raise FrameFileError(
                f"{folder.absolute()}: no {split} split there (input.data_dir is "
                f"{input_config.data_dir!r}, relative to where the command runs); make it with "
                "`python -m experiments.make_synthetic --config=FILE` (the run's config.json or "
                "config file), or point --config.input.data_dir at the folder holding the splits")
        check_dataset_target(folder, overwrite)
        return None
    try:
        dataset = Dataset(folder)
    except FrameFileError:
        if overwrite:
            return None
        raise
    recorded = _recorded(dataset)
    wanted = _split_spec(input_config, split, poses_record(poses, poses_source))
    if recorded == wanted:
        return dataset
    if overwrite and make_missing:
        return None
    differing = sorted(k for k in wanted if recorded[k] != wanted[k])
    raise ValueError(f"{folder} was made with another {', '.join(differing)} than "
                     f"input.{split}_seed / {split}_frames / synthetic (and --poses) ask for; "
                     "point input.data_dir elsewhere, or replace it with `python -m "
                     "experiments.make_synthetic --overwrite`")


def make_split(input_config: ml_collections.ConfigDict, split: str,
               poses: np.ndarray | None = None, poses_source: str | None = None,
               overwrite: bool = False) -> Dataset:
    """Generates the procedural split (with a progress bar), its people in `poses` if given."""
    return make_dataset(str(split_folder(input_config, split)), input_config[f"{split}_frames"],
                        input_config[f"{split}_seed"], input_config.synthetic,
                        workers=input_config.generator_workers, poses=poses,
                        poses_source=poses_source, overwrite=overwrite)


def open_split(input_config: ml_collections.ConfigDict, split: str, make_missing: bool = True,
               poses: np.ndarray | None = None, poses_source: str | None = None,
               overwrite: bool = False) -> Dataset:
    """The split's Dataset, made first when `existing_split` says so."""
    return open_splits(input_config, make_missing, poses, poses_source, overwrite, (split,))[split]


def open_splits(input_config: ml_collections.ConfigDict, make_missing: bool = True,
                poses: np.ndarray | None = None, poses_source: str | None = None,
                overwrite: bool = False, splits=SPLITS) -> dict[str, Dataset]:
    """{split: Dataset} of `splits` under `input.data_dir`, as `open_split` opens them; every split
    is checked before any is written, so a bad value of the second does not come after minutes of
    writing the first."""
    found = {split: existing_split(input_config, split, make_missing, poses, poses_source,
                                   overwrite) for split in splits}
    return {split: make_split(input_config, split, poses, poses_source, overwrite)
            if dataset is None else dataset for split, dataset in found.items()}


def train_iterator(config: ml_collections.ConfigDict, source: Dataset, batcher: Batcher, *,
                   batch_size: int, process_index: int, process_count: int) -> InputIterator:
    """Endless shuffled, augmented batches of `batch_size` frames (this process's share) of the
    frames with keypoint labels."""
    c = config.input
    transform = training_transform(config.data.point_range, augmentation(c))
    return InputIterator(source, batcher, batch_size=batch_size, seed=config.train.seed,
                         transform=transform, indices=filters.frames_with_keypoints(source),
                         process_index=process_index, process_count=process_count,
                         prefetch=c.prefetch, frame_workers=c.frame_workers)

