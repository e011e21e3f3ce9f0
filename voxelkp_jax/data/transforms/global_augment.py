"""Whole-scene augmentations: mirror, rotation about the sensor's z axis, scaling
(docs/design.md, Data).

Each moves points, boxes and keypoints together, so every keypoint keeps its place in its box's
frame (scaled by the factor for scaling). A mirror is the one exception, and on purpose: a mirrored
person is a left-right mirror image, so the keypoint that was their left shoulder now sits where a
right shoulder sits. Mirrors therefore swap each left/right keypoint pair
(`keypoints.LEFT_RIGHT_PAIRS`), keypoints and visibility together; without the swap the network
would learn skeletons with crossed sides.
"""

from __future__ import annotations

import numpy as np

from voxelkp_jax.boxes import rotate_z, wrap_angle
from voxelkp_jax.data.frame import FrameRecord
from voxelkp_jax.keypoints import LEFT_RIGHT_PAIRS, NUM_KEYPOINTS


def _mirror_slots() -> np.ndarray:
    slots = np.arange(NUM_KEYPOINTS)
    for left, right in LEFT_RIGHT_PAIRS:
        slots[left], slots[right] = right, left
    return slots


MIRROR_SLOTS = _mirror_slots()


def mirror(frame: FrameRecord, axis: int) -> FrameRecord:
    """Mirrors the scene by negating coordinate `axis` (0: x, 1: y); swaps left/right keypoints.

    Negating y (OpenPCDet's "flip along x") maps heading h to -h; negating x maps it to pi - h.
    """
    if axis not in (0, 1):
        raise ValueError(f"mirror axis must be 0 (negate x) or 1 (negate y), got {axis}")
    sign = np.ones(3, np.float32)
    sign[axis] = -1
    boxes = frame.boxes.copy()
    boxes[:, :3] *= sign
    boxes[:, 6] = wrap_angle(np.pi * (axis == 0) - boxes[:, 6])
    points = frame.points.copy()
    points[:, :3] *= sign
    return frame.replace(points=points, boxes=boxes,
                         keypoints=frame.keypoints[:, MIRROR_SLOTS] * sign,
                         visibility=frame.visibility[:, MIRROR_SLOTS])


def rotate(frame: FrameRecord, angle: float) -> FrameRecord:
    """Rotates the scene counter-clockwise by `angle` radians about the vehicle z axis."""
    boxes = frame.boxes.copy()
    boxes[:, :3] = rotate_z(boxes[:, :3], angle)
    boxes[:, 6] = wrap_angle(boxes[:, 6] + angle)
    points = frame.points.copy()
    points[:, :3] = rotate_z(points[:, :3], angle)
    return frame.replace(points=points, boxes=boxes,
                         keypoints=rotate_z(frame.keypoints, angle).astype(np.float32))


def scale(frame: FrameRecord, factor: float) -> FrameRecord:
    """Scales the scene about the vehicle origin by `factor` (> 0); box sizes scale too."""
    if not factor > 0:
        raise ValueError(f"scale factor must be positive, got {factor}")
    boxes = frame.boxes.copy()
    boxes[:, :6] *= factor
    points = frame.points.copy()
    points[:, :3] *= factor
    return frame.replace(points=points, boxes=boxes,
                         keypoints=(frame.keypoints * factor).astype(np.float32))


def random_mirror(frame: FrameRecord, rng: np.random.Generator, *, prob_x: float = 0.5,
                  prob_y: float = 0.5) -> FrameRecord:
    """Negates x with probability `prob_x`, then y with probability `prob_y`."""
    flip_x, flip_y = rng.random(2) < (prob_x, prob_y)
    if flip_x:
        frame = mirror(frame, 0)
    if flip_y:
        frame = mirror(frame, 1)
    return frame


def random_rotation(frame: FrameRecord, rng: np.random.Generator, *,
                    max_angle: float = np.pi / 4) -> FrameRecord:
    """Rotates by an angle drawn from U[-max_angle, max_angle]."""
    return rotate(frame, rng.uniform(-max_angle, max_angle))


def random_scaling(frame: FrameRecord, rng: np.random.Generator, *, low: float = 0.95,
                   high: float = 1.05) -> FrameRecord:
    """Scales by a factor drawn from U[low, high]."""
    return scale(frame, rng.uniform(low, high))
