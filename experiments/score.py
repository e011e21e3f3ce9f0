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
import sys

from tqdm import tqdm

from experiments import cli
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.evaluation import (
    format_markdown,
    json_safe,
    score_frames,
    table_rows,
)
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.metrics import (
    DEFAULT_PCK_THRESHOLDS,
    MATCHERS,
    PEM_PENALTY,
    KeypointMetrics,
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
    frames = tqdm(dataset, total=len(dataset), unit="frame", desc="scoring", file=sys.stderr)
    result = score_frames(frames, lambda frame: predictions.get(frame.frame_id), metrics,
                          args.visibility_threshold)
    result.update({"gt": str(args.gt), "pred": str(args.pred)})
    rows = table_rows(result["metrics"], args.pck_thresholds)
    result["table"] = rows
    markdown = format_markdown(result["metrics"], rows, result["frames"],
                               result["frames_without_predictions"])
    print(markdown, end="")
    text = json.dumps(json_safe(result), indent=1, allow_nan=False)
    if args.out:
        write_text_atomic(f"{args.out}/scores.md", markdown)
        write_text_atomic(f"{args.out}/scores.json", text)
    if args.json:
        write_text_atomic(args.json, text)
    return result


if __name__ == "__main__":
    cli.run(main)
