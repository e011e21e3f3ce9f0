"""Scores a trained checkpoint on a dataset with the official keypoint metrics.

    python -m experiments.eval --workdir=DIR [--step N] [--data DATASET] [--name NAME] \
        [--no-baseline] [--config.eval.matcher=mean_error|box_iou] \
        [--config.decode.score_threshold=0.3] ...

Restores DIR's checkpoint (the latest, or `--step`), runs the model
(`voxelkp_jax.evaluation.predictor`) over every frame of `--data` (any dataset folder: procedural,
or converted by `experiments.convert_waymo`; default: the run's validation split), scores it and, on
the same frames, the mean-pose baseline (`voxelkp_jax.evaluation.baseline`, the pose fitted on the
run's training split), and writes what the trainer writes at the end, into a result folder of its
own for that checkpoint step and dataset:

    DIR/eval/step_<N>/<NAME>/scores.json    the per-part tables (MPJPE, PEM, OKS AP) under "model"
                                            and "baseline" (`scoring.write_scores`), with the
                                            dataset and the --config overrides
    DIR/eval/step_<N>/<NAME>/scores.md      the same as Markdown, also printed
    DIR/eval/step_<N>/<NAME>/predictions/   one prediction file per frame (`experiments.score
                                            --pred` reads it)

NAME is `--name`, or else the dataset folder's name (`val` for the run's validation split). The
trainer's own final results, DIR/eval/scores.json, scores.md and predictions/ (what
`experiments.score`, `sweep` and `plot_curve` read), are never touched.

A result folder appears whole: eval writes into a hidden folder beside it and renames that into
place once complete (`voxelkp_jax.atomic.atomic_folder`), so a failure (a truncated frame, an
interrupt) leaves no half-written result and any earlier one as it was. Rerunning eval with the same
step and dataset replaces its own earlier folder, and nothing else. A NAME whose folder (at any
step) holds another dataset's results is refused before any frame is predicted: give `--name`. An
unwritable DIR/eval is refused before the checkpoint is restored.

`--no-baseline` leaves the baseline out (for a run whose training split is not at hand). The
settings are the run's config.json, scored as its `eval` section says (matcher, PEM penalty, IoU
and PCK thresholds, as validation does); `--config.KEY=VALUE` changes those that leave the trained
network as it is (`experiments.run_config.trained_config`).

The model sees each frame as in training and validation, with the points inside unlabelled boxes
removed. Points out of range or over the capacity and capacity overflow are counted under
"model" -> "dropped" and reported on stderr.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import sys
from pathlib import Path

from absl import flags
from tqdm import tqdm

from experiments import cli, outputs, run_config
from voxelkp_jax import inputs, trained
from voxelkp_jax.atomic import atomic_folder
from voxelkp_jax.data.frame import Dataset, FrameRecord
from voxelkp_jax.data.transforms import filters
from voxelkp_jax.evaluation.baseline import fit_mean_pose, mean_pose_prediction
from voxelkp_jax.evaluation.predictor import capacity_warnings, dropped_counts
from voxelkp_jax.evaluation.scoring import (
    EVAL_DIR,
    PREDICTIONS_DIR,
    SCORES_FILE,
    keypoint_metrics,
    score_frames,
    write_scores,
)
from voxelkp_jax.metrics import PredictionFolder


def result_name(text: str) -> str:
    """A flag type for `--name`: one folder name, not hidden."""
    if not text or text.startswith(".") or Path(text).name != text:
        raise cli.FlagValueError(f"expected a folder name (no /, not starting with .), got "
                                 f"{text!r}")
    return text


def result_folder(workdir: str | os.PathLike, step: int, name: str) -> Path:
    """Where eval puts its results for checkpoint `step` on the dataset called `name`."""
    return Path(workdir) / EVAL_DIR / f"step_{step}" / name


def check_name(workdir: str | os.PathLike, name: str, data: Path) -> None:
    """Refuses `name` when a result folder of that name, at any step, holds the results of
    another dataset than `data` (a resolved path)."""
    for step_folder in sorted((Path(workdir) / EVAL_DIR).glob("step_*")):
        scores = step_folder / name / SCORES_FILE
        if not scores.is_file():
            continue
        try:
            recorded = json.loads(scores.read_text())["model"]["data"]
        except (OSError, ValueError, KeyError, TypeError):
            recorded = None
        if recorded is None or Path(recorded).resolve() != data:
            raise outputs.OutputError(f"{scores.parent} holds the results of "
                                      f"{recorded or 'another dataset'}, not of {data}; give "
                                      "--name for this dataset's own result folder")


def define_flags(flag_values) -> None:
    flags.DEFINE_string("workdir", None, "the training run's folder", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "step", cli.non_negative_int, None,
               "checkpoint to score (default: the latest)")
    flags.DEFINE_string("data", None, "dataset folder to score on (default: the run's "
                        "validation split)", flag_values=flag_values)
    cli.define(flag_values, "name", result_name, None,
               "result folder under DIR/eval/step_<N>/ (default: the dataset folder's name)")
    flags.DEFINE_boolean("no-baseline", False, "do not score the mean-pose baseline",
                         flag_values=flag_values)


def evaluate(run: trained.TrainedRun, dataset: Dataset, prediction_dir: Path) -> dict:
    """Predicts every frame (writing its prediction file into `prediction_dir`) and scores it:
    `score_frames`'s result with "dropped", the drop counts summed over the frames."""
    predictor, dropped = run.predictor, collections.Counter()
    writer = PredictionFolder(prediction_dir)

    def predict(frame: FrameRecord):
        cloud = predictor.prepare(filters.remove_points_in_unlabelled_boxes(frame).points)
        output = predictor(run.variables, cloud.points, cloud.mask)
        dropped.update(dropped_counts(cloud, output))
        prediction = predictor.to_prediction(output, frame.frame_id)
        writer.write(prediction)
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
    overrides, argv = run_config.split_argv(argv)
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    cli.output_folder(str(Path(args.workdir) / EVAL_DIR))  # writable, before the restore
    run = trained.load(args.workdir, args.step,
                      run_config.trained_config(args.workdir, overrides))
    if args.data is None:
        dataset = inputs.open_split(run.config.input, "val", make_missing=False)
    else:
        dataset = Dataset(args.data)
    if len(dataset) == 0:
        raise ValueError(f"{dataset.root} holds no frames; give a dataset with frames")
    data = dataset.root.resolve()
    name = args.name or data.name
    check_name(args.workdir, name, data)
    # Fitted first: a training split that is not at hand fails before the model runs.
    mean_pose = None if args.no_baseline else fit_mean_pose(
        inputs.open_split(run.config.input, "train", make_missing=False))
    folder = result_folder(args.workdir, run.step, name)
    with atomic_folder(folder) as partial:
        results = {"model": evaluate(run, dataset, partial / PREDICTIONS_DIR)}
        results["model"].update({"data": str(data), "workdir": str(args.workdir),
                                 "config_overrides": overrides})
        for line in capacity_warnings(results["model"]["dropped"], results["model"]["frames"]):
            print(f"warning: {line}", file=sys.stderr)
        if mean_pose is not None:
            results["baseline"] = baseline_result(mean_pose, dataset, run.config.eval)
        markdown = write_scores(partial, results, run.step)
    print(markdown, end="")
    print(f"eval: results in {folder}", file=sys.stderr)
    return results


if __name__ == "__main__":
    cli.run(main)
