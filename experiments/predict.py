"""Runs a trained model on point clouds: one prediction file and one picture per input.

    python -m experiments.predict --workdir=DIR --input PATH [--out OUT] [--step N] \
        [--bin-columns 4|5] [--no-png] [--config.decode.score_threshold=0.3] ...

PATH is a point cloud or a folder of them (`experiments.clouds`): `.npy` / `.npz` arrays [n, 3..5]
(x, y, z, intensity, elongation; missing feature columns are filled with zeros, and a note says
so), KITTI-style float32 `.bin` (`--bin-columns` per row), project frame files, or a dataset
folder. Points are in the vehicle frame, metres. OUT (default DIR/predict) receives, per input:

    <frame id>.json    the predicted humans, a prediction file (`experiments.score --pred` reads it)
    <frame id>.png     bird's-eye view and close-ups of the predicted skeletons (orange; a frame
                       file's labelled humans in green)

and `summary.json`, per input the points given and dropped (NaN or infinite rows, out of range,
over the point capacity), voxels and capacity overflow, also printed as a table. A bad input stops
the command with one line naming the file (outputs of the inputs before it stay); so does a cloud
whose points all lie outside the run's point range. `--config.KEY=VALUE` changes the run's
settings that leave the trained network as it is (`experiments.trained`): decoding, capacities.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

from experiments import cli, trained
from experiments.clouds import Cloud, CloudFileError, read_clouds
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.metrics import prediction_filename, write_prediction
from voxelkp_jax.predictor import capacity_warnings, dropped_counts
from voxelkp_jax.viz import Skeletons, frame_figure, save_png

SUMMARY_FILE = "summary.json"


def parse_args(argv) -> argparse.Namespace:
    parser = cli.ArgumentParser(__doc__)
    parser.add_argument("--workdir", required=True, help="the training run's folder")
    parser.add_argument("--input", required=True, help="point-cloud file or folder")
    parser.add_argument("--out", type=cli.output_folder, default=None,
                        help="folder for the outputs (default: WORKDIR/predict)")
    parser.add_argument("--step", type=cli.non_negative_int, default=None,
                        help="checkpoint to use (default: the latest)")
    parser.add_argument("--bin-columns", type=int, choices=(4, 5), default=4,
                        help="float32 values per point in .bin files (KITTI: 4)")
    parser.add_argument("--no-png", action="store_true", help="write no pictures")
    return parser.parse_args(argv)


def predict_cloud(run: trained.TrainedRun, cloud: Cloud, out: Path, png: bool) -> dict:
    """Writes the cloud's prediction file (and picture); returns its summary row."""
    frame, predictor = cloud.frame, run.predictor
    prepared = predictor.prepare(frame.points)
    if not prepared.mask.any():
        raise CloudFileError(
            f"{cloud.source}: all {prepared.points_given} finite points lie outside the run's "
            f"point range {tuple(predictor.batch_config.point_range)}; give points in the "
            "vehicle frame, metres")
    output = predictor(run.variables, prepared.points, prepared.mask)
    counts = dropped_counts(prepared, output)
    counts["points_given"] += cloud.nonfinite_rows
    counts["points_nonfinite"] += cloud.nonfinite_rows
    prediction = predictor.to_prediction(output, frame.frame_id)
    name = prediction_filename(frame.frame_id)
    write_prediction(out / name, prediction)
    row = {"input": cloud.source, "frame_id": frame.frame_id, "humans": len(prediction),
           "prediction": str(out / name), "filled_columns": list(cloud.filled_columns), **counts}
    if png:
        row["png"] = str(out / f"{Path(name).stem}.png")
        save_png(frame_figure(frame, Skeletons.of(prediction)), row["png"])
    return row


def main(argv=None) -> list[dict]:
    overrides, argv = trained.split_argv(argv)
    args = parse_args(argv)
    clouds = read_clouds(args.input, args.bin_columns)
    first = next(clouds)  # a bad first input fails before the checkpoint is restored
    run = trained.load(args.workdir, args.step, overrides)
    out = Path(args.out) if args.out else Path(args.workdir) / "predict"
    rows, written = [], {}
    for cloud in itertools.chain([first], clouds):
        name = prediction_filename(cloud.frame.frame_id)
        if name in written:
            raise CloudFileError(f"{cloud.source}: its frame id {cloud.frame.frame_id!r} gives "
                                 f"the same output name as {written[name]}; rename one")
        written[name] = cloud.source
        row = predict_cloud(run, cloud, out, not args.no_png)
        if cloud.filled_columns:
            print(f"note: {cloud.source}: no {', '.join(cloud.filled_columns)} column; filled "
                  "with 0", file=sys.stderr)
        for line in capacity_warnings(row):
            print(f"warning: {cloud.source}: {line}", file=sys.stderr)
        rows.append(row)
    write_text_atomic(out / SUMMARY_FILE, json.dumps(rows, indent=1))
    print(markdown_table(
        ["input", "points", "NaN/inf", "out of range", "over capacity", "voxels", "humans"],
        ([row["input"], row["points_given"], row["points_nonfinite"], row["points_out_of_range"],
          row["points_over_capacity"], row["voxels_kept"], row["humans"]] for row in rows),
        align="lrrrrrr"))
    return rows


if __name__ == "__main__":
    cli.run(main)
