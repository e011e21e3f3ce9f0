"""Waymo Open Dataset v2 files: layout, official column names, and checked column reads (pyarrow).

Layout: `{root}/{split}/{component}/{segment}.parquet`. Columns are flat: struct fields are spelled
out as `[ComponentName].field.subfield`, repeated fields are list columns
(`[LiDARHumanKeypointsComponent].lidar_keypoints[*].type`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from voxelkp_jax.data.frame import FrameFileError

KEY_SEGMENT = "key.segment_context_name"
KEY_TIMESTAMP = "key.frame_timestamp_micros"
KEY_LASER = "key.laser_name"
KEY_OBJECT = "key.laser_object_id"


RANGE_IMAGE_COMPONENTS = {"lidar": "[LiDARComponent]", "lidar_pose": "[LiDARPoseComponent]"}


def range_image_columns(component: str, return_index: int) -> tuple[str, str]:
    """The (values, shape) columns of range image return 1 or 2 of `lidar` or `lidar_pose`."""
    prefix = f"{RANGE_IMAGE_COMPONENTS[component]}.range_image_return{return_index}"
    return f"{prefix}.values", f"{prefix}.shape"


CALIB_EXTRINSIC = "[LiDARCalibrationComponent].extrinsic.transform"
CALIB_INCLINATION_MIN = "[LiDARCalibrationComponent].beam_inclination.min"
CALIB_INCLINATION_MAX = "[LiDARCalibrationComponent].beam_inclination.max"
CALIB_INCLINATION_VALUES = "[LiDARCalibrationComponent].beam_inclination.values"

BOX_COLUMNS = tuple(f"[LiDARBoxComponent].box.{field}" for field in (
    "center.x", "center.y", "center.z", "size.x", "size.y", "size.z", "heading"))
BOX_TYPE = "[LiDARBoxComponent].type"

_HKP = "[LiDARHumanKeypointsComponent].lidar_keypoints[*]"
HKP_TYPE = f"{_HKP}.type"
HKP_LOCATION = tuple(f"{_HKP}.keypoint_3d.location_m.{axis}" for axis in "xyz")
HKP_OCCLUDED = f"{_HKP}.keypoint_3d.visibility.is_occluded"

VEHICLE_POSE = "[VehiclePoseComponent].world_from_vehicle.transform"

# The columns read from each component (range image columns come on top, per return).
COMPONENT_COLUMNS = {
    "lidar": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_LASER),
    "lidar_calibration": (KEY_SEGMENT, KEY_LASER, CALIB_EXTRINSIC, CALIB_INCLINATION_MIN,
                          CALIB_INCLINATION_MAX, CALIB_INCLINATION_VALUES),
    "lidar_box": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_OBJECT, *BOX_COLUMNS, BOX_TYPE),
    "lidar_hkp": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_OBJECT, HKP_TYPE, *HKP_LOCATION, HKP_OCCLUDED),
    "lidar_pose": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_LASER),
    "vehicle_pose": (KEY_SEGMENT, KEY_TIMESTAMP, VEHICLE_POSE),
}
COMPONENTS = ("lidar", "lidar_calibration", "lidar_box", "lidar_hkp")
# Needed only for the TOP lidar's ego-motion correction.
EGO_MOTION_COMPONENTS = ("lidar_pose", "vehicle_pose")


class WaymoFileError(FrameFileError):
    """A Waymo v2 file is missing, unreadable, lacks columns, or disagrees with the others."""


def component_path(root: str | Path, split: str, component: str, segment: str) -> Path:
    return Path(root) / split / component / f"{segment}.parquet"


def list_segments(root: str | Path, split: str) -> list[str]:
    """Names of the segments of a split (those with a `lidar` file), sorted."""
    split_dir = Path(root) / split
    lidar_dir = split_dir / "lidar"
    if not lidar_dir.is_dir():
        present = sorted(p.name for p in split_dir.iterdir()) if split_dir.is_dir() else []
        raise WaymoFileError(
            f"{lidar_dir}: no such folder (found {present or 'nothing'} in {split_dir}); expected "
            "the Waymo v2 layout {root}/{split}/{component}/{segment}.parquet with the components "
            f"{list(COMPONENTS)}")
    segments = sorted(p.stem for p in lidar_dir.glob("*.parquet"))
    if not segments:
        raise WaymoFileError(f"{lidar_dir}: holds no .parquet files; download the lidar component "
                             f"of the {split!r} split there")
    return segments


def missing_files(root: str | Path, split: str, segment: str,
                  components: Sequence[str] = COMPONENTS) -> list[Path]:
    """The files of a segment's `components` that do not exist."""
    paths = (component_path(root, split, c, segment) for c in components)
    return [path for path in paths if not path.is_file()]


def open_parquet(path: Path, component: str, columns: Sequence[str]) -> pq.ParquetFile:
    """Opens a component file and checks that it has `columns`; its reads verify the page
    checksums where the file carries them (a flipped bit in a page is an error, not a wrong
    number)."""
    if not path.is_file():
        raise WaymoFileError(f"{path}: no such file; download the {component!r} component of this "
                             "segment (Waymo v2 Parquet) into that folder")
    try:
        parquet = pq.ParquetFile(path, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as e:
        raise WaymoFileError(f"{path}: not a readable Parquet file ({e}); download it again") from e
    missing = [c for c in columns if c not in parquet.schema_arrow.names]
    if missing:
        raise WaymoFileError(f"{path}: missing columns {missing}; this is not a Waymo v2 "
                             f"{component!r} file, or it was written with other column names "
                             "(Waymo v2.0.0 or later is needed)")
    return parquet


def read_columns(parquet: pq.ParquetFile, path: Path, columns: Sequence[str],
                 row_group: int | None = None) -> pa.Table:
    """`columns` of the whole file, or of one row group; a page that fails its checksum or does
    not decode is a WaymoFileError naming the file (whose name is the segment's)."""
    try:
        if row_group is None:
            return parquet.read(columns=list(columns))
        return parquet.read_row_group(row_group, columns=list(columns))
    except (pa.ArrowException, OSError) as e:
        raise WaymoFileError(f"{path}: corrupt data in columns {list(columns)} ({e}); download "
                             "this file of the segment again") from e


def read_component(path: Path, component: str, segment: str) -> pa.Table:
    """Reads the `COMPONENT_COLUMNS` of a (small) component file, checking it is `segment`'s."""
    columns = COMPONENT_COLUMNS[component]
    table = read_columns(open_parquet(path, component, columns), path, columns)
    check_segment_column(table, path, segment)
    return table


def check_segment_column(table: pa.Table, path: Path, segment: str) -> None:
    names = pc.unique(table.column(KEY_SEGMENT)).to_pylist()
    if any(name != segment for name in names):
        raise WaymoFileError(f"{path}: holds rows of segments {names}, but its file name says "
                             f"{segment!r}; each file must hold only the segment it is named after")


def numbers(table: pa.Table, column: str, dtype, path: Path) -> np.ndarray:
    """A scalar column without nulls, as a NumPy array of `dtype`."""
    array = table.column(column)
    if array.null_count:
        raise WaymoFileError(f"{path}: column {column!r} has {array.null_count} null values")
    try:
        return np.asarray(array.to_numpy(), dtype)
    except (pa.ArrowException, TypeError, ValueError) as e:
        raise WaymoFileError(f"{path}: column {column!r} is not numeric ({array.type})") from e


def _list_column(table: pa.Table, column: str, path: Path) -> pa.ChunkedArray:
    array = table.column(column)
    if not (pa.types.is_list(array.type) or pa.types.is_large_list(array.type)):
        raise WaymoFileError(f"{path}: column {column!r} should be a list column, got {array.type}")
    return array


def list_lengths(table: pa.Table, column: str, path: Path) -> np.ndarray:
    """[rows] int64 length of each list in a list column (a null list has length 0)."""
    lengths = pc.list_value_length(_list_column(table, column, path))
    return np.asarray(pc.fill_null(lengths, 0).to_numpy(), np.int64)


def flat_list(table: pa.Table, column: str, dtype, path: Path, fill=None) -> np.ndarray:
    """The elements of a list column, row after row; null elements become `fill` (or an error)."""
    flat = pc.list_flatten(_list_column(table, column, path))
    if flat.null_count:
        if fill is None:
            raise WaymoFileError(f"{path}: column {column!r} has {flat.null_count} null elements")
        flat = flat.fill_null(fill)
    try:
        return np.asarray(flat.to_numpy(), dtype)
    except (pa.ArrowException, TypeError, ValueError) as e:
        raise WaymoFileError(f"{path}: column {column!r} holds {flat.type}, not numbers") from e
