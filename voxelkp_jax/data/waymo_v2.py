"""Waymo Open Dataset v2 (Parquet) to frame records, with pyarrow only (SPEC section 8).

A `WaymoSegment` reads a segment's `lidar_calibration`, `lidar_box` and `lidar_hkp` files whole
(they are small) and only the key columns of its `lidar` file; `frames()` then decodes the range
images frame by frame in timestamp order, reading each Parquet row group once.

Boxes and keypoints are joined on (`key.frame_timestamp_micros`, `key.laser_object_id`).
Keypoints of an object without a box in that frame are dropped and counted, keypoint types outside
the 14 slots are ignored and counted (`SegmentCounts`); anything else that does not fit (missing
files or columns, duplicate labels, labels of frames the lidar file lacks) is a `WaymoFileError`
naming the file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from voxelkp_jax.data import waymo_v2_files as files
from voxelkp_jax.data.frame import HUMAN, OTHER, SIGN, VEHICLE, FrameRecord
from voxelkp_jax.data.waymo_range_image import beam_inclinations, range_image_to_points
from voxelkp_jax.data.waymo_v2_files import WaymoFileError, list_segments, missing_files
from voxelkp_jax.keypoints import NUM_KEYPOINTS, SLOT_OF_WAYMO_TYPE, VIS_OCCLUDED, VIS_VISIBLE

__all__ = ["ALL_LASERS", "LASER_NAMES", "SegmentCounts", "SegmentLabels", "WaymoFileError",
           "WaymoSegment", "list_segments", "missing_files", "read_labels"]

LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
ALL_LASERS = tuple(LASER_NAMES)

# Waymo `Label.Type`: 1 vehicle, 2 pedestrian, 3 sign, 4 cyclist; 0 (unknown) and others are OTHER.
CLASS_OF_BOX_TYPE = {1: VEHICLE, 2: HUMAN, 3: SIGN, 4: HUMAN}


def _lookup(mapping: dict[int, int], ids: np.ndarray, default: int) -> np.ndarray:
    """`mapping[id]` for every id, `default` for ids the mapping lacks."""
    table = np.full(max(mapping) + 1, default, np.int64)
    table[list(mapping)] = list(mapping.values())
    known = (ids >= 0) & (ids < len(table))
    return np.where(known, table[np.where(known, ids, 0)], default)


@dataclasses.dataclass
class SegmentCounts:
    """What reading a segment kept and dropped.

    The two keypoint-label counts cover the whole label files; the others grow as frames are read.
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


@dataclasses.dataclass(frozen=True)
class SegmentLabels:
    """All boxes of a segment sorted by timestamp, with their keypoints; M boxes.

    Attributes:
      timestamps: [M] int64; boxes: [M, 7] float64 (cx, cy, cz, l, w, h, heading);
      box_class: [M] int32; keypoints: [M, 14, 3] float64 (box centre where missing);
      visibility: [M, 14] int8; has_keypoints: [M] bool (the box has a `lidar_hkp` row).
      keypoint_objects_without_box: `lidar_hkp` rows dropped for want of a box in their frame.
      keypoint_labels_of_other_types: keypoint labels ignored because their type has no slot.
    """

    timestamps: np.ndarray
    boxes: np.ndarray
    box_class: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    has_keypoints: np.ndarray
    keypoint_objects_without_box: int
    keypoint_labels_of_other_types: int


def read_labels(box_path: Path, hkp_path: Path, segment: str) -> SegmentLabels:
    """Reads a segment's `lidar_box` and `lidar_hkp` files and joins them on (timestamp, object)."""
    boxes = files.read_component(box_path, "lidar_box", segment)
    timestamps = files.numbers(boxes, files.KEY_TIMESTAMP, np.int64, box_path)
    order = np.argsort(timestamps, kind="stable")
    timestamps = timestamps[order]
    object_ids = np.asarray(boxes.column(files.KEY_OBJECT).to_pylist(), object)[order]
    box_array = np.stack([files.numbers(boxes, c, np.float64, box_path)
                          for c in files.BOX_COLUMNS], -1).reshape(-1, 7)[order]
    box_types = files.numbers(boxes, files.BOX_TYPE, np.int64, box_path)[order]

    box_of_key = {}
    for i, key in enumerate(zip(timestamps.tolist(), object_ids)):
        if key in box_of_key:
            raise WaymoFileError(f"{box_path}: object {key[1]!r} has two boxes at timestamp "
                                 f"{key[0]}")
        box_of_key[key] = i

    hkp = files.read_component(hkp_path, "lidar_hkp", segment)
    hkp_keys = zip(files.numbers(hkp, files.KEY_TIMESTAMP, np.int64, hkp_path).tolist(),
                   hkp.column(files.KEY_OBJECT).to_pylist())
    box_of_row = np.array([box_of_key.get(key, -1) for key in hkp_keys], np.int64)
    matched = box_of_row[box_of_row >= 0]
    if len(np.unique(matched)) != len(matched):
        raise WaymoFileError(f"{hkp_path}: an object has two keypoint rows in one frame")

    list_columns = (files.HKP_TYPE, *files.HKP_LOCATION, files.HKP_OCCLUDED)
    lengths = [files.list_lengths(hkp, c, hkp_path) for c in list_columns]
    if any(not np.array_equal(lengths[0], n) for n in lengths[1:]):
        raise WaymoFileError(f"{hkp_path}: the keypoint list columns {list(list_columns)} differ "
                             "in length within a row")
    types = files.flat_list(hkp, files.HKP_TYPE, np.int64, hkp_path)
    location = np.stack([files.flat_list(hkp, c, np.float64, hkp_path)
                         for c in files.HKP_LOCATION], -1).reshape(-1, 3)
    # An unset proto bool reads as false, so a null occlusion flag means "not occluded".
    occluded = files.flat_list(hkp, files.HKP_OCCLUDED, bool, hkp_path, fill=False)
    label_box = np.repeat(box_of_row, lengths[0])
    slot = _lookup(SLOT_OF_WAYMO_TYPE, types, -1)
    keep = (slot >= 0) & (label_box >= 0)
    if len(np.unique(label_box[keep] * NUM_KEYPOINTS + slot[keep])) != int(keep.sum()):
        raise WaymoFileError(f"{hkp_path}: a keypoint type appears twice for one object")

    m = len(box_array)
    keypoints = np.repeat(box_array[:, None, :3], NUM_KEYPOINTS, axis=1)
    keypoints[label_box[keep], slot[keep]] = location[keep]
    visibility = np.zeros((m, NUM_KEYPOINTS), np.int8)
    visibility[label_box[keep], slot[keep]] = np.where(occluded[keep], VIS_OCCLUDED, VIS_VISIBLE)
    has_keypoints = np.zeros((m,), bool)
    has_keypoints[matched] = True
    return SegmentLabels(
        timestamps=timestamps, boxes=box_array,
        box_class=_lookup(CLASS_OF_BOX_TYPE, box_types, OTHER).astype(np.int32),
        keypoints=keypoints, visibility=visibility, has_keypoints=has_keypoints,
        keypoint_objects_without_box=int(np.sum(box_of_row < 0)),
        keypoint_labels_of_other_types=int(np.sum(slot < 0)))


@dataclasses.dataclass(frozen=True)
class LaserCalibration:
    """extrinsic: [4, 4] lidar -> vehicle; inclination min/max radians; values [H] or None."""

    extrinsic: np.ndarray
    inclination_min: float
    inclination_max: float
    inclination_values: np.ndarray | None


def read_calibration(path: Path, segment: str,
                     lasers: Sequence[int]) -> dict[int, LaserCalibration]:
    """The calibration of each of `lasers`, from a `lidar_calibration` file."""
    table = files.read_component(path, "lidar_calibration", segment)
    names = files.numbers(table, files.KEY_LASER, np.int64, path)
    calibration = {}
    for laser in lasers:
        rows = np.flatnonzero(names == laser)
        if len(rows) != 1:
            raise WaymoFileError(f"{path}: {len(rows)} calibration rows for laser {laser} "
                                 f"({LASER_NAMES[laser]}), expected 1; choose other lasers")
        row = table.slice(int(rows[0]), 1)
        extrinsic = row.column(files.CALIB_EXTRINSIC)[0].as_py()
        if extrinsic is None or len(extrinsic) != 16:
            raise WaymoFileError(f"{path}: {files.CALIB_EXTRINSIC!r} of laser {laser} must hold 16 "
                                 "numbers (a row-major 4x4 transform)")
        values = row.column(files.CALIB_INCLINATION_VALUES)[0].as_py()
        calibration[laser] = LaserCalibration(
            np.asarray(extrinsic, np.float64).reshape(4, 4),
            float(files.numbers(row, files.CALIB_INCLINATION_MIN, np.float64, path)[0]),
            float(files.numbers(row, files.CALIB_INCLINATION_MAX, np.float64, path)[0]),
            np.asarray(values, np.float64) if values else None)
    return calibration


class WaymoSegment:
    """One Waymo v2 segment: calibration and labels in memory, range images decoded per frame.

    Args:
      root, split, segment: the files are `{root}/{split}/{component}/{segment}.parquet`.
      lasers: Waymo laser names to decode (1 TOP, 2 FRONT, 3 SIDE_LEFT, 4 SIDE_RIGHT, 5 REAR).
      returns: range image returns to decode, (1,) or (1, 2).
    Attributes:
      timestamps: [F] int64 sorted timestamps of the frames in the `lidar` file.
      counts: `SegmentCounts`, accumulated over every `frames()` pass.
    """

    def __init__(self, root: str | Path, split: str, segment: str,
                 lasers: Sequence[int] = ALL_LASERS, returns: Sequence[int] = (1,)):
        self.segment = segment
        self.lasers = tuple(int(laser) for laser in lasers)
        self.returns = tuple(int(r) for r in returns)
        for name, chosen, allowed in (("lasers", self.lasers, LASER_NAMES),
                                      ("returns", self.returns, (1, 2))):
            if not chosen or len(set(chosen)) != len(chosen) or not set(chosen) <= set(allowed):
                raise ValueError(f"{name} {list(chosen)} must be distinct values of "
                                 f"{list(allowed)}")
        absent = missing_files(root, split, segment)
        if absent:
            raise WaymoFileError(f"segment {segment!r} lacks the files {[str(p) for p in absent]}; "
                                 f"download those components (all of {list(files.COMPONENTS)})")
        self.paths = {c: files.component_path(root, split, c, segment) for c in files.COMPONENTS}
        self._calibration = read_calibration(self.paths["lidar_calibration"], segment, self.lasers)
        self.labels = read_labels(self.paths["lidar_box"], self.paths["lidar_hkp"], segment)
        self.counts = SegmentCounts(
            keypoint_objects_without_box=self.labels.keypoint_objects_without_box,
            keypoint_labels_of_other_types=self.labels.keypoint_labels_of_other_types)
        self._index_lidar()

    def _index_lidar(self) -> None:
        """Finds the row of every chosen laser in every frame, reading the key columns only."""
        path = self.paths["lidar"]
        self._value_columns = [c for r in self.returns for c in files.range_image_columns(r)]
        key_columns = list(files.COMPONENT_COLUMNS["lidar"])
        self._lidar = files.open_parquet(path, "lidar", key_columns + self._value_columns)
        keys = self._lidar.read(columns=key_columns)
        files.check_segment_column(keys, path, self.segment)
        timestamps = files.numbers(keys, files.KEY_TIMESTAMP, np.int64, path)
        laser_names = files.numbers(keys, files.KEY_LASER, np.int64, path)
        metadata = self._lidar.metadata
        self._row_group_starts = np.cumsum(
            [0] + [metadata.row_group(i).num_rows for i in range(metadata.num_row_groups)])
        self.timestamps = np.unique(timestamps)

        rows_of_key = {}
        for row, key in enumerate(zip(timestamps.tolist(), laser_names.tolist())):
            rows_of_key.setdefault(key, []).append(row)
        self._rows_of_frame = {}
        for frame_ts in self.timestamps.tolist():
            for laser in self.lasers:
                found = rows_of_key.get((frame_ts, laser), [])
                if len(found) != 1:
                    raise WaymoFileError(f"{path}: {len(found)} rows for laser {laser} "
                                         f"({LASER_NAMES[laser]}) at timestamp {frame_ts}, "
                                         "expected 1; choose other lasers or download it again")
            self._rows_of_frame[frame_ts] = [rows_of_key[frame_ts, laser][0]
                                             for laser in self.lasers]

        orphans = np.setdiff1d(self.labels.timestamps, self.timestamps)
        if len(orphans):
            raise WaymoFileError(f"{self.paths['lidar_box']}: boxes at {len(orphans)} timestamps "
                                 f"that {path} lacks (first {int(orphans[0])}); the files come "
                                 "from different versions of the segment, download them again")

    @property
    def keypoint_timestamps(self) -> np.ndarray:
        """[F'] int64 sorted timestamps of the frames with at least one keypoint-labelled box."""
        return np.unique(self.labels.timestamps[self.labels.has_keypoints])

    def num_frames(self, keypoint_frames_only: bool = False) -> int:
        return len(self.keypoint_timestamps if keypoint_frames_only else self.timestamps)

    def frames(self, keypoint_frames_only: bool = False) -> Iterator[FrameRecord]:
        """Frame records in timestamp order with ids `"{segment}_{timestamp}"`.

        Points are the chosen lasers' returns, laser by laser, return 1 before return 2.
        """
        wanted = (self.keypoint_timestamps if keypoint_frames_only else self.timestamps).tolist()
        self.counts.frames_without_keypoints_skipped += len(self.timestamps) - len(wanted)
        # Each row group is read once and freed after the last frame that needs it.
        groups_of_frame = {ts: {self._row_group(row) for row in self._rows_of_frame[ts]}
                           for ts in wanted}
        frames_left = {}
        for groups in groups_of_frame.values():
            for group in groups:
                frames_left[group] = frames_left.get(group, 0) + 1
        cache = {}
        for frame_ts, groups in groups_of_frame.items():
            for group in groups - cache.keys():
                cache[group] = self._lidar.read_row_group(group, columns=self._value_columns)
            rows = zip(self.lasers, self._rows_of_frame[frame_ts])
            points = np.concatenate([self._decode(cache, frame_ts, laser, row, r)
                                     for laser, row in rows for r in self.returns])
            for group in groups:
                frames_left[group] -= 1
                if not frames_left[group]:
                    del cache[group]
            yield self._record(frame_ts, points)

    def _row_group(self, row: int) -> int:
        return int(np.searchsorted(self._row_group_starts, row, side="right") - 1)

    def _decode(self, cache: dict[int, pa.Table], frame_ts: int, laser: int, row: int,
                return_index: int) -> np.ndarray:
        """[N, 5] float32 points of one laser's return in one frame."""
        group = self._row_group(row)
        local = row - int(self._row_group_starts[group])
        values_column, shape_column = files.range_image_columns(return_index)
        values = cache[group].column(values_column)[local].values
        shape = cache[group].column(shape_column)[local].as_py()
        where = (f"{self.paths['lidar']}: laser {laser} ({LASER_NAMES[laser]}) at timestamp "
                 f"{frame_ts}")
        if values is None or shape is None:
            raise WaymoFileError(f"{where}: {values_column!r} or {shape_column!r} is null; decode "
                                 "return 1 only, or download the file again")
        if len(shape) != 3 or shape[2] < 3 or int(np.prod(shape)) != len(values):
            raise WaymoFileError(f"{where}: {len(values)} range image values do not fit the shape "
                                 f"{shape} (expected [H, W, >= 3])")
        image = np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(shape)
        calibration = self._calibration[laser]
        try:
            inclinations = beam_inclinations(shape[0], calibration.inclination_min,
                                             calibration.inclination_max,
                                             calibration.inclination_values)
        except ValueError as e:
            raise WaymoFileError(f"{self.paths['lidar_calibration']}: laser {laser}: {e}") from e
        return range_image_to_points(image, calibration.extrinsic, inclinations)

    def _record(self, frame_ts: int, points: np.ndarray) -> FrameRecord:
        labels = self.labels
        lo, hi = np.searchsorted(labels.timestamps, [frame_ts, frame_ts + 1])
        try:
            record = FrameRecord.create(
                f"{self.segment}_{frame_ts}", points, labels.boxes[lo:hi], labels.box_class[lo:hi],
                labels.keypoints[lo:hi], labels.visibility[lo:hi], labels.has_keypoints[lo:hi])
        except ValueError as e:
            raise WaymoFileError(f"{self.paths['lidar_box']}: {e}") from e
        self.counts.frames += 1
        self.counts.points += record.num_points
        self.counts.boxes += record.num_boxes
        self.counts.keypoint_boxes += int(record.has_keypoints.sum())
        return record
