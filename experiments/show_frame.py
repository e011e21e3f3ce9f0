"""Renders one frame of a dataset to PNG: bird's-eye view of points, boxes and skeletons (ground
truth green, predictions orange) and 3D close-ups of selected humans.

    python -m experiments.show_frame [--data DIR | --config=FILE --split val] --index I \
        [--pred FILE_OR_DIR] [--humans 0 2] --out PNG [--overwrite]

The frame comes from the dataset folder `--data`, or else from a split of the run config
(`input.data_dir/<split>`; `--config` as for every command: experiments/configs/NAME.py or a run's
WORKDIR/config.json).

`--pred` is a prediction file (`voxelkp_jax.metrics.predictions` format) or a folder of them; the
one whose frame id matches the frame is drawn.

An existing PNG is replaced only with `--overwrite`; it may never land in the dataset, on `--pred`
or on a run's own files (`experiments.outputs`).
"""

from __future__ import annotations

from pathlib import Path

from experiments import cli, outputs
from experiments.run_config import DEFAULT_CONFIG
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.inputs import SPLITS, split_folder
from voxelkp_jax.metrics.predictions import (
    PredictionFileError,
    read_prediction,
    read_prediction_dir,
)
from voxelkp_jax.viz import Skeletons, frame_figure, save_png


def load_prediction(path: str, frame_id: str):
    if Path(path).is_dir():
        predictions = read_prediction_dir(path)
        if frame_id not in predictions:
            raise PredictionFileError(f"--pred {path}: no prediction for frame {frame_id!r}; "
                                      "pass the prediction folder of this dataset")
        return predictions[frame_id]
    prediction = read_prediction(path)
    if prediction.frame_id != frame_id:
        raise PredictionFileError(f"--pred {path}: holds frame {prediction.frame_id!r}, not "
                                  f"{frame_id!r}; pass that frame's --index or its own file")
    return prediction


def main(argv=None) -> Path:
    parser = cli.ArgumentParser(__doc__, config=DEFAULT_CONFIG)
    parser.add_argument("--data", help="dataset folder (with index.json); default: the config's "
                                       "--split")
    parser.add_argument("--split", choices=SPLITS, default="val",
                        help="the config's split to read without --data")
    parser.add_argument("--index", type=cli.non_negative_int, default=0,
                        help="position of the frame in the dataset")
    parser.add_argument("--pred", help="prediction file or folder to overlay")
    parser.add_argument("--humans", type=cli.non_negative_int, nargs="*",
                        help="labelled humans to close up (default: most points)")
    parser.add_argument("--closeups", type=cli.non_negative_int, default=3,
                        help="number of close-ups when --humans is not given")
    parser.add_argument("--extent", type=cli.positive_float,
                        help="half width of the bird's-eye view, metres")
    parser.add_argument("--dpi", type=cli.positive_int, default=100)
    parser.add_argument("--out", required=True, type=cli.output_file, help="PNG file to write")
    outputs.add_overwrite_flag(parser, "the PNG")
    args = parser.parse_args(argv)
    data = args.data or split_folder(args.config.input, args.split)
    outputs.check_output_file(args.out, args.overwrite,
                              inputs=[data] + ([args.pred] if args.pred else []))
    dataset = Dataset(data)
    if args.index >= len(dataset):
        raise ValueError(f"--index {args.index}: the dataset has {len(dataset)} frames; choose a "
                         "position below that")
    frame = dataset[args.index]
    prediction = None
    if args.pred is not None:
        prediction = Skeletons.of(load_prediction(args.pred, frame.frame_id))
    fig = frame_figure(frame, prediction, humans=args.humans, max_closeups=args.closeups,
                       extent=args.extent)
    save_png(fig, args.out, dpi=args.dpi)
    print(f"| frame | points | labelled humans | predictions | png |\n|---|---|---|---|---|\n"
          f"| {frame.frame_id} | {frame.num_points} | {len(Skeletons.of_frame(frame))} | "
          f"{'-' if prediction is None else len(prediction)} | {args.out} |")
    return Path(args.out)


if __name__ == "__main__":
    cli.run(main)
