"""Scores predicted humans against frame records with the official Waymo keypoint metrics.

    python -m experiments.score --gt DIR --pred DIR [--out DIR] [--json PATH]
        [--matcher mean_error|box_iou] [--pem-penalty 0.25] [--iou-threshold 0.5]
        [--visibility-threshold T] [--pck-thresholds 0.05 0.1 0.2 0.3 0.4 0.5]

`--gt` is a dataset folder (`index.json` and frame files); only human boxes are ground truth, and
boxes without a visible keypoint only absorb predictions (never false negatives). `--pred` holds one
JSON file per frame (`voxelkp_jax.metrics.predictions`); a frame without a file counts as a frame
without predictions. Prints the per-part table (MPJPE, PEM, OKS AP, PCK) as Markdown; `--out DIR`
writes it as `scores.md` and `scores.json`, `--json PATH` writes the JSON alone.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
from tqdm import tqdm

from experiments import cli
from experiments.reporting import markdown_table
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import HUMAN, Dataset, FrameRecord
from voxelkp_jax.keypoints import NUM_KEYPOINTS, PART_GROUPS
from voxelkp_jax.metrics import (
    DEFAULT_PCK_THRESHOLDS,
    MATCHERS,
    PEM_PENALTY,
    FramePrediction,
    KeypointMetrics,
    Poses,
    PredictionFileError,
    read_prediction_dir,
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = cli.ArgumentParser(__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--gt", required=True, help="dataset folder with the ground-truth frames")
    parser.add_argument("--pred", required=True, help="folder of prediction JSON files")
    parser.add_argument("--out", default=None, type=cli.output_folder,
                        help="write scores.md and scores.json here")
    parser.add_argument("--json", default=None, type=cli.output_file,
                        help="write the JSON result to this file")
    parser.add_argument("--matcher", choices=MATCHERS, default="mean_error",
                        help="mean_error: official PEM matcher (default); box_iou: 3D IoU "
                             "Hungarian, the paper's protocol for MPJPE and OKS")
    parser.add_argument("--pem-penalty", type=cli.non_negative_float, default=PEM_PENALTY,
                        help="PEM's C in metres")
    parser.add_argument("--iou-threshold", type=cli.positive_fraction, default=0.5,
                        help="IoU a box_iou match needs")
    parser.add_argument("--visibility-threshold", type=cli.fraction, default=None,
                        help="recompute visibility codes from the files' visibility_score "
                             "(2 where >= T)")
    parser.add_argument("--pck-thresholds", type=cli.positive_float, nargs="+",
                        default=list(DEFAULT_PCK_THRESHOLDS), help="PCK thresholds in metres")
    return parser.parse_args(argv)


def ground_truth_poses(frame: FrameRecord) -> Poses:
    """The frame's human boxes with their keypoints."""
    humans = frame.box_class == HUMAN
    return Poses.create(frame.boxes[humans], frame.keypoints[humans], frame.visibility[humans])


def predicted_poses(prediction: FramePrediction | None,
                    visibility_threshold: float | None) -> Poses:
    """The frame's predicted humans; none for a frame without a prediction file."""
    if prediction is None:
        return Poses.empty(NUM_KEYPOINTS)
    if visibility_threshold is not None:
        prediction = prediction.with_visibility_threshold(visibility_threshold)
    return Poses.create(prediction.boxes, prediction.keypoints, prediction.visibility)


def score(dataset: Dataset, predictions: dict[str, FramePrediction], metrics: KeypointMetrics,
          visibility_threshold: float | None = None) -> dict:
    """Feeds every frame of `dataset` to `metrics`; returns its result and the frame counts."""
    for frame in tqdm(dataset, total=len(dataset), unit="frame", desc="scoring", file=sys.stderr):
        metrics.update(ground_truth_poses(frame),
                       predicted_poses(predictions.get(frame.frame_id), visibility_threshold))
    return {"frames": len(dataset),
            "frames_without_predictions": sum(fid not in predictions for fid in dataset.frame_ids),
            "metrics": metrics.result()}


def table_rows(result: dict, pck_thresholds) -> list[dict]:
    """One row per part group: MPJPE, PEM, OKS AP and PCK at each threshold."""
    metrics = result["metrics"]
    rows = []
    for part in PART_GROUPS:
        row = {"part": part, "MPJPE": metrics[f"MPJPE/{part}"], "PEM": metrics[f"PEM/{part}"],
               "OKS AP": metrics[f"OKS/{part} AP"]}
        row.update({f"PCK @ {t:.2f}": metrics[f"PCK/{part} @ {t:.2f}"] for t in pck_thresholds})
        rows.append(row)
    return rows


def _shown(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.4f}"


def format_markdown(result: dict, rows: list[dict]) -> str:
    """A summary line (matcher, frames, match counts) and the per-part table; NaN shows as n/a."""
    metrics = result["metrics"]
    headings = list(rows[0])
    cells = ([row["part"], *map(_shown, list(row.values())[1:])] for row in rows)
    return "\n".join([
        f"Matcher: `{metrics['MATCHER']}`; {result['frames']} frames "
        f"({result['frames_without_predictions']} without predictions); "
        f"{metrics['COUNT/MATCHED']} matched, {metrics['COUNT/FALSE_NEGATIVES']} false negatives, "
        f"{metrics['COUNT/FALSE_POSITIVES']} false positives. MPJPE, PEM and PCK thresholds in "
        "metres.",
        "",
        markdown_table(headings, cells, align="l" + "r" * (len(headings) - 1)),
    ]) + "\n"


def _json_safe(value):
    """NaN (nothing to average) becomes null, which strict JSON readers accept."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)) and math.isnan(value):
        return None
    return value


def main(argv=None) -> dict:
    args = parse_args(argv)
    dataset = Dataset(args.gt)
    predictions = read_prediction_dir(args.pred, NUM_KEYPOINTS, known_frame_ids=dataset.frame_ids)
    if args.visibility_threshold is not None:
        lacking = [fid for fid, p in predictions.items() if p.visibility_score is None]
        if lacking:
            raise PredictionFileError(f"--visibility-threshold needs visibility_score in every "
                                      f"prediction file; frame {lacking[0]!r} has none")
    metrics = KeypointMetrics(args.matcher, pem_penalty=args.pem_penalty,
                              iou_threshold=args.iou_threshold, pck_thresholds=args.pck_thresholds)
    result = score(dataset, predictions, metrics, args.visibility_threshold)
    result.update({"gt": str(args.gt), "pred": str(args.pred)})
    rows = table_rows(result, args.pck_thresholds)
    result["table"] = rows
    markdown = format_markdown(result, rows)
    print(markdown, end="")
    text = json.dumps(_json_safe(result), indent=1, allow_nan=False)
    if args.out:
        write_text_atomic(f"{args.out}/scores.md", markdown)
        write_text_atomic(f"{args.out}/scores.json", text)
    if args.json:
        write_text_atomic(args.json, text)
    return result


if __name__ == "__main__":
    cli.run(main)
