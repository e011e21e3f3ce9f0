"""Waymo Open Dataset v2 (Parquet) to frame records, with pyarrow only (SPEC section 8).

Layout: `{root}/{split}/{component}/{segment}.parquet` for the components `lidar`, `lidar_calibration`,
`lidar_box` and `lidar_hkp`. A `WaymoSegment` reads the small label and calibration files whole, reads
only the key columns of the `lidar` file up front, and then decodes the range images of one frame at a
time, reading each Parquet row group once.

Labels: boxes and keypoints are joined on (`key.frame_timestamp_micros`, `key.laser_object_id`).
Keypoints of an object without a box in that frame are dropped and counted; keypoint types outside the 14
slots are ignored and counted (`SegmentCounts`). Everything else that does not fit (missing files or
columns, duplicate labels, labels of frames the lidar file lacks) is a `WaymoFileError` naming the file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from voxelkp_jax.data.frame import HUMAN, OTHER, SIGN, VEHICLE, FrameFileError, FrameRecord
from voxelkp_jax.data.waymo_range_image import beam_inclinations, range_image_to_points
from voxelkp_jax.keypoints import NUM_KEYPOINTS, SLOT_OF_WAYMO_TYPE, VIS_OCCLUDED, VIS_VISIBLE

LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
ALL_LASERS = tuple(LASER_NAMES)

KEY_SEGMENT = "key.segment_context_name"
KEY_TIMESTAMP = "key.frame_timestamp_micros"
KEY_LASER = "key.laser_name"
KEY_OBJECT = "key.laser_object_id"


def range_image_columns(return_index: int) -> tuple[str, str]:
    """The (values, shape) columns of range image return 1 or 2 in the `lidar` component."""
    prefix = f"[LiDARComponent].range_image_return{return_index}"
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

COMPONENT_COLUMNS = {
    "lidar": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_LASER),
    "lidar_calibration": (KEY_SEGMENT, KEY_LASER, CALIB_EXTRINSIC, CALIB_INCLINATION_MIN,
                          CALIB_INCLINATION_MAX, CALIB_INCLINATION_VALUES),
    "lidar_box": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_OBJECT, *BOX_COLUMNS, BOX_TYPE),
    "lidar_hkp": (KEY_SEGMENT, KEY_TIMESTAMP, KEY_OBJECT, HKP_TYPE, *HKP_LOCATION, HKP_OCCLUDED),
}
COMPONENTS = tuple(COMPONENT_COLUMNS)

# Waymo `Label.Type`: 1 vehicle, 2 pedestrian, 3 sign, 4 cyclist; 0 (unknown) and anything else is OTHER.
CLASS_OF_BOX_TYPE = {1: VEHICLE, 2: HUMAN, 3: SIGN, 4: HUMAN}



def _lookup(mapping: dict[int, int], ids: np.ndarray, default: int) -> np.ndarray:
    """`mapping[id]` for every id, `default` for ids the mapping lacks."""
    table = np.full(max(mapping) + 1, default, np.int64)
    table[list(mapping)] = list(mapping.values())
    known = (ids >= 0) & (ids < len(table))
    return np.where(known, table[np.where(known, ids, 0)], default)


class WaymoFileError(FrameFileError):
    """A Waymo v2 file is missing, unreadable, lacks columns, or disagrees with the other components."""


@dataclasses.dataclass
class SegmentCounts:
    """What reading a segment kept and dropped.

    The two label counts cover the segment's whole label files; the frame counts grow as frames are read.
    """

    frames: int = 0
    frames_without_keypoints_skipped: int = 0
    points: int = 0
    boxes: int = 0
    keypoint_boxes: int = 0
    keypoint_objects_without_box: int = 0
    keypoint_labels_of_other_types: int = 0

    def __iadd__(self, other: "SegmentCounts") -> "SegmentCounts":
        for field in dataclasses.fields(self):
            setattr(self, field.name, getattr(self, field.name) + getattr(other, field.name))
        return self


def component_path(root: str | Path, split: str, component: str, segment: str) -> Path:
    return Path(root) / split / component / f"{segment}.parquet"


def list_segments(root: str | Path, split: str) -> list[str]:
    """Names of the segments of a split (those with a `lidar` file), sorted."""
    lidar_dir = Path(root) / split / "lidar"
    if not lidar_dir.is_dir():
        present = sorted(p.name for p in (Path(root) / split).iterdir()) if (Path(root) / split).is_dir() else []
        raise WaymoFileError(
            f"{lidar_dir}: no such folder (found {present or 'nothing'} under {Path(root) / split}); "
            f"expected the Waymo v2 layout {{root}}/{{split}}/{{component}}/{{segment}}.parquet with the "
            f"components {list(COMPONENTS)}")
    segments = sorted(p.stem for p in lidar_dir.glob("*.parquet"))
    if not segments:
        raise WaymoFileError(f"{lidar_dir}: holds no .parquet files; download the lidar component of "
                             f"the {split!r} split there")
    return segments


def missing_files(root: str | Path, split: str, segment: str) -> list[Path]:
    """The component files of a segment that do not exist."""
    return [path for path in (component_path(root, split, c, segment) for c in COMPONENTS)
            if not path.is_file()]


def _open_parquet(path: Path, component: str, columns: Sequence[str]) -> pq.ParquetFile:
    """Opens a component file and checks that it has `columns`."""
    if not path.is_file():
        raise WaymoFileError(f"{path}: no such file; download the {component!r} component of this "
                             "segment (Waymo v2 Parquet) into that folder")
    try:
        parquet = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as e:
        raise WaymoFileError(f"{path}: not a readable Parquet file ({e}); download it again") from e
    missing = [c for c in columns if c not in parquet.schema_arrow.names]
    if missing:
        raise WaymoFileError(f"{path}: missing columns {missing}; this is not a Waymo v2 {component!r} "
                             "file, or it was written with other column names (v2.0.0 or later needed)")
    return parquet


def _check_segment_column(table: pa.Table, path: Path, segment: str) -> None:
    names = pc.unique(table.column(KEY_SEGMENT)).to_pylist()
    if any(name != segment for name in names):
        raise WaymoFileError(f"{path}: holds rows of segments {names}, but its file name says "
                             f"{segment!r}; each file must hold only the segment it is named after")


def _numbers(table: pa.Table, column: str, dtype, path: Path) -> np.ndarray:
    """A non-null scalar column as a NumPy array."""
    array = table.column(column)
    if array.null_count:
        raise WaymoFileError(f"{path}: column {column!r} has {array.null_count} null values")
    try:
        return np.asarray(array.to_numpy(), dtype)
    except (pa.ArrowException, TypeError, ValueError) as e:
        raise WaymoFileError(f"{path}: column {column!r} is not numeric ({array.type})") from e


def _flat_list(table: pa.Table, column: str, dtype, path: Path, fill=None) -> np.ndarray:
    """The concatenated elements of a list column; null elements become `fill` (or an error)."""
    array = table.column(column)
    if not pa.types.is_list(array.type) and not pa.types.is_large_list(array.type):
        raise WaymoFileError(f"{path}: column {column!r} should be a list column, got {array.type}")
    flat = pc.list_flatten(array)
    if flat.null_count:
        if fill is None:
            raise WaymoFileError(f"{path}: column {column!r} has {flat.null_count} null list elements")
        flat = flat.fill_null(fill)
    return np.asarray(flat.to_numpy(), dtype)


class WaymoSegment:
    """One Waymo v2 segment: calibration and labels in memory, range images decoded frame by frame.

    Args:
      root, split, segment: the files are `{root}/{split}/{component}/{segment}.parquet`.
      lasers: Waymo laser names to decode (1 TOP, 2 FRONT, 3 SIDE_LEFT, 4 SIDE_RIGHT, 5 REAR).
      returns: range image returns to decode, (1,) or (1, 2).
    """

    def __init__(self, root: str | Path, split: str, segment: str,
                 lasers: Sequence[int] = ALL_LASERS, returns: Sequence[int] = (1,)):
        self.segment = segment
        self.lasers = tuple(int(laser) for laser in lasers)
        self.returns = tuple(int(r) for r in returns)
        if not self.lasers or any(laser not in LASER_NAMES for laser in self.lasers):
            raise ValueError(f"lasers {list(lasers)} must be a non-empty subset of {LASER_NAMES}")
        if not self.returns or any(r not in (1, 2) for r in self.returns):
            raise ValueError(f"returns {list(returns)} must be a non-empty subset of (1, 2)")
        absent = missing_files(root, split, segment)
        if absent:
            raise WaymoFileError(f"segment {segment!r} lacks the files {[str(p) for p in absent]}; "
                                 f"download those components ({list(COMPONENTS)} are all needed)")
        self.paths = {c: component_path(root, split, c, segment) for c in COMPONENTS}
        self.counts = SegmentCounts()
        self._calibration = self._read_calibration()
        self._read_labels()
        self._read_lidar_index()

    def _read_table(self, component: str) -> pa.Table:
        path = self.paths[component]
        columns = COMPONENT_COLUMNS[component]
        table = _open_parquet(path, component, columns).read(columns=list(columns))
        _check_segment_column(table, path, self.segment)
        return table

    def _read_calibration(self) -> dict[int, tuple[np.ndarray, float, float, np.ndarray | None]]:
        """laser name -> (extrinsic [4, 4], inclination min, max, values [H] or None)."""
        path = self.paths["lidar_calibration"]
        table = self._read_table("lidar_calibration")
        names = _numbers(table, KEY_LASER, np.int64, path)
        calibration = {}
        for laser in self.lasers:
            rows = np.flatnonzero(names == laser)
            if len(rows) != 1:
                raise WaymoFileError(f"{path}: {len(rows)} calibration rows for laser {laser} "
                                     f"({LASER_NAMES[laser]}), expected 1; choose other lasers or fix it")
            row = table.slice(int(rows[0]), 1)
            extrinsic = row.column(CALIB_EXTRINSIC)[0].as_py()
            if extrinsic is None or len(extrinsic) != 16:
                raise WaymoFileError(f"{path}: {CALIB_EXTRINSIC!r} of laser {laser} must hold 16 numbers "
                                     "(row-major 4x4)")
            values = row.column(CALIB_INCLINATION_VALUES)[0].as_py()
            calibration[laser] = (
                np.asarray(extrinsic, np.float64).reshape(4, 4),
                float(_numbers(row, CALIB_INCLINATION_MIN, np.float64, path)[0]),
                float(_numbers(row, CALIB_INCLINATION_MAX, np.float64, path)[0]),
                None if not values else np.asarray(values, np.float64))
        return calibration

    def _read_labels(self) -> None:
        """Boxes sorted by timestamp, with their keypoints joined in from `lidar_hkp`."""
        box_path, hkp_path = self.paths["lidar_box"], self.paths["lidar_hkp"]
        boxes = self._read_table("lidar_box")
        timestamps = _numbers(boxes, KEY_TIMESTAMP, np.int64, box_path)
        order = np.argsort(timestamps, kind="stable")
        self._box_timestamps = timestamps[order]
        object_ids = np.asarray(boxes.column(KEY_OBJECT).to_pylist(), object)[order]
        self._boxes = np.stack([_numbers(boxes, c, np.float64, box_path) for c in BOX_COLUMNS], -1)[order]
        box_types = _numbers(boxes, BOX_TYPE, np.int64, box_path)[order]
        self._box_class = _lookup(CLASS_OF_BOX_TYPE, box_types, OTHER).astype(np.int32)

        box_of_key = {}
        for i, key in enumerate(zip(self._box_timestamps.tolist(), object_ids)):
            if key in box_of_key:
                raise WaymoFileError(f"{box_path}: object {key[1]!r} has two boxes at timestamp {key[0]}")
            box_of_key[key] = i

        hkp = self._read_table("lidar_hkp")
        hkp_timestamps = _numbers(hkp, KEY_TIMESTAMP, np.int64, hkp_path).tolist()
        hkp_objects = hkp.column(KEY_OBJECT).to_pylist()
        box_of_row = np.array([box_of_key.get(key, -1) for key in zip(hkp_timestamps, hkp_objects)],
                              np.int64)
        matched = box_of_row[box_of_row >= 0]
        if len(np.unique(matched)) != len(matched):
            raise WaymoFileError(f"{hkp_path}: an object has two keypoint rows in one frame")
        self.counts.keypoint_objects_without_box = int(np.sum(box_of_row < 0))

        lengths = [pc.fill_null(pc.list_value_length(hkp.column(c)), 0).to_numpy()
                   for c in (HKP_TYPE, *HKP_LOCATION, HKP_OCCLUDED)]
        if any(not np.array_equal(lengths[0], n) for n in lengths[1:]):
            raise WaymoFileError(f"{hkp_path}: the keypoint list columns of a row differ in length")
        types = _flat_list(hkp, HKP_TYPE, np.int64, hkp_path)
        location = np.stack([_flat_list(hkp, c, np.float64, hkp_path) for c in HKP_LOCATION], -1)
        # An unset proto bool reads as false, so a null occlusion flag means "not occluded".
        occluded = _flat_list(hkp, HKP_OCCLUDED, bool, hkp_path, fill=False)
        label_box = np.repeat(box_of_row, lengths[0])
        slot = _lookup(SLOT_OF_WAYMO_TYPE, types, -1)
        self.counts.keypoint_labels_of_other_types = int(np.sum(slot < 0))
        keep = (slot >= 0) & (label_box >= 0)
        label_box, slot = label_box[keep], slot[keep]
        if len(np.unique(label_box * NUM_KEYPOINTS + slot)) != len(slot):
            raise WaymoFileError(f"{hkp_path}: a keypoint type appears twice for one object")

        m = len(self._boxes)
        self._keypoints = np.repeat(self._boxes[:, None, :3], NUM_KEYPOINTS, axis=1)
        self._keypoints[label_box, slot] = location[keep]
        self._visibility = np.zeros((m, NUM_KEYPOINTS), np.int8)
        self._visibility[label_box, slot] = np.where(occluded[keep], VIS_OCCLUDED, VIS_VISIBLE)
        self._has_keypoints = np.zeros((m,), bool)
        self._has_keypoints[matched] = True

    def _read_lidar_index(self) -> None:
        """The row (and row group) of every requested laser in every frame, from the key columns only."""
        path = self.paths["lidar"]
        value_columns = [c for r in self.returns for c in range_image_columns(r)]
        self._lidar = _open_parquet(path, "lidar", [*COMPONENT_COLUMNS["lidar"], *value_columns])
        keys = self._lidar.read(columns=list(COMPONENT_COLUMNS["lidar"]))
        _check_segment_column(keys, path, self.segment)
        timestamps = _numbers(keys, KEY_TIMESTAMP, np.int64, path)
        laser_names = _numbers(keys, KEY_LASER, np.int64, path)
        metadata = self._lidar.metadata
        self._row_group_starts = np.cumsum(
            [0] + [metadata.row_group(i).num_rows for i in range(metadata.num_row_groups)])
        self.timestamps = np.unique(timestamps)
        rows_of_key = {}
        for row, key in enumerate(zip(timestamps.tolist(), laser_names.tolist())):
            rows_of_key.setdefault(key, []).append(row)
        self._rows_of_frame = {}
        for frame_ts in self.timestamps.tolist():
            rows = {}
            for laser in self.lasers:
                found = rows_of_key.get((frame_ts, laser), [])
                if len(found) != 1:
                    raise WaymoFileError(f"{path}: {len(found)} rows for laser {laser} "
                                         f"({LASER_NAMES[laser]}) at timestamp {frame_ts}, expected 1; "
                                         "choose other lasers or download the file again")
                rows[laser] = found[0]
            self._rows_of_frame[frame_ts] = rows
        orphans = np.setdiff1d(self._box_timestamps, self.timestamps)
        if len(orphans):
            raise WaymoFileError(f"{self.paths['lidar_box']}: boxes at {len(orphans)} timestamps that "
                                 f"{path} lacks (first {int(orphans[0])}); the files are of different "
                                 "segment versions, download them again")

    @property
    def keypoint_timestamps(self) -> np.ndarray:
        """[F'] int64 sorted timestamps of the frames with at least one keypoint-labelled box."""
        return np.unique(self._box_timestamps[self._has_keypoints])

    def num_frames(self, keypoint_frames_only: bool = False) -> int:
        return len(self.keypoint_timestamps if keypoint_frames_only else self.timestamps)

    def frames(self, keypoint_frames_only: bool = False) -> Iterator[FrameRecord]:
        """Frame records in timestamp order, id `"{segment}_{timestamp}"`; counts go to `self.counts`."""
        wanted = self.keypoint_timestamps if keypoint_frames_only else self.timestamps
        self.counts.frames_without_keypoints_skipped += len(self.timestamps) - len(wanted)
        # Each row group is read once and freed once the last frame that needs it is done.
        groups_of_frame = {ts: {self._row_group(row) for row in self._rows_of_frame[ts].values()}
                           for ts in wanted.tolist()}
        pending = {}
        for groups in groups_of_frame.values():
            for group in groups:
                pending[group] = pending.get(group, 0) + 1
        cache = {}
        for frame_ts, groups in groups_of_frame.items():
            for group in groups - cache.keys():
                cache[group] = self._lidar.read_row_group(group, columns=[
                    c for r in self.returns for c in range_image_columns(r)])
            points = np.concatenate([self._decode(cache, frame_ts, laser, r)
                                     for laser in self.lasers for r in self.returns])
            for group in groups:
                pending[group] -= 1
                if not pending[group]:
                    del cache[group]
            yield self._record(frame_ts, points)

    def _row_group(self, row: int) -> int:
        return int(np.searchsorted(self._row_group_starts, row, side="right") - 1)

    def _decode(self, cache: dict[int, pa.Table], frame_ts: int, laser: int, return_index: int):
        path = self.paths["lidar"]
        row = self._rows_of_frame[frame_ts][laser]
        group = self._row_group(row)
        local = row - int(self._row_group_starts[group])
        values_column, shape_column = range_image_columns(return_index)
        values = cache[group].column(values_column)[local].values
        shape = cache[group].column(shape_column)[local].as_py()
        where = f"{path}: laser {laser} ({LASER_NAMES[laser]}) at timestamp {frame_ts}"
        if values is None or shape is None:
            raise WaymoFileError(f"{where}: {values_column!r} or {shape_column!r} is null; decode "
                                 "return 1 only or download the file again")
        if len(shape) != 3 or shape[2] < 3 or int(np.prod(shape)) != len(values):
            raise WaymoFileError(f"{where}: {len(values)} range image values do not fit the shape "
                                 f"{shape} (expected [H, W, >= 3])")
        range_image = np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(shape)
        extrinsic, low, high, given = self._calibration[laser]
        try:
            inclinations = beam_inclinations(shape[0], low, high, given)
        except ValueError as e:
            raise WaymoFileError(f"{self.paths['lidar_calibration']}: laser {laser}: {e}") from e
        return range_image_to_points(range_image, extrinsic, inclinations)

    def _record(self, frame_ts: int, points: np.ndarray) -> FrameRecord:
        lo, hi = np.searchsorted(self._box_timestamps, [frame_ts, frame_ts + 1])
        try:
            record = FrameRecord.create(
                f"{self.segment}_{frame_ts}", points, self._boxes[lo:hi], self._box_class[lo:hi],
                self._keypoints[lo:hi], self._visibility[lo:hi], self._has_keypoints[lo:hi])
        except ValueError as e:
            raise WaymoFileError(f"segment {self.segment!r} ({self.paths['lidar_box']}): {e}") from e
        self.counts.frames += 1
        self.counts.points += record.num_points
        self.counts.boxes += record.num_boxes
        self.counts.keypoint_boxes += int(record.has_keypoints.sum())
        return record
