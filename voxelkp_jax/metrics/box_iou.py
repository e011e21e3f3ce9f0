"""Exact IoU of rotated 3D boxes: the BEV rectangles are clipped against each other (convex
polygons, Sutherland-Hodgman), the overlap area times the z overlap is the intersection volume.

Boxes are `(cx, cy, cz, l, w, h, heading)`, heading rotating +x onto the box's forward direction.
IoU does not depend on the heading sign convention as long as both boxes use the same one.

Training and decoding use the JAX IoU of `voxelkp_jax.boxes` (float32, fixed shapes, gradients);
this float64 NumPy copy is the metrics' own, exact and independent of it, and it is what the JAX one
is tested against.
"""

import numpy as np

from voxelkp_jax.boxes.frames import bev_corners


def _clip_polygon(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """The part of convex polygon `subject [S, 2]` inside the convex counter-clockwise polygon
    `clip [C, 2]`."""
    output = subject
    for a, b in zip(clip, np.roll(clip, -1, axis=0), strict=True):
        if len(output) == 0:
            break
        edge = b - a
        # Positive cross product: left of the edge, i.e. inside a counter-clockwise polygon.
        side = edge[0] * (output[:, 1] - a[1]) - edge[1] * (output[:, 0] - a[0])
        kept = []
        for i in range(len(output)):
            j = (i + 1) % len(output)
            if side[i] >= 0:
                kept.append(output[i])
            if (side[i] >= 0) != (side[j] >= 0):
                t = side[i] / (side[i] - side[j])
                kept.append(output[i] + t * (output[j] - output[i]))
        output = np.array(kept).reshape(-1, 2)
    return output


def polygon_area(polygon: np.ndarray) -> float:
    """Shoelace area of a simple polygon `[V, 2]` (0 for fewer than 3 vertices)."""
    if len(polygon) < 3:
        return 0.0
    x, y = polygon[:, 0], polygon[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def intersection_volume(box_a, box_b) -> float:
    """Volume shared by two rotated boxes `[7]`."""
    box_a, box_b = np.asarray(box_a, np.float64), np.asarray(box_b, np.float64)
    z_overlap = (min(box_a[2] + box_a[5] / 2, box_b[2] + box_b[5] / 2)
                 - max(box_a[2] - box_a[5] / 2, box_b[2] - box_b[5] / 2))
    if z_overlap <= 0:
        return 0.0
    return polygon_area(_clip_polygon(bev_corners(box_a), bev_corners(box_b))) * z_overlap


def _check_boxes(name: str, boxes) -> np.ndarray:
    boxes = np.asarray(boxes, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name} must be [N, 7] (cx, cy, cz, l, w, h, heading), "
                         f"got {list(boxes.shape)}")
    if not np.isfinite(boxes).all() or np.any(boxes[:, 3:6] <= 0):
        raise ValueError(f"{name} must be finite with positive sizes")
    return boxes


def iou_3d_matrix(boxes_a, boxes_b) -> np.ndarray:
    """Pairwise 3D IoU of rotated boxes: [A, 7] x [B, 7] -> [A, B] float64.

    Only pairs whose BEV circumscribed circles overlap are clipped; the rest are 0 without work.
    """
    boxes_a, boxes_b = _check_boxes("boxes_a", boxes_a), _check_boxes("boxes_b", boxes_b)
    volume_a = np.prod(boxes_a[:, 3:6], axis=1)
    volume_b = np.prod(boxes_b[:, 3:6], axis=1)
    radius_a = np.hypot(boxes_a[:, 3], boxes_a[:, 4]) / 2
    radius_b = np.hypot(boxes_b[:, 3], boxes_b[:, 4]) / 2
    centre_distance = np.linalg.norm(boxes_a[:, None, :2] - boxes_b[None, :, :2], axis=-1)
    iou = np.zeros((len(boxes_a), len(boxes_b)))
    near = np.nonzero(centre_distance < radius_a[:, None] + radius_b[None, :])
    for i, j in zip(*near, strict=True):
        inter = intersection_volume(boxes_a[i], boxes_b[j])
        iou[i, j] = inter / (volume_a[i] + volume_b[j] - inter)
    return iou
