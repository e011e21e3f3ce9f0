"""Writes a procedural LiDAR-humans dataset (frame records plus index) that stands in for Waymo.

    python -m experiments.make_synthetic --out DIR --frames N --seed S [--workers K] [--config FILE]

Frame i gets seed `S * 2**32 + i`, so datasets made with different seeds share no frame. The index's
`info` records the seed, the frame count and the full generator config (`--config` takes a JSON file
in the same form, e.g. `{"num_humans": [5, 15], "lidar": {"max_range": 50.0}}`).
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import time
from pathlib import Path

from tqdm import tqdm

import voxelkp_jax
from experiments import cli
from voxelkp_jax.data.frame import write_dataset
from voxelkp_jax.data.sources.synthetic import SyntheticConfig, dataset_frame_seed, generate_frame


def _frame(index: int, seed: int, config: SyntheticConfig):
    return generate_frame(dataset_frame_seed(seed, index), config)


def load_config(path: str | None) -> SyntheticConfig:
    if path is None:
        return SyntheticConfig()
    text = Path(path).read_text()
    try:
        return SyntheticConfig.from_dict(json.loads(text))
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"--config {path}: not a valid SyntheticConfig JSON object ({e}); see "
                         "SyntheticConfig.to_dict() for the fields") from e


def make_dataset(out: str, frames: int, seed: int, config: SyntheticConfig, workers: int = 1):
    """Generates and writes `frames` frames in `workers` processes (same result for any count)."""
    info = {"source": "synthetic", "generator": "voxelkp_jax.data.sources.synthetic",
            "version": voxelkp_jax.__version__, "seed": seed, "frames": frames,
            "frame_seed": "seed * 2**32 + index", "config": config.to_dict()}
    make = functools.partial(_frame, seed=seed, config=config)
    bar = dict(total=frames, desc="frames", unit="frame")
    if workers == 1:
        return write_dataset(out, tqdm(map(make, range(frames)), **bar), info)
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return write_dataset(out, tqdm(pool.imap(make, range(frames)), **bar), info)


def main(argv=None):
    parser = cli.ArgumentParser(__doc__)
    parser.add_argument("--out", required=True, type=cli.output_folder,
                        help="dataset folder to write (frames/ and index.json)")
    parser.add_argument("--frames", type=cli.positive_int, required=True)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0)
    parser.add_argument("--workers", type=cli.positive_int, default=1,
                        help="generator processes")
    parser.add_argument("--config", help="JSON file with SyntheticConfig fields to change")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    start = time.perf_counter()
    dataset = make_dataset(args.out, args.frames, args.seed, config, args.workers)
    seconds = time.perf_counter() - start
    print(f"| frames | workers | seconds | seconds/frame |\n|---|---|---|---|\n"
          f"| {len(dataset)} | {args.workers} | {seconds:.1f} | {seconds / len(dataset):.2f} |")
    print(f"wrote {dataset.root}")
    return dataset


if __name__ == "__main__":
    cli.run(main)
