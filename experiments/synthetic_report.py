"""How Waymo-like are the procedural frames? Points per human against distance, points, voxels and
neighbours per frame, and generation time, next to the Waymo reference figures; and how varied the
poses are: per activity, percentiles of elbow and knee flexion, arm elevation and trunk lean.

    python -m experiments.synthetic_report --frames 20 --seed 0 [--pose-samples 200] [--json PATH]
        [--config=experiments/configs/NAME.py] [--config.input.synthetic.KEY=VALUE]

The generator is the run config's `input.synthetic` (default: experiments/configs/default.py's);
`--frames`, `--seed` and `--pose-samples` size the report's own sample (frame i has seed
`seed + i`), not a dataset.
"""

from __future__ import annotations

import json
import time

import ml_collections
import numpy as np

from experiments import cli, outputs
from experiments.run_config import DEFAULT_CONFIG
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.synthetic import generate_synthetic_frame
from voxelkp_jax.synthetic.diversity import ANGLES, PERCENTILES, repertoire_summary
from voxelkp_jax.synthetic.faithfulness import (
    WAYMO,
    distance_table,
    falloff_exponent,
    human_rows,
    voxel_stats,
)


def measure(frames: int, seed: int, config: ml_collections.ConfigDict,
            pose_samples: int = 200) -> dict:
    generated, seconds, per_frame = [], [], []
    for i in range(frames):
        start = time.perf_counter()
        frame = generate_synthetic_frame(seed + i, config)
        seconds.append(time.perf_counter() - start)
        voxels, neighbours = voxel_stats(frame.record.points)
        per_frame.append((frame.record.num_points, voxels, neighbours, frame.scan.num_pairs))
        generated.append(frame)
    rows = human_rows(generated, config.lidar.position[:2])
    points, voxels, neighbours, pairs = np.array(per_frame, float).T
    close = rows.distance < 5.0  # the lowest beam passes above their knees
    summary = {
        "frames": frames,
        "labelled_humans": int(rows.points.size),
        "points_per_human": float(rows.points.mean()),
        "mean_human_distance_m": float(rows.distance.mean()),
        "falloff_exponent": falloff_exponent(rows),
        "points_per_frame": float(points.mean()),
        "voxels_per_frame": float(voxels.mean()),
        "active_neighbours": float(neighbours.mean()),
        "ankle_visible_share_within_5m": (float(rows.ankles_visible[close].mean())
                                          if close.any() else None),
        "seconds_per_frame": float(np.mean(seconds)),
        "max_seconds_per_frame": float(np.max(seconds)),
        "ray_primitive_pairs_per_frame": float(pairs.mean()),
    }
    return {"summary": summary, "by_distance": distance_table(rows), "waymo": WAYMO,
            "poses": repertoire_summary(config, pose_samples, seed)}


def _print(result: dict) -> None:
    cols = ("distance_m", "humans", "mean_points", "median_points", "min_lowest_return_m",
            "visible_keypoints", "ankles_visible")
    print("Labelled humans by distance (lowest return: height of a person's lowest return "
          "above the ground)")
    print(markdown_table(cols, ([f"{row[c]:.2f}" if isinstance(row[c], float) else row[c]
                                 for c in cols] for row in result["by_distance"]),
                         align="r" * len(cols)))
    print()
    summary_rows = []
    for key, value in result["summary"].items():
        ref = result["waymo"].get(key)
        summary_rows.append((key, f"{value:.3g}" if isinstance(value, float) else value,
                           None if ref is None else f"{ref:g}"))
    print(markdown_table(["statistic", "synthetic", "Waymo"], summary_rows, align="lrr"))
    print()
    print_poses(result["poses"])


def print_poses(poses: dict) -> None:
    """The pose-diversity table of `repertoire_summary`."""
    shown = "/".join(f"p{p}" for p in PERCENTILES)
    print(f"Pose repertoire: degrees, {shown} over sampled people, both sides pooled (published "
          "gait data: elbow flexion running about 80-110, walking 10-40)")
    rows = [(kind, f"{100 * row['share']:.0f} %",
             *("/".join(f"{v:.0f}" for v in row[name]) for name in ANGLES))
            for kind, row in poses.items()]
    print(markdown_table(["activity", "share", *(name.replace("_", " ") for name in ANGLES)],
                         rows))


def define_flags(flag_values) -> None:
    cli.define(flag_values, "frames", cli.positive_int, 20,
               "frames to generate (seeds seed..seed+frames-1)")
    cli.define(flag_values, "seed", cli.non_negative_int, 0, "the first frame's seed")
    cli.define(flag_values, "pose-samples", cli.positive_int, 200,
               "people sampled per activity for the pose summary")
    outputs.define_json_flags(flag_values)


def main(argv=None) -> dict:
    args = cli.parse_flags(define_flags, argv, doc=__doc__, config=DEFAULT_CONFIG)
    outputs.check_json_flag(args)
    result = measure(args.frames, args.seed, args.config.input.synthetic,
                     args.pose_samples)
    _print(result)
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    cli.run(main)
