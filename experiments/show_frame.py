"""Renders one frame of a dataset to PNG: bird's-eye view of points, boxes and skeletons (ground
truth green, predictions orange) and 3D close-ups of selected humans.

    python -m experiments.show_frame [--data DIR | --config=FILE --split val] --index I \
        [--pred FILE_OR_DIR] [--humans=0,2] --out PNG [--overwrite]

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

from absl import flags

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


def define_flags(flag_values) -> None:
    flags.DEFINE_string("data", None, "dataset folder (with index.json); default: the config's "
                        "--split", flag_values=flag_values)
    flags.DEFINE_enum("split", "val", SPLITS, "the config's split to read without --data",
                      flag_values=flag_values)
    cli.define(flag_values, "index", cli.non_negative_int, 0,
               "position of the frame in the dataset")
    flags.DEFINE_string("pred", None, "prediction file or folder to overlay",
                        flag_values=flag_values)
    cli.define(flag_values, "humans", cli.comma_list(cli.non_negative_int), None,
               "labelled humans to close up, comma-separated (default: most points)")
    cli.define(flag_values, "closeups", cli.non_negative_int, 3,
               "number of close-ups when --humans is not given")
    cli.define(flag_values, "extent", cli.positive_float, None,
               "half width of the bird's-eye view, metres")
    cli.define(flag_values, "dpi", cli.positive_int, 100, "resolution of the PNG")
    cli.define(flag_values, "out", cli.output_file, None, "PNG file to write", required=True)
    outputs.define_overwrite_flag(flag_values, "the PNG")


def main(argv=None) -> Path:
    args = cli.parse_flags(define_flags, argv, doc=__doc__, config=DEFAULT_CONFIG)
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
