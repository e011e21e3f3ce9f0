"""Scores a trained checkpoint on a dataset with the official keypoint metrics.

    python -m experiments.eval --workdir=DIR [--step N] [--data DATASET] [--no-baseline] \
        [--config.eval.matcher=mean_error|box_iou] [--config.decode.score_threshold=0.3] ...

Restores DIR's checkpoint (the latest, or `--step`), runs the model (`voxelkp_jax.predictor`)
over every frame of `--data` (any dataset folder: procedural, or converted by
`experiments.convert_waymo`; default: the run's validation split), scores it and, on the same
frames, the mean-pose baseline (`voxelkp_jax.baseline`, the pose fitted on the run's training
split), and writes, as the trainer does:

    DIR/eval/scores.json      the per-part tables (MPJPE, PEM, OKS AP) under "model" and
                              "baseline" (`evaluation.write_scores`)
    DIR/eval/scores.md        the same as Markdown, also printed
    DIR/eval/predictions/     one prediction file per frame (`experiments.score --pred` reads it)

`--no-baseline` leaves the baseline out (for a run whose training split is not at hand). The
settings are the run's config.json, scored as its `eval` section says (matcher, PEM penalty, IoU
and PCK thresholds, as validation does); `--config.KEY=VALUE` changes those that leave the trained
network as it is (`experiments.trained`).

The model sees each frame as in training and validation, with the points inside unlabelled boxes
removed. Points out of range or over the capacity and capacity overflow are counted under
"model" -> "dropped" and reported on stderr.
"""

from __future__ import annotations

import argparse
import collections
import functools
import sys
from pathlib import Path

from tqdm import tqdm

from experiments import cli, inputs, trained
from voxelkp_jax.baseline import fit_mean_pose, mean_pose_prediction
from voxelkp_jax.data.frame import Dataset, FrameRecord
from voxelkp_jax.data.transforms import filters
from voxelkp_jax.evaluation import keypoint_metrics, score_frames, write_scores
from voxelkp_jax.metrics import prediction_filename, write_prediction
from voxelkp_jax.predictor import capacity_warnings, dropped_counts

EVAL_DIR = "eval"
PREDICTIONS_DIR = "predictions"


def parse_args(argv) -> argparse.Namespace:
    parser = cli.ArgumentParser(__doc__)
    parser.add_argument("--workdir", required=True, help="the training run's folder")
    parser.add_argument("--step", type=cli.non_negative_int, default=None,
                        help="checkpoint to score (default: the latest)")
    parser.add_argument("--data", default=None,
                        help="dataset folder to score on (default: the run's validation split)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="do not score the mean-pose baseline")
    return parser.parse_args(argv)


def evaluate(run: trained.TrainedRun, dataset: Dataset, prediction_dir: Path) -> dict:
    """Predicts every frame (writing its prediction file) and scores it: `score_frames`'s
    result with "dropped", the drop counts summed over the frames."""
    predictor, dropped = run.predictor, collections.Counter()
    prediction_dir.mkdir(parents=True, exist_ok=True)
    for stale in prediction_dir.glob("*.json"):  # another step's or dataset's would be scored
        stale.unlink()

    def predict(frame: FrameRecord):
        cloud = predictor.prepare(filters.remove_points_in_unlabelled_boxes(frame).points)
        output = predictor(run.variables, cloud.points, cloud.mask)
        dropped.update(dropped_counts(cloud, output))
        prediction = predictor.to_prediction(output, frame.frame_id)
        write_prediction(prediction_dir / prediction_filename(frame.frame_id), prediction)
        return prediction

    frames = tqdm(dataset, total=len(dataset), unit="frame", desc="evaluating", file=sys.stderr)
    result = score_frames(frames, predict, keypoint_metrics(run.config.eval))
    return {**result, "dropped": dict(dropped)}


def baseline_result(mean_pose, dataset: Dataset, eval_config) -> dict:
    """The mean-pose baseline (`mean_pose` [14, 3] in box units) scored on `dataset`."""
    frames = tqdm(dataset, total=len(dataset), unit="frame", desc="baseline", file=sys.stderr)
    return score_frames(frames, functools.partial(mean_pose_prediction, mean_pose=mean_pose),
                        keypoint_metrics(eval_config))


def main(argv=None) -> dict:
    """Returns {"model": result, "baseline": result} (no "baseline" with --no-baseline)."""
    overrides, argv = trained.split_argv(argv)
    args = parse_args(argv)
    run = trained.load(args.workdir, args.step, overrides)
    if args.data is None:
        dataset = inputs.open_splits(run.config.input)["val"]
    else:
        dataset = Dataset(args.data)
    if len(dataset) == 0:
        raise ValueError(f"{dataset.root} holds no frames; give a dataset with frames")
    # Fitted first: a training split that is not at hand fails before the model runs.
    mean_pose = None if args.no_baseline else fit_mean_pose(
        inputs.open_splits(run.config.input)["train"])
    folder = Path(args.workdir) / EVAL_DIR
    results = {"model": evaluate(run, dataset, folder / PREDICTIONS_DIR)}
    results["model"].update({"data": str(dataset.root), "workdir": str(args.workdir)})
    for line in capacity_warnings(results["model"]["dropped"], results["model"]["frames"]):
        print(f"warning: {line}", file=sys.stderr)
    if mean_pose is not None:
        results["baseline"] = baseline_result(mean_pose, dataset, run.config.eval)
    print(write_scores(folder, results, run.step), end="")
    return results


if __name__ == "__main__":
    cli.run(main)
