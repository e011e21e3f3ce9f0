"""Box geometry, one home for data, training, decoding and drawing.

A box is `(cx, cy, cz, l, w, h, heading)` in metres and radians, vehicle frame; `heading` rotates
+x onto the box's forward direction.

- `frames`, `membership`: NumPy, on the host (data pipeline, drawing, metrics): BEV corners,
  box-frame transforms, points in boxes, BEV overlap tests.
- `intersection`, `iou`, `nms`: JAX (losses, decoding): rotated BEV intersection, 3D IoU, DIoU,
  the BEV IoU matrix, rotated NMS.

The JAX names load on first use, so that the NumPy-only metrics can import this package without
importing JAX.
"""

import importlib

from voxelkp_jax.boxes.frames import bev_corners, box_to_world, rotate_z, world_to_box, wrap_angle
from voxelkp_jax.boxes.membership import bev_overlap, first_box_of_point, points_in_boxes

_JAX_NAMES = {
    "bev_intersection_area": "intersection",
    "iou3d": "iou",
    "distance_iou": "iou",
    "axis_aligned_distance_iou": "iou",
    "iou_bev_matrix": "iou",
    "rotated_nms": "nms",
}

__all__ = ["axis_aligned_distance_iou", "bev_corners", "bev_intersection_area", "bev_overlap",
           "box_to_world", "distance_iou", "first_box_of_point", "iou3d", "iou_bev_matrix",
           "points_in_boxes", "rotate_z", "rotated_nms", "world_to_box", "wrap_angle"]


def __getattr__(name: str):
    if name not in _JAX_NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_JAX_NAMES[name]}"), name)
