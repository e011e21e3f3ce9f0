"""Scores predicted humans against frame records with the official Waymo keypoint metrics.

    python -m experiments.score --pred DIR [--gt DIR] [--out DIR] [--json PATH]
        [--overwrite] [--config=experiments/configs/NAME.py | --config=WORKDIR/config.json]
        [--config.eval.matcher=mean_error|box_iou] [--config.eval.pem_penalty=0.25]
        [--config.eval.iou_threshold=0.5] [--config.eval.pck_thresholds="(0.05,0.1,0.2)"]
        [--visibility-threshold T]

The scoring settings are the run config's `eval` section, which validation during training uses
too. `--gt` is a dataset folder (`index.json` and frame files; default: the config's validation
split, `input.data_dir/val`); only human boxes are ground truth, and boxes without a visible
keypoint only absorb predictions (never false negatives). `--pred` holds one JSON file per frame
(`voxelkp_jax.metrics.predictions`); a frame without a file counts as a frame without
predictions, and a folder without any is an error. Prints the per-part table (MPJPE, PEM, OKS AP,
PCK) as Markdown; `--out DIR` writes it as `scores.md` and `scores.json`, `--json PATH` writes the
JSON alone. An existing output file is replaced only with `--overwrite`, and none may land in
`--gt` or `--pred` or on a run's own files (`experiments.outputs`), even with it.
"""

from __future__ import annotations

import json
import sys

from absl import flags
from tqdm import tqdm

from experiments import cli, outputs
from experiments.run_config import DEFAULT_CONFIG
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.evaluation.scoring import (
    SCORES_FILE,
    SCORES_MARKDOWN,
    format_markdown,
    json_safe,
    keypoint_metrics,
    score_frames,
    table_rows,
)
from voxelkp_jax.inputs import split_folder
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.metrics import (
    PredictionFileError,
    read_prediction_dir,
)

OUT_FILES = (SCORES_MARKDOWN, SCORES_FILE)  # what --out DIR receives


def define_flags(flag_values) -> None:
    flags.DEFINE_string("gt", None, "dataset folder with the ground-truth frames (default: the "
                        "config's validation split)", flag_values=flag_values)
    flags.DEFINE_string("pred", None, "folder of prediction JSON files", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "out", cli.output_folder, None, "write scores.md and scores.json here")
    cli.define(flag_values, "json", cli.output_file, None, "write the JSON result to this file")
    cli.define(flag_values, "visibility-threshold", cli.fraction, None,
               "recompute visibility codes from the files' visibility_score (2 where >= T)")
    outputs.define_overwrite_flag(flag_values, "the --out or --json files")


def main(argv=None) -> dict:
    args = cli.parse_flags(define_flags, argv, doc=__doc__, config=DEFAULT_CONFIG)
    eval_config = args.config.eval
    metrics = keypoint_metrics(eval_config)
    gt = args.gt or str(split_folder(args.config.input, "val"))
    out_files = [f"{args.out}/{name}" for name in OUT_FILES] if args.out else []
    for path in out_files + ([args.json] if args.json else []):
        outputs.check_output_file(path, args.overwrite, inputs=[gt, args.pred])
    dataset = Dataset(gt)
    predictions = read_prediction_dir(args.pred, NUM_KEYPOINTS, known_frame_ids=dataset.frame_ids)
    if args.visibility_threshold is not None:
        lacking = [fid for fid, p in predictions.items() if p.visibility_score is None]
        if lacking:
            raise PredictionFileError(f"--visibility-threshold needs visibility_score in every "
                                      f"prediction file; frame {lacking[0]!r} has none")
    frames = tqdm(dataset, total=len(dataset), unit="frame", desc="scoring", file=sys.stderr)
    result = score_frames(frames, lambda frame: predictions.get(frame.frame_id), metrics,
                          args.visibility_threshold)
    result.update({"gt": gt, "pred": str(args.pred), "eval": eval_config.to_dict()})
    rows = table_rows(result["metrics"], eval_config.pck_thresholds)
    result["table"] = rows
    markdown = format_markdown(result["metrics"], rows, result["frames"],
                               result["frames_without_predictions"])
    print(markdown, end="")
    text = json.dumps(json_safe(result), indent=1, allow_nan=False)
    if args.out:
        for path, content in zip(out_files, (markdown, text), strict=True):
            write_text_atomic(path, content)
    if args.json:
        write_text_atomic(args.json, text)
    return result


if __name__ == "__main__":
    cli.run(main)
