"""Waymo Open Dataset v2 (Parquet) to frame records, with pyarrow only (docs/design.md, Data).

`files`: the layout and the official column names; `range_image`: range images to vehicle-frame
points; `range_rows`: the large `lidar` files read frame by frame; `reader`: `WaymoSegment`, which
joins boxes, keypoints and points into frame records.
"""

from voxelkp_jax.data.waymo.files import (
    COMPONENTS,
    EGO_MOTION_COMPONENTS,
    WaymoFileError,
    list_segments,
    missing_files,
)
from voxelkp_jax.data.waymo.range_image import beam_inclinations, range_image_to_points
from voxelkp_jax.data.waymo.reader import (
    ALL_LASERS,
    LASER_NAMES,
    RETURNS,
    TOP,
    SegmentCounts,
    WaymoSegment,
)

__all__ = ["ALL_LASERS", "COMPONENTS", "EGO_MOTION_COMPONENTS", "LASER_NAMES", "RETURNS", "TOP",
           "SegmentCounts", "WaymoFileError", "WaymoSegment", "beam_inclinations",
           "list_segments", "missing_files", "range_image_to_points"]
