"""Runs a trained model on point clouds: one prediction file and one picture per input.

    python -m experiments.predict --workdir=DIR --input PATH [--out OUT] [--overwrite] [--step N] \
        [--bin-columns 4|5] [--no-png] [--config.decode.score_threshold=0.3] ...

PATH is a point cloud or a folder of them (`voxelkp_jax.data.clouds`): `.npy` / `.npz` arrays
[n, 3..5] (x, y, z, intensity, elongation; missing feature columns are filled with zeros, and a note
says so), KITTI-style float32 `.bin` (`--bin-columns` per row), project frame files, or a dataset
folder. Points are in the vehicle frame, metres. OUT (default DIR/predict) receives, per input:

    <frame id>.json    the predicted humans, a prediction file (`experiments.score --pred` reads it;
                       the name is `voxelkp_jax.metrics.prediction_filename` of the id)
    <frame id>.png     bird's-eye view and close-ups of the predicted skeletons (orange; a frame
                       file's labelled humans in green)

and `summary.json`, per input the points given and dropped (NaN or infinite rows, out of range,
over the point capacity), voxels and capacity overflow, also printed as a table. A bad input stops
the command with one line naming the file; the outputs of the inputs before it stay, and
`summary.json` lists them. So does a cloud whose points all lie outside the run's point range.
`--config.KEY=VALUE` changes the run's settings that leave the trained network as it is
(`experiments.run_config.trained_config`): decoding, capacities.

OUT holds exactly one run's outputs, those its `summary.json` lists. It must be new or empty, or,
with `--overwrite`, an earlier predict's OUT holding nothing but what its `summary.json` lists:
that run's files are replaced (those this run does not write again are removed once this run's
are written). Anything else is refused in one line before the checkpoint is restored, and so is
an OUT inside PATH or on a run's own files (`experiments.outputs`).
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

from absl import flags

from experiments import cli, outputs, run_config
from voxelkp_jax import trained
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.clouds import Cloud, CloudFileError, read_clouds
from voxelkp_jax.evaluation.predictor import capacity_warnings, dropped_counts
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.metrics import SUMMARY_FILE, PredictionFolder
from voxelkp_jax.viz import Skeletons, frame_figure, save_png

DEFAULT_OUT = "predict"  # in the run's folder
OUTPUT_KEYS = ("prediction", "png")  # the files of a summary row


def define_flags(flag_values) -> None:
    flags.DEFINE_string("workdir", None, "the training run's folder", required=True,
                        flag_values=flag_values)
    flags.DEFINE_string("input", None, "point-cloud file or folder", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "out", cli.output_folder, None,
               "folder for the outputs (default: WORKDIR/predict)")
    cli.define(flag_values, "step", cli.non_negative_int, None,
               "checkpoint to use (default: the latest)")
    flags.DEFINE_integer("bin-columns", 4, "float32 values per point in .bin files, 4 or 5 "
                         "(KITTI: 4)", lower_bound=4, upper_bound=5, flag_values=flag_values)
    flags.DEFINE_boolean("no-png", False, "write no pictures", flag_values=flag_values)
    outputs.define_overwrite_flag(flag_values, "an earlier predict's outputs in OUT")


def earlier_outputs(out: Path, overwrite: bool) -> set[str]:
    """The names of the files an earlier predict left in `out`, to be replaced: none for a new
    or empty folder; refuses any other folder, and any non-empty one without `overwrite`."""
    if not out.is_dir() or not any(out.iterdir()):
        return set()
    if not overwrite:
        raise outputs.OutputError(f"--out {out} is not empty; give --overwrite to replace an "
                                  "earlier predict's outputs there, or a new or empty --out")
    summary = out / SUMMARY_FILE
    try:
        rows = json.loads(summary.read_text())
        names = {Path(row[key]).name for row in rows for key in OUTPUT_KEYS if key in row}
    except FileNotFoundError:
        raise outputs.OutputError(f"--out {out} holds no {SUMMARY_FILE}, so predict did not "
                                  "write it; give a new or empty --out") from None
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise outputs.OutputError(f"--out {out}: its {SUMMARY_FILE} is not predict's ({e}); "
                                  "give a new or empty --out") from None
    foreign = sorted(p.name for p in out.iterdir() if p.name not in names | {SUMMARY_FILE})
    if foreign:
        raise outputs.OutputError(f"--out {out} holds {foreign[0]!r}, which its {SUMMARY_FILE} "
                                  "does not list (predict did not write it, or was killed); move "
                                  "it away or give a new or empty --out")
    return names


def predict_cloud(run: trained.TrainedRun, cloud: Cloud, out: PredictionFolder,
                  png: bool) -> dict:
    """Writes the cloud's prediction file (and picture) into `out`; returns its summary row."""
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
    path = out.write(prediction, cloud.source)
    row = {"input": cloud.source, "frame_id": frame.frame_id, "humans": len(prediction),
           "prediction": str(path), "filled_columns": list(cloud.filled_columns), **counts}
    if png:
        row["png"] = str(path.with_suffix(".png"))
        save_png(frame_figure(frame, Skeletons.of(prediction)), row["png"])
    return row


def write_summary(out: Path, rows: list[dict], earlier: set[str]) -> None:
    """Writes `summary.json` for `rows`, then removes the `earlier` files that no row lists, so
    `out` holds exactly these rows' outputs."""
    write_text_atomic(out / SUMMARY_FILE, json.dumps(rows, indent=1))
    listed = {Path(row[key]).name for row in rows for key in OUTPUT_KEYS if key in row}
    for name in sorted(earlier - listed):
        (out / name).unlink(missing_ok=True)


def main(argv=None) -> list[dict]:
    overrides, argv = run_config.split_argv(argv)
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    # The output and the first input are checked before the checkpoint is restored.
    out = Path(args.out or cli.output_folder(str(Path(args.workdir) / DEFAULT_OUT)))
    outputs.check_placement(out, [args.input])
    earlier = earlier_outputs(out, args.overwrite)
    clouds = read_clouds(args.input, args.bin_columns)
    first = next(clouds)
    run = trained.load(args.workdir, args.step,
                      run_config.trained_config(args.workdir, overrides))
    writer, rows = PredictionFolder(out), []
    try:
        for cloud in itertools.chain([first], clouds):
            row = predict_cloud(run, cloud, writer, not args.no_png)
            if cloud.filled_columns:
                print(f"note: {cloud.source}: no {', '.join(cloud.filled_columns)} column; "
                      "filled with 0", file=sys.stderr)
            for line in capacity_warnings(row):
                print(f"warning: {cloud.source}: {line}", file=sys.stderr)
            rows.append(row)
    finally:
        if rows:  # else nothing was written, and an earlier run's outputs stay as they were
            write_summary(out, rows, earlier)
    print(markdown_table(
        ["input", "points", "NaN/inf", "out of range", "over capacity", "voxels", "humans"],
        ([row["input"], row["points_given"], row["points_nonfinite"], row["points_out_of_range"],
          row["points_over_capacity"], row["voxels_kept"], row["humans"]] for row in rows),
        align="lrrrrrr"))
    return rows


if __name__ == "__main__":
    cli.run(main)
