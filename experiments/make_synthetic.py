"""Writes a procedural LiDAR-humans dataset (frame records plus index) that stands in for Waymo.

    python -m experiments.make_synthetic --out DIR --frames N --seed S [--workers K] [--config FILE]
                                         [--poses POSES.npy]

Frame i gets seed `S * 2**32 + i`, so datasets made with different seeds share no frame. The index's
`info` records the seed, the frame count and the full generator config (`--config` takes a JSON file
in the same form, e.g. `{"num_humans": [5, 15], "lidar": {"max_range": 50.0}}`). `--poses` takes a
[P, 14, 3] float array of keypoints (project order, metres, z up, any position and heading, e.g.
converted motion capture): every person is then drawn in one of these poses instead of a sampled
activity; `info` records the file, the pose count and the array's SHA-256.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import voxelkp_jax
from experiments import cli
from voxelkp_jax.data.frame import write_dataset
from voxelkp_jax.data.sources.synthetic import SyntheticConfig, dataset_frame_seed, generate_frame
from voxelkp_jax.data.sources.synthetic.given_poses import check_poses


def _frame(index: int, seed: int, config: SyntheticConfig, poses: np.ndarray | None):
    return generate_frame(dataset_frame_seed(seed, index), config, poses)


def load_config(path: str | None) -> SyntheticConfig:
    if path is None:
        return SyntheticConfig()
    text = Path(path).read_text()
    try:
        return SyntheticConfig.from_dict(json.loads(text))
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"--config {path}: not a valid SyntheticConfig JSON object ({e}); see "
                         "SyntheticConfig.to_dict() for the fields") from e


def load_poses(path: str | None) -> np.ndarray | None:
    """The checked [P, 14, 3] poses of a .npy file, or None without a path."""
    if path is None:
        return None
    if not Path(path).is_file():
        raise FileNotFoundError(f"--poses {path}: no such file; give a .npy file of [P, 14, 3] "
                                "keypoints")
    try:
        return check_poses(np.load(path, allow_pickle=False))
    except (OSError, EOFError, ValueError) as e:
        raise ValueError(f"--poses {path}: not a [P, 14, 3] keypoint array ({e}); save one with "
                         "numpy.save") from e


def make_dataset(out: str, frames: int, seed: int, config: SyntheticConfig, workers: int = 1,
                 poses: np.ndarray | None = None, poses_source: str | None = None):
    """Generates and writes `frames` frames in `workers` processes (same result for any count);
    with `poses` ([P, 14, 3], read from `poses_source`) every person takes one of them."""
    info = {"source": "synthetic", "generator": "voxelkp_jax.data.sources.synthetic",
            "version": voxelkp_jax.__version__, "seed": seed, "frames": frames,
            "frame_seed": "seed * 2**32 + index", "config": config.to_dict()}
    if poses is not None:
        poses = check_poses(poses)
        info["poses"] = {"file": poses_source, "count": len(poses),
                         "sha256": hashlib.sha256(poses.tobytes()).hexdigest()}
    make = functools.partial(_frame, seed=seed, config=config, poses=poses)
    bar = dict(total=frames, desc="frames", unit="frame")
    if workers == 1:
        return write_dataset(out, tqdm(map(make, range(frames)), **bar), info)
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return write_dataset(out, tqdm(pool.imap(make, range(frames)), **bar), info)


def main(argv=None):
    parser = cli.ArgumentParser(__doc__)
    parser.add_argument("--out", required=True, type=cli.output_folder,
                        help="dataset folder to write (a frames folder and index.json)")
    parser.add_argument("--frames", type=cli.positive_int, required=True)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0)
    parser.add_argument("--workers", type=cli.positive_int, default=1,
                        help="generator processes")
    parser.add_argument("--config", help="JSON file with SyntheticConfig fields to change")
    parser.add_argument("--poses", help=".npy file of [P, 14, 3] keypoints to draw people in")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    poses = load_poses(args.poses)
    start = time.perf_counter()
    dataset = make_dataset(args.out, args.frames, args.seed, config, args.workers, poses,
                           args.poses)
    seconds = time.perf_counter() - start
    print(f"| frames | workers | seconds | seconds/frame |\n|---|---|---|---|\n"
          f"| {len(dataset)} | {args.workers} | {seconds:.1f} | {seconds / len(dataset):.2f} |")
    print(f"wrote {dataset.root}")
    return dataset


if __name__ == "__main__":
    cli.run(main)
