"""Waymo Open Dataset v2 (Parquet) to frame records, with pyarrow only (docs/design.md, Data).

A `WaymoSegment` reads a segment's `lidar_calibration`, `lidar_box` and `lidar_hkp` files whole
(they are small) and only the key columns of its `lidar` file; `frames()` then decodes the range
images frame by frame in timestamp order (`RangeImageRows`). With `ego_motion_correction`, the TOP
lidar's points are also corrected with its per-pixel poses (`lidar_pose`, `vehicle_pose`).

Boxes and keypoints are joined on (`key.frame_timestamp_micros`, `key.laser_object_id`).
Keypoints of an object without a box in that frame are dropped and counted, keypoint types outside
the 14 slots are ignored and counted (`SegmentCounts`); anything else that does not fit (missing
files or columns, duplicate labels, labels of frames the lidar file lacks, pages failing their
checksum or not decoding, ranges beyond `MAX_RANGE_M` or non-finite values, points decoding far
beyond it) is a `WaymoFileError` naming the file, whose name is the segment's.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from voxelkp_jax.data.frame import HUMAN, OTHER, SIGN, VEHICLE, FrameRecord
from voxelkp_jax.data.waymo import files
from voxelkp_jax.data.waymo.files import WaymoFileError, list_segments, missing_files
from voxelkp_jax.data.waymo.range_image import (
    MAX_POINT_DISTANCE_M,
    beam_inclinations,
    pixels_with_return,
    range_image_to_points,
)
from voxelkp_jax.data.waymo.range_rows import RangeImageRows
from voxelkp_jax.keypoints import (
    NUM_KEYPOINTS,
    SLOT_OF_WAYMO_TYPE,
    VIS_OCCLUDED,
    VIS_VISIBLE,
    WAYMO_TYPE_IDS,
)

__all__ = ["ALL_LASERS", "LASER_NAMES", "RETURNS", "TOP", "SegmentCounts", "SegmentLabels",
           "WaymoFileError", "WaymoSegment", "list_segments", "missing_files", "read_calibration",
           "read_labels", "read_vehicle_poses"]

LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
ALL_LASERS = tuple(LASER_NAMES)
TOP = 1
RETURNS = (1, 2)  # the first and second return of each range image

# Waymo `Label.Type`: 1 vehicle, 2 pedestrian, 3 sign, 4 cyclist; 0 (unknown) and others are OTHER.
CLASS_OF_BOX_TYPE = {1: VEHICLE, 2: HUMAN, 3: SIGN, 4: HUMAN}


def _lookup(mapping: dict[int, int], ids: np.ndarray, default: int) -> np.ndarray:
    """`mapping[id]` for every id, `default` for ids the mapping lacks."""
    table = np.full(max(mapping) + 1, default, np.int64)
    table[list(mapping)] = list(mapping.values())
    known = (ids >= 0) & (ids < len(table))
    return np.where(known, table[np.where(known, ids, 0)], default)


def _repeated(values: np.ndarray) -> int | None:
    """The smallest value that occurs more than once, or None."""
    unique, counts = np.unique(values, return_counts=True)
    return int(unique[counts > 1][0]) if np.any(counts > 1) else None


@dataclasses.dataclass
class SegmentCounts:
    """What reading a segment kept and dropped.

    The two keypoint-label counts cover the whole label files; the others grow as frames are read.
    """

    frames: int = 0
    frames_without_keypoints_skipped: int = 0
    points: int = 0
    no_label_zone_points_dropped: int = 0
    boxes: int = 0
    keypoint_boxes: int = 0
    keypoint_objects_without_box: int = 0
    keypoint_labels_of_other_types: int = 0

    def __iadd__(self, other: SegmentCounts) -> SegmentCounts:
        for field in dataclasses.fields(self):
            setattr(self, field.name, getattr(self, field.name) + getattr(other, field.name))
        return self


@dataclasses.dataclass(frozen=True)
class SegmentLabels:
    """All boxes of a segment sorted by timestamp, with their keypoints; M boxes.

    Attributes:
      timestamps: [M] int64; boxes: [M, 7] float64 (cx, cy, cz, l, w, h, heading);
      box_class: [M] int32; keypoints: [M, 14, 3] float64 (box centre where missing);
      visibility: [M, 14] int8; has_keypoints: [M] bool (the box's `lidar_hkp` row holds at least
      one of the 14 types; a row of other types only is no keypoint label).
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
    for i, key in enumerate(zip(timestamps.tolist(), object_ids, strict=True)):
        if key in box_of_key:
            raise WaymoFileError(f"{box_path}: object {key[1]!r} has two boxes at timestamp "
                                 f"{key[0]}")
        box_of_key[key] = i

    hkp = files.read_component(hkp_path, "lidar_hkp", segment)
    hkp_keys = zip(files.numbers(hkp, files.KEY_TIMESTAMP, np.int64, hkp_path).tolist(),
                   hkp.column(files.KEY_OBJECT).to_pylist(), strict=True)
    box_of_row = np.array([box_of_key.get(key, -1) for key in hkp_keys], np.int64)
    matched = box_of_row[box_of_row >= 0]
    twice = _repeated(matched)
    if twice is not None:
        raise WaymoFileError(f"{hkp_path}: object {object_ids[twice]!r} has two keypoint rows at "
                             f"timestamp {timestamps[twice]}")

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
    twice = _repeated(label_box[keep] * NUM_KEYPOINTS + slot[keep])
    if twice is not None:
        box, type_id = twice // NUM_KEYPOINTS, WAYMO_TYPE_IDS[twice % NUM_KEYPOINTS]
        raise WaymoFileError(f"{hkp_path}: keypoint type {type_id} appears twice for object "
                             f"{object_ids[box]!r} at timestamp {timestamps[box]}")

    m = len(box_array)
    keypoints = np.repeat(box_array[:, None, :3], NUM_KEYPOINTS, axis=1)
    keypoints[label_box[keep], slot[keep]] = location[keep]
    visibility = np.zeros((m, NUM_KEYPOINTS), np.int8)
    visibility[label_box[keep], slot[keep]] = np.where(occluded[keep], VIS_OCCLUDED, VIS_VISIBLE)
    has_keypoints = np.zeros((m,), bool)
    has_keypoints[label_box[keep]] = True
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


def read_vehicle_poses(path: Path, segment: str) -> dict[int, np.ndarray]:
    """timestamp -> [4, 4] world-from-vehicle pose, from a `vehicle_pose` file."""
    table = files.read_component(path, "vehicle_pose", segment)
    timestamps = files.numbers(table, files.KEY_TIMESTAMP, np.int64, path)
    lengths = files.list_lengths(table, files.VEHICLE_POSE, path)
    if np.any(lengths != 16):
        raise WaymoFileError(f"{path}: {files.VEHICLE_POSE!r} must hold 16 numbers per row (a "
                             "row-major 4x4 transform)")
    poses = files.flat_list(table, files.VEHICLE_POSE, np.float64, path).reshape(-1, 4, 4)
    return dict(zip(timestamps.tolist(), poses, strict=True))


class WaymoSegment:
    """One Waymo v2 segment: calibration and labels in memory, range images decoded per frame.

    Args:
      root, split, segment: the files are `{root}/{split}/{component}/{segment}.parquet`.
      lasers: Waymo laser names to decode (1 TOP, 2 FRONT, 3 SIDE_LEFT, 4 SIDE_RIGHT, 5 REAR).
      returns: range image returns to decode, (1,) or (1, 2).
      ego_motion_correction: move the TOP lidar's points to the vehicle frame of the frame timestamp
        with its per-pixel poses, as Waymo's own decoder does; needs the `lidar_pose` and
        `vehicle_pose` components too. The other lasers have no per-pixel poses.
      drop_no_label_zone: drop (and count) the points inside Waymo's no-label zones, as
        OpenPCDet does by default.
    Attributes:
      timestamps: [F] int64 sorted timestamps of the frames in the `lidar` file.
      labels: `SegmentLabels` of the whole segment.
      counts: `SegmentCounts`, accumulated over every `frames()` pass.

    Holds the `lidar` (and `lidar_pose`) file open until `close()`; usable as a context manager.
    """

    def __init__(self, root: str | Path, split: str, segment: str,
                 lasers: Sequence[int] = ALL_LASERS, returns: Sequence[int] = (1,),
                 ego_motion_correction: bool = False, drop_no_label_zone: bool = False):
        self.segment = segment
        self.drop_no_label_zone = bool(drop_no_label_zone)
        self.lasers = tuple(int(laser) for laser in lasers)
        self.returns = tuple(int(r) for r in returns)
        for name, chosen, allowed in (("lasers", self.lasers, LASER_NAMES),
                                      ("returns", self.returns, RETURNS)):
            if not chosen or len(set(chosen)) != len(chosen) or not set(chosen) <= set(allowed):
                raise ValueError(f"{name} {list(chosen)} must be distinct values of "
                                 f"{list(allowed)}")
        self.ego_motion_correction = bool(ego_motion_correction) and TOP in self.lasers
        components = files.COMPONENTS + (
            files.EGO_MOTION_COMPONENTS if self.ego_motion_correction else ())
        absent = missing_files(root, split, segment, components)
        if absent:
            raise WaymoFileError(f"segment {segment!r} lacks the files {[str(p) for p in absent]}; "
                                 f"download those components (all of {list(components)})")
        self.paths = {c: files.component_path(root, split, c, segment) for c in components}
        self._calibration = read_calibration(self.paths["lidar_calibration"], segment, self.lasers)
        self.labels = read_labels(self.paths["lidar_box"], self.paths["lidar_hkp"], segment)
        self.counts = SegmentCounts(
            keypoint_objects_without_box=self.labels.keypoint_objects_without_box,
            keypoint_labels_of_other_types=self.labels.keypoint_labels_of_other_types)
        self._lidar = RangeImageRows(self.paths["lidar"], "lidar", segment, self.lasers,
                                     self.returns)
        self.timestamps = self._lidar.timestamps
        orphans = np.setdiff1d(self.labels.timestamps, self.timestamps)
        if len(orphans):
            raise WaymoFileError(f"{self.paths['lidar_box']}: boxes at {len(orphans)} timestamps "
                                 f"that {self.paths['lidar']} lacks (first {int(orphans[0])}); the "
                                 "files come from different versions of the segment, download "
                                 "them again")
        if self.ego_motion_correction:
            self._pixel_poses = RangeImageRows(self.paths["lidar_pose"], "lidar_pose", segment,
                                               (TOP,), (1,))
            self._frame_poses = read_vehicle_poses(self.paths["vehicle_pose"], segment)
            absent = sorted(set(self.timestamps.tolist()) - self._frame_poses.keys())
            if absent:
                raise WaymoFileError(f"{self.paths['vehicle_pose']}: no pose at {len(absent)} "
                                     f"lidar timestamps (first {absent[0]}); download it again")

    def close(self) -> None:
        self._lidar.close()
        if self.ego_motion_correction:
            self._pixel_poses.close()

    def __enter__(self) -> WaymoSegment:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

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
        pixel_poses = (self._pixel_poses.images(wanted) if self.ego_motion_correction
                       else itertools.repeat({}, len(wanted)))
        per_frame = zip(wanted, self._lidar.images(wanted), pixel_poses, strict=True)
        for frame_ts, images, poses in per_frame:
            points = np.concatenate([
                self._decode(frame_ts, laser, images[laser, r], poses.get((laser, 1)))
                for laser in self.lasers for r in self.returns])
            yield self._record(frame_ts, points)

    def _decode(self, frame_ts: int, laser: int, image: np.ndarray,
                pixel_pose: np.ndarray | None) -> np.ndarray:
        """[N, 5] float32 points of one range image of `laser`."""
        calibration = self._calibration[laser]
        try:
            inclinations = beam_inclinations(image.shape[0], calibration.inclination_min,
                                             calibration.inclination_max,
                                             calibration.inclination_values)
        except ValueError as e:
            raise WaymoFileError(f"{self.paths['lidar_calibration']}: laser {laser}: {e}") from e
        frame_pose = None if pixel_pose is None else self._frame_poses[frame_ts]
        try:
            points = range_image_to_points(image, calibration.extrinsic, inclinations, pixel_pose,
                                           frame_pose, self.drop_no_label_zone)
        except ValueError as e:
            raise WaymoFileError(f"{self.paths['lidar']}: laser {laser} at timestamp {frame_ts}: "
                                 f"{e}") from e
        distance = np.linalg.norm(points[:, :3], axis=-1)
        if np.any(distance > MAX_POINT_DISTANCE_M):
            suspects = [self.paths["lidar_calibration"]]
            if pixel_pose is not None:
                suspects += [self.paths["lidar_pose"], self.paths["vehicle_pose"]]
            raise WaymoFileError(f"{self.paths['lidar']}: laser {laser} at timestamp {frame_ts}: a "
                                 f"point decodes to {distance.max():.3g} m from the vehicle, "
                                 f"beyond {MAX_POINT_DISTANCE_M:.0f} m, from ranges within bounds; "
                                 f"{' or '.join(map(str, suspects))} is corrupt, download it again")
        self.counts.no_label_zone_points_dropped += (
            int(np.count_nonzero(pixels_with_return(image))) - len(points))
        return points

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
