"""Converts Waymo Open Dataset v2 Parquet segments into a project dataset.

    python -m experiments.convert_waymo --root DIR --split validation --out DIR [--segments N]
        [--json PATH] [--overwrite] [--config=experiments/configs/NAME.py]
        [--config.input.waymo.keypoint_frames_only=False] [--config.input.waymo.lasers="(1,2)"]
        [--config.input.waymo.returns="(1,2)"] [--config.input.waymo.ego_motion_correction=True]
        [--config.input.waymo.drop_no_label_zone=True]

Reads `{root}/{split}/{lidar,lidar_calibration,lidar_box,lidar_hkp}/{segment}.parquet`, keeping
what the run config's `input.waymo` says. By default only frames with keypoint labels are kept, as
the paper trains and evaluates on them. `ego_motion_correction` also reads `lidar_pose` and
`vehicle_pose` to correct the TOP lidar's points for the vehicle's motion during the sweep. Prints
one row per segment with what was kept and dropped.

`--out` must be a new or empty folder; `--overwrite` replaces the dataset in it. Page checksums are
verified where the files carry them, and a range beyond 300 m or a non-finite value in a range
image is an error naming the file (a corrupt file, not a point to drop): nothing is written then.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Iterator

import ml_collections
from absl import flags
from tqdm import tqdm

from experiments import cli, outputs
from experiments.run_config import DEFAULT_CONFIG
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import FrameRecord, check_dataset_target, write_dataset
from voxelkp_jax.data.waymo import (
    ALL_LASERS,
    COMPONENTS,
    EGO_MOTION_COMPONENTS,
    RETURNS,
    TOP,
    SegmentCounts,
    WaymoFileError,
    WaymoSegment,
    list_segments,
    missing_files,
)
from voxelkp_jax.markdown import markdown_table

COLUMNS = (  # (SegmentCounts field, table heading)
    ("frames", "frames"),
    ("frames_without_keypoints_skipped", "skipped (no kp)"),
    ("points", "points"),
    ("no_label_zone_points_dropped", "NLZ points dropped"),
    ("boxes", "boxes"),
    ("keypoint_boxes", "kp boxes"),
    ("keypoint_objects_without_box", "kp w/o box (dropped)"),
    ("keypoint_labels_of_other_types", "kp other types (ignored)"),
)


def define_flags(flag_values) -> None:
    flags.DEFINE_string("root", None, "folder holding {split}/{component}/{segment}.parquet",
                        required=True, flag_values=flag_values)
    flags.DEFINE_string("split", "validation", "training, validation or testing",
                        flag_values=flag_values)
    cli.define(flag_values, "out", cli.output_folder, None, "dataset folder to write",
               required=True)
    cli.define(flag_values, "segments", cli.positive_int, None,
               "convert only the first N segments (sorted by name)")
    cli.define(flag_values, "json", cli.output_file, None,
               "also write the summary table as JSON here")
    flags.DEFINE_boolean("overwrite", False, "replace the dataset in --out (by default --out "
                         "must be new or empty) and the --json file", flag_values=flag_values)


def waymo_options(waymo: ml_collections.ConfigDict) -> dict:
    """`config.input.waymo` as WaymoSegment's keyword arguments (and `keypoint_frames_only`),
    checked."""
    for name, allowed in (("lasers", ALL_LASERS), ("returns", RETURNS)):
        chosen = tuple(waymo[name])
        if not chosen or set(chosen) - set(allowed):
            raise ValueError(f"input.waymo.{name} is {chosen}; choose some of {allowed}")
    return {"lasers": list(waymo.lasers), "returns": list(waymo.returns),
            "keypoint_frames_only": waymo.keypoint_frames_only,
            "ego_motion_correction": waymo.ego_motion_correction,
            "drop_no_label_zone": waymo.drop_no_label_zone}


def format_counts(rows: dict[str, SegmentCounts]) -> str:
    """One table row per segment: the name, then its counts."""
    return markdown_table(["segment"] + [heading for _, heading in COLUMNS],
                          ([name] + [getattr(counts, field) for field, _ in COLUMNS]
                           for name, counts in rows.items()),
                          align="l" + "r" * len(COLUMNS))


def main(argv=None) -> dict:
    args = cli.parse_flags(define_flags, argv, doc=__doc__, config=DEFAULT_CONFIG)
    check_dataset_target(args.out, args.overwrite)
    if args.json:
        outputs.check_output_file(args.json, args.overwrite, inputs=[args.root])
    options = waymo_options(args.config.input.waymo)
    keypoint_frames_only = options["keypoint_frames_only"]
    names = list_segments(args.root, args.split)[:args.segments]
    components = COMPONENTS + (EGO_MOTION_COMPONENTS if options["ego_motion_correction"]
                               and TOP in options["lasers"] else ())
    absent = [str(p) for name in names
              for p in missing_files(args.root, args.split, name, components)]
    if absent:
        raise WaymoFileError(f"{len(absent)} component files are missing: {absent}; download "
                             "them or convert fewer segments (--segments)")

    def open_segment(name: str) -> WaymoSegment:
        return WaymoSegment(args.root, args.split, name, lasers=options["lasers"],
                            returns=options["returns"],
                            ego_motion_correction=options["ego_motion_correction"],
                            drop_no_label_zone=options["drop_no_label_zone"])

    # A first pass checks every segment before anything is written and sizes the progress bar;
    # segments are opened one at a time, as a split has more of them than a process may open files.
    total_frames = 0
    for name in names:
        with open_segment(name) as segment:
            total_frames += segment.num_frames(keypoint_frames_only)
    rows = {}

    def frames() -> Iterator[FrameRecord]:
        with tqdm(total=total_frames, unit="frame", desc=f"converting {args.split}") as bar:
            for name in names:
                with open_segment(name) as segment:
                    for frame in segment.frames(keypoint_frames_only):
                        yield frame
                        bar.update()
                    rows[name] = segment.counts

    info = {"source": "waymo_v2", "split": args.split, "segments": names, **options}
    start = time.perf_counter()
    write_dataset(args.out, frames(), info=info, overwrite=args.overwrite)
    seconds = time.perf_counter() - start

    total = SegmentCounts()
    for counts in rows.values():
        total += counts
    print(format_counts({**rows, "total": total}))
    print(f"wrote {total.frames} frames to {args.out} in {seconds:.1f} s "
          f"({total.frames / max(seconds, 1e-9):.2f} frames/s, read + decode + write)")
    flags = {k: v for k, v in vars(args).items() if k != "config"}
    summary = {"args": flags, "input.waymo": options,
               "segments": {k: dataclasses.asdict(v) for k, v in rows.items()},
               "total": dataclasses.asdict(total), "seconds": seconds}
    if args.json:
        write_text_atomic(args.json, json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    cli.run(main)
