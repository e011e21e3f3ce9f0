"""The bridge from frame records and predicted humans to the metrics, shared by
`experiments.score`, `experiments.eval` and validation (`evaluation.validation`), so all report the
same numbers the same way: `score_frames` is the one loop from frames and their predictions to a
`KeypointMetrics` result.

`voxelkp_jax.metrics` stays free of the data and model packages: this module is where frame
records (data) meet `Poses` (metrics). Only human boxes are ground truth; boxes without a visible
keypoint only absorb predictions (docs/design.md, Metrics).

A run's folder keeps its results under `EVAL_DIR`: the trainer's final scores (`write_scores`) and
predictions (`PREDICTIONS_DIR`) there, `experiments.eval`'s in folders of their own below it.
Result folders are written whole (`voxelkp_jax.atomic.atomic_folder`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import ml_collections
import numpy as np

from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import HUMAN, FrameRecord
from voxelkp_jax.keypoints import NUM_KEYPOINTS, PART_GROUPS
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.metrics import FramePrediction, KeypointMetrics, Poses

if TYPE_CHECKING:  # the bridge reads Detections without importing JAX
    from voxelkp_jax.model.decode import Detections

EVAL_DIR = "eval"  # in a run's folder
PREDICTIONS_DIR = "predictions"  # in a result folder
SCORES_FILE, SCORES_MARKDOWN = "scores.json", "scores.md"  # in a result folder (`write_scores`)


def ground_truth_poses(frame: FrameRecord) -> Poses:
    """The frame's human boxes with their keypoints."""
    humans = frame.box_class == HUMAN
    return Poses.create(frame.boxes[humans], frame.keypoints[humans], frame.visibility[humans])


def predicted_poses(prediction: FramePrediction | None,
                    visibility_threshold: float | None = None) -> Poses:
    """The frame's predicted humans; none for a frame without a prediction."""
    if prediction is None:
        return Poses.empty(NUM_KEYPOINTS)
    if visibility_threshold is not None:
        prediction = prediction.with_visibility_threshold(visibility_threshold)
    return Poses.create(prediction.boxes, prediction.keypoints, prediction.visibility)


def keypoint_metrics(eval_config: ml_collections.ConfigDict) -> KeypointMetrics:
    """Empty metrics scored as `config.eval` says (matcher, PEM penalty, IoU and PCK
    thresholds), for validation and for `experiments.score`."""
    if eval_config.pem_penalty < 0:
        raise ValueError(f"eval.pem_penalty must be >= 0 metres, got {eval_config.pem_penalty}")
    if not 0 < eval_config.iou_threshold <= 1:
        raise ValueError(f"eval.iou_threshold must be above 0 and at most 1, got "
                         f"{eval_config.iou_threshold}")
    if not all(t > 0 for t in eval_config.pck_thresholds):
        raise ValueError(f"eval.pck_thresholds must be positive metres, got "
                         f"{tuple(eval_config.pck_thresholds)}")
    return KeypointMetrics(eval_config.matcher, pem_penalty=eval_config.pem_penalty,
                           iou_threshold=eval_config.iou_threshold,
                           pck_thresholds=tuple(eval_config.pck_thresholds))


def score_frames(frames: Iterable[FrameRecord],
                 predict: Callable[[FrameRecord], FramePrediction | None],
                 metrics: KeypointMetrics, visibility_threshold: float | None = None) -> dict:
    """Feeds each frame's ground truth and `predict(frame)` to `metrics`: {"frames",
    "frames_without_predictions", "metrics": metrics.result()}.

    A frame whose prediction is None or holds no human counts as a frame without predictions.
    `visibility_threshold` recomputes the predicted visibility codes (`predicted_poses`).
    """
    frames_seen = without_predictions = 0
    for frame in frames:
        prediction = predict(frame)
        frames_seen += 1
        without_predictions += prediction is None or len(prediction) == 0
        metrics.update(ground_truth_poses(frame),
                       predicted_poses(prediction, visibility_threshold))
    return {"frames": frames_seen, "frames_without_predictions": without_predictions,
            "metrics": metrics.result()}


def table_rows(metrics: dict, pck_thresholds=()) -> list[dict]:
    """One row per part group (in PART_GROUPS' order, ALL last): MPJPE, PEM, OKS AP and PCK at
    each of `pck_thresholds`, from a `KeypointMetrics.result()`."""
    rows = []
    for part in PART_GROUPS:
        row = {"part": part, "MPJPE": metrics[f"MPJPE/{part}"], "PEM": metrics[f"PEM/{part}"],
               "OKS AP": metrics[f"OKS/{part} AP"]}
        row.update({f"PCK @ {t:.2f}": metrics[f"PCK/{part} @ {t:.2f}"] for t in pck_thresholds})
        rows.append(row)
    return rows


def detection_recall(metrics: dict) -> float:
    """matched / (matched + false negatives) of a `KeypointMetrics.result()`: the share of the
    ground-truth humans that count (those with a visible keypoint) that were found; NaN without
    any."""
    matched, missed = metrics["COUNT/MATCHED"], metrics["COUNT/FALSE_NEGATIVES"]
    return matched / (matched + missed) if matched + missed else float("nan")


def _number(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.4f}"


def format_markdown(metrics: dict, rows: list[dict], frames: int,
                    frames_without_predictions: int) -> str:
    """A summary line (matcher, frames, match counts, recall) and the per-part table; NaN shows
    as n/a."""
    headings = list(rows[0])
    lines = [
        f"Matcher: `{metrics['MATCHER']}`; {frames} frames "
        f"({frames_without_predictions} without predictions); "
        f"{metrics['COUNT/MATCHED']} matched, {metrics['COUNT/FALSE_NEGATIVES']} false negatives, "
        f"{metrics['COUNT/FALSE_POSITIVES']} false positives (detection recall "
        f"{_number(detection_recall(metrics))}). MPJPE, PEM and PCK thresholds in metres.",
        "",
        markdown_table(headings, ([row["part"], *map(_number, list(row.values())[1:])]
                                  for row in rows), align="l" + "r" * (len(headings) - 1)),
    ]
    return "\n".join(lines) + "\n"


def scores_markdown(results: dict[str, dict], step: int | None = None) -> str:
    """The scores of several predictors on the same frames: one summary row each (MPJPE, PEM,
    OKS AP over all keypoints, detection recall), MPJPE of "model" over "baseline" when both are
    given, then each predictor's per-part table. `results` maps a name to a dict with "metrics"
    (a `KeypointMetrics.result()`), "frames" and "frames_without_predictions". The summary also
    gives the heading quality of the matched humans (within 30 degrees of the truth, and of its
    reverse)."""
    summary = markdown_table(
        ["predictor", "MPJPE/ALL", "PEM/ALL", "OKS/ALL AP", "recall", "matched", "missed",
         "false pos.", "heading <= 30 deg", "reversed <= 30 deg"],
        ([name, *map(_number, (m["MPJPE/ALL"], m["PEM/ALL"], m["OKS/ALL AP"],
                               detection_recall(m))),
          m["COUNT/MATCHED"], m["COUNT/FALSE_NEGATIVES"], m["COUNT/FALSE_POSITIVES"],
          *map(_number, (m["HEADING/WITHIN 30"], m["HEADING/REVERSED 30"]))]
         for name, m in ((name, r["metrics"]) for name, r in results.items())),
        align="lrrrrrrrrr")
    lines = [f"Step {step}.", ""] if step is not None else []
    lines += [summary, ""]
    if {"model", "baseline"} <= results.keys():
        ratio = results["model"]["metrics"]["MPJPE/ALL"] / results["baseline"]["metrics"][
            "MPJPE/ALL"]
        lines += [f"MPJPE/ALL model / baseline: {_number(ratio)}.", ""]
    for name, result in results.items():
        lines += [f"{name}:", "", format_markdown(result["metrics"], table_rows(result["metrics"]),
                                                  result["frames"],
                                                  result["frames_without_predictions"])]
    return "\n".join(lines)


def write_scores(folder: str | os.PathLike, results: dict[str, dict],
                 step: int | None = None) -> str:
    """Writes `folder/scores.json` and `folder/scores.md` for `results` (name -> a dict with
    "metrics", a `KeypointMetrics.result()`, "frames", "frames_without_predictions" and anything
    else to record) and returns the Markdown.

    scores.json is `{name: {"step": step, **result, "recall": detection recall, "table":
    table_rows(metrics)}}` (NaN as null); the trainer and `experiments.eval` write
    `{"model": ..., "baseline": ...}`. scores.md is `scores_markdown(results, step)`.
    """
    folder = Path(folder)
    record = {name: {"step": step, **result, "recall": detection_recall(result["metrics"]),
                     "table": table_rows(result["metrics"])}
              for name, result in results.items()}
    markdown = scores_markdown(results, step)
    write_text_atomic(folder / SCORES_FILE,
                      json.dumps(json_safe(record), indent=1, allow_nan=False))
    write_text_atomic(folder / SCORES_MARKDOWN, markdown)
    return markdown


def json_safe(value):
    """NaN (nothing to average) becomes null, which strict JSON readers accept; NumPy scalars
    become Python numbers."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return None if math.isnan(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def detections_to_prediction(detections: Detections, sample: int, frame_id: str
                             ) -> FramePrediction:
    """One sample's detections as the metrics' prediction (host side, NumPy).

    Visibility codes are the regressed visibility rounded to 0 / 1 / 2; `visibility_score` is it
    divided by 2 and clipped to [0, 1], so the metrics' default threshold (0.5) calls a keypoint
    visible from a regressed 1 upwards (`metrics.predictions.visibility_from_scores`).
    """
    if not 0 <= sample < detections.mask.shape[0]:
        raise ValueError(f"sample {sample} is outside the batch of {detections.mask.shape[0]}")
    mask = np.asarray(detections.mask[sample])
    visibility = np.asarray(detections.visibility[sample], np.float64)[mask]
    return FramePrediction(
        frame_id=frame_id,
        boxes=np.asarray(detections.boxes[sample], np.float64)[mask],
        scores=np.asarray(detections.scores[sample], np.float64)[mask],
        keypoints=np.asarray(detections.keypoints[sample], np.float64)[mask].reshape(
            -1, NUM_KEYPOINTS, 3),
        visibility=np.rint(np.clip(visibility, 0, 2)).astype(np.int8),
        visibility_score=np.clip(visibility / 2, 0, 1))
