"""Box-frame geometry on the host (NumPy): BEV corners, box-local coordinates.

A box is `(cx, cy, cz, l, w, h, heading)`; `heading` rotates +x onto the box's forward direction.
Its frame has the origin at the box centre, +u along the heading (length), +v to the box's left
(width), +w up (height). Every function broadcasts, so the same code maps a frame's points into all
its boxes (`xyz[:, None]` against `boxes[None]`) and each box's keypoints into their own box
(`keypoints` against `boxes[:, None]`).
"""

from __future__ import annotations

import numpy as np

# Corner signs of the BEV rectangle in the box frame, counter-clockwise from front-left.
_CORNER_SIGNS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)


def bev_corners(boxes) -> np.ndarray:
    """The bird's-eye-view corners of `boxes` [..., 7], counter-clockwise from front-left:
    [..., 4, 2] float64."""
    boxes = np.asarray(boxes, np.float64)
    local = _CORNER_SIGNS * boxes[..., None, 3:5] / 2                       # [..., 4, 2]
    cos, sin = np.cos(boxes[..., 6])[..., None], np.sin(boxes[..., 6])[..., None]
    x = local[..., 0] * cos - local[..., 1] * sin + boxes[..., None, 0]
    y = local[..., 0] * sin + local[..., 1] * cos + boxes[..., None, 1]
    return np.stack([x, y], axis=-1)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def rotate_z(xyz: np.ndarray, angle) -> np.ndarray:
    """Rotates `xyz` [..., 3] counter-clockwise about the z axis by `angle` (broadcast to [...])."""
    cos, sin = np.cos(angle), np.sin(angle)
    x, y = xyz[..., 0], xyz[..., 1]
    return np.stack([cos * x - sin * y, sin * x + cos * y, xyz[..., 2]], axis=-1)


def world_to_box(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Coordinates of `xyz` [..., 3] in the frames of `boxes` [..., 7] -> [..., 3] float64."""
    boxes = np.asarray(boxes, np.float64)
    return rotate_z(np.asarray(xyz, np.float64) - boxes[..., :3], -boxes[..., 6])


def box_to_world(local: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Inverse of `world_to_box`: box-frame `local` [..., 3] -> vehicle frame [..., 3] float64."""
    boxes = np.asarray(boxes, np.float64)
    return rotate_z(np.asarray(local, np.float64), boxes[..., 6]) + boxes[..., :3]
