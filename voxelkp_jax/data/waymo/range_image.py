"""Waymo range images to vehicle-frame points (docs/design.md, Data), vectorised NumPy.

A range image is `[H, W, C]` with channels (range, intensity, elongation, no-label-zone flag, ...).
Row `i` looks along the beam inclination `inclinations[i]` (row 0 is the highest beam), column `w`
along the sensor azimuth `(2 (W - w - 0.5) / W - 1) pi - yaw`, where `yaw = atan2(E[1, 0], E[0, 0])`
is the sensor's yaw in the vehicle frame; so column azimuths are fixed in the vehicle frame whatever
way the sensor faces. Pixels with range <= 0 hold no return. The no-label-zone flag is -1 outside
the zones Waymo left unlabelled (OpenPCDet, which VoxelKP builds on, drops the points inside them).

A range beyond `MAX_RANGE_M`, or a non-finite range, intensity, elongation or pixel pose, is an
error rather than a point to drop: no Waymo lidar reaches that far (the TOP lidar's ranges stop at
75 m), so such a value means the file is corrupt, and dropping it would hide that.
"""

from __future__ import annotations

import numpy as np

MAX_RANGE_M = 300.0
# Decoded points may lie a little farther from the vehicle origin than their range: the lidars sit
# metres from it, and the vehicle moves during a sweep. Farther than this, calibration or poses are
# corrupt.
MAX_POINT_DISTANCE_M = MAX_RANGE_M + 100.0


def beam_inclinations(height: int, inclination_min: float, inclination_max: float,
                      values=None) -> np.ndarray:
    """Inclination of every range-image row, row 0 the highest beam.

    Args:
      height: H, the number of rows.
      inclination_min, inclination_max: radians; used when `values` is None or empty, giving H
        uniform beams at the centres of H equal steps from min to max.
      values: [H] radians, lowest beam first (as Waymo stores them), or None.
    Returns:
      [H] float64 radians, highest first.
    """
    if values is not None and len(values) > 0:
        ascending = np.asarray(values, np.float64)
        if ascending.shape != (height,):
            raise ValueError(f"beam inclination values have shape {list(ascending.shape)}, but the "
                             f"range image has {height} rows; the calibration is not this lidar's")
    else:
        if not (np.isfinite(inclination_min) and np.isfinite(inclination_max)
                and inclination_min < inclination_max):
            raise ValueError(f"beam inclination min {inclination_min} and max "
                             f"{inclination_max} must be finite with min < max when no per-beam "
                             "values are given")
        steps = (np.arange(height, dtype=np.float64) + 0.5) / height
        ascending = inclination_min + steps * (inclination_max - inclination_min)
    return ascending[::-1].copy()


def rotate_by_euler(vectors: np.ndarray, roll: np.ndarray, pitch: np.ndarray,
                    yaw: np.ndarray) -> np.ndarray:
    """Rotates [N, 3] vectors by `Rz(yaw) @ Ry(pitch) @ Rx(roll)` (Waymo's pose convention).

    Angles are [N] radians. Applied axis by axis, which is cheaper than building N matrices.
    """
    x, y, z = np.moveaxis(np.asarray(vectors, np.float64), -1, 0)
    cos, sin = np.cos(roll), np.sin(roll)
    y, z = cos * y - sin * z, sin * y + cos * z
    cos, sin = np.cos(pitch), np.sin(pitch)
    x, z = cos * x + sin * z, cos * z - sin * x
    cos, sin = np.cos(yaw), np.sin(yaw)
    x, y = cos * x - sin * y, sin * x + cos * y
    return np.stack([x, y, z], axis=-1)


def pixels_with_return(range_image: np.ndarray, drop_no_label_zone: bool = False) -> np.ndarray:
    """[H, W] bool: range > 0 and, with `drop_no_label_zone`, no-label-zone flag (channel 3) -1."""
    keep = range_image[..., 0] > 0
    if drop_no_label_zone:
        if range_image.shape[-1] < 4:
            raise ValueError("the range image has no no-label-zone channel (channel 3) to drop by")
        keep &= range_image[..., 3] == -1
    return keep


def check_image(image: np.ndarray, name: str, channels: int | None = None,
                max_range: float | None = None) -> None:
    """Raises ValueError when the first `channels` (default all) of an [H, W, C] image hold a
    non-finite value, or, given `max_range`, channel 0 (the range) a value beyond it."""
    values = image[..., :channels]
    bad = ~np.isfinite(values).all(axis=-1)
    if max_range is not None:
        bad |= values[..., 0] > max_range
    if bad.any():
        row, col = (int(i[0]) for i in np.nonzero(bad))
        beyond = "" if max_range is None else f" or a range beyond {max_range:.0f} m"
        raise ValueError(f"{int(bad.sum())} pixels of the {name} hold a non-finite value{beyond} "
                         f"(first at row {row}, column {col}: {values[row, col].tolist()}); the "
                         "file is corrupt, download it again")


def range_image_to_points(range_image: np.ndarray, extrinsic: np.ndarray,
                          inclinations: np.ndarray, pixel_pose: np.ndarray | None = None,
                          frame_pose: np.ndarray | None = None,
                          drop_no_label_zone: bool = False) -> np.ndarray:
    """Decodes the returns of one range image into vehicle-frame points.

    Args:
      range_image: [H, W, C >= 3] float, channels (range m, intensity, elongation, ...).
      extrinsic: [4, 4] lidar-to-vehicle transform.
      inclinations: [H] radians, row 0 the highest beam (see `beam_inclinations`).
      pixel_pose: optional [H, W, 6] (roll, pitch, yaw, x, y, z), the vehicle's world pose when each
        pixel was measured (Waymo's `lidar_pose` of the TOP lidar).
      frame_pose: [4, 4] world-from-vehicle pose at the frame timestamp; needed with `pixel_pose`.
        With both, every point moves from the vehicle frame of its pixel's time to the vehicle frame
        of the frame timestamp (ego-motion correction during the sweep).
      drop_no_label_zone: also drop pixels inside no-label zones (see `pixels_with_return`).
    Returns:
      [N, 5] float32 (x, y, z, intensity, elongation) of the pixels with range > 0, in row-major
      pixel order.
    """
    range_image = np.asarray(range_image)
    extrinsic = np.asarray(extrinsic, np.float64)
    inclinations = np.asarray(inclinations, np.float64)
    if range_image.ndim != 3 or range_image.shape[2] < 3:
        raise ValueError(f"range image has shape {list(range_image.shape)}, expected "
                         "[H, W, C >= 3] with channels (range, intensity, elongation, ...)")
    height, width = range_image.shape[:2]
    if extrinsic.shape != (4, 4):
        raise ValueError(f"extrinsic has shape {list(extrinsic.shape)}, expected [4, 4]")
    if inclinations.shape != (height,):
        raise ValueError(f"inclinations have shape {list(inclinations.shape)}, expected [{height}]")
    if (pixel_pose is None) != (frame_pose is None):
        raise ValueError("ego-motion correction needs both pixel_pose and frame_pose")
    if pixel_pose is not None and np.shape(pixel_pose) != (height, width, 6):
        raise ValueError(f"pixel pose has shape {list(np.shape(pixel_pose))}, expected "
                         f"[{height}, {width}, 6] like the range image")
    if frame_pose is not None and np.shape(frame_pose) != (4, 4):
        raise ValueError(f"frame pose has shape {list(np.shape(frame_pose))}, expected [4, 4]")

    check_image(range_image, "range image", channels=3, max_range=MAX_RANGE_M)
    if pixel_pose is not None:
        check_image(np.asarray(pixel_pose), "pixel pose")

    yaw = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    azimuth = (2.0 * (width - np.arange(width, dtype=np.float64) - 0.5) / width - 1.0) * np.pi - yaw
    has_return = pixels_with_return(range_image, drop_no_label_zone)
    rows, cols = np.nonzero(has_return)
    pixels = range_image[has_return]
    distance = pixels[:, 0].astype(np.float64)
    horizontal = np.cos(inclinations)[rows] * distance
    sensor = np.stack([np.cos(azimuth)[cols] * horizontal, np.sin(azimuth)[cols] * horizontal,
                       np.sin(inclinations)[rows] * distance], axis=-1)
    vehicle = sensor @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    if pixel_pose is not None:
        pose = np.asarray(pixel_pose, np.float64)[has_return]
        world = rotate_by_euler(vehicle, pose[:, 0], pose[:, 1], pose[:, 2]) + pose[:, 3:6]
        vehicle_from_world = np.linalg.inv(np.asarray(frame_pose, np.float64))
        vehicle = world @ vehicle_from_world[:3, :3].T + vehicle_from_world[:3, 3]
    points = np.empty((len(rows), 5), np.float32)
    points[:, :3] = vehicle
    points[:, 3:] = pixels[:, 1:3]
    return points
