"""Waymo range images to vehicle-frame points (SPEC section 8), vectorised NumPy.

A range image is `[H, W, C]` with channels (range, intensity, elongation, no-label-zone flag, ...).
Row `i` looks along the beam inclination `inclinations[i]` (row 0 is the highest beam), column `w`
along the sensor azimuth `(2 (W - w - 0.5) / W - 1) pi - yaw`, where `yaw = atan2(E[1, 0], E[0, 0])`
is the sensor's yaw in the vehicle frame; so column azimuths are fixed in the vehicle frame whatever
way the sensor faces. Pixels with range <= 0 hold no return.
"""

from __future__ import annotations

import numpy as np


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


def range_image_to_points(range_image: np.ndarray, extrinsic: np.ndarray,
                          inclinations: np.ndarray) -> np.ndarray:
    """Decodes the returns of one range image into vehicle-frame points.

    Args:
      range_image: [H, W, C >= 3] float, channels (range m, intensity, elongation, ...).
      extrinsic: [4, 4] lidar-to-vehicle transform.
      inclinations: [H] radians, row 0 the highest beam (see `beam_inclinations`).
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

    yaw = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    azimuth = (2.0 * (width - np.arange(width, dtype=np.float64) - 0.5) / width - 1.0) * np.pi - yaw
    rows, cols = np.nonzero(range_image[..., 0] > 0)
    distance = range_image[rows, cols, 0].astype(np.float64)
    horizontal = np.cos(inclinations)[rows] * distance
    sensor = np.stack([np.cos(azimuth)[cols] * horizontal, np.sin(azimuth)[cols] * horizontal,
                       np.sin(inclinations)[rows] * distance], axis=-1)
    vehicle = sensor @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    features = range_image[rows, cols, 1:3].astype(np.float64)
    return np.concatenate([vehicle, features], axis=-1).astype(np.float32)
