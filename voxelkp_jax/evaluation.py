"""The bridge from frame records and predicted humans to the metrics, shared by
`experiments.score` and the trainer's validation, so both report the same numbers the same way.

`voxelkp_jax.metrics` stays free of the data and model packages: this module is where frame
records (data) meet `Poses` (metrics). Only human boxes are ground truth; boxes without a visible
keypoint only absorb predictions (docs/design.md, Metrics).
"""

from __future__ import annotations

import math

import numpy as np

from voxelkp_jax.data.frame import HUMAN, FrameRecord
from voxelkp_jax.keypoints import NUM_KEYPOINTS, PART_GROUPS
from voxelkp_jax.metrics import FramePrediction, Poses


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


def format_markdown(metrics: dict, rows: list[dict], frames: int,
                    frames_without_predictions: int) -> str:
    """A summary line (matcher, frames, match counts) and the per-part table; NaN shows as n/a."""
    headings = list(rows[0])
    lines = [
        f"Matcher: `{metrics['MATCHER']}`; {frames} frames "
        f"({frames_without_predictions} without predictions); "
        f"{metrics['COUNT/MATCHED']} matched, {metrics['COUNT/FALSE_NEGATIVES']} false negatives, "
        f"{metrics['COUNT/FALSE_POSITIVES']} false positives. MPJPE, PEM and PCK thresholds in "
        "metres.",
        "",
        "| " + " | ".join(headings) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(headings) - 1)) + "|",
    ]
    for row in rows:
        values = list(row.values())[1:]
        cells = [row["part"]] + ["n/a" if math.isnan(v) else f"{v:.4f}" for v in values]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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
