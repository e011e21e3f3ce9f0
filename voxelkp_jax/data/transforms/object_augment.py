"""Per-object augmentations, applied to every box about its own centre (docs/design.md, Data).

Each object owns the points inside its box; a point inside two overlapping boxes belongs to the
first (`boxes.first_box_of_point`), so no point moves twice. Points outside every box never
move. Rotation and scaling carry the object's keypoints with it, so keypoints keep their box-frame
position (times the factor). Dropout, inter-object noise and jitter change only points; the keypoint
labels stay as they are (a dropped point does not change where the joint is).
"""

from __future__ import annotations

import numpy as np

from voxelkp_jax.boxes import box_to_world, first_box_of_point, world_to_box, wrap_angle
from voxelkp_jax.data.frame import FrameRecord

# Frustum-dropout directions as (box-frame axis, side): top, bottom, left, right.
_DROPOUT_AXIS = np.array([2, 2, 1, 1])
_DROPOUT_SIDE = np.array([1, -1, 1, -1])


def transform_objects(frame: FrameRecord, angles, factors) -> FrameRecord:
    """Rotates box j by `angles[j]` and scales it by `factors[j]` about its centre, with its points
    and keypoints.

    Args:
      frame: the scene.
      angles: [M] radians (or a scalar for all boxes), counter-clockwise about z.
      factors: [M] positive scale factors (or a scalar).
    """
    m = frame.num_boxes
    angles = np.broadcast_to(np.asarray(angles, np.float64), (m,))
    factors = np.broadcast_to(np.asarray(factors, np.float64), (m,))
    if not np.all(factors > 0):
        raise ValueError(f"object scale factors must be positive, got {factors}")
    boxes = frame.boxes
    new_boxes = boxes.copy()
    new_boxes[:, 3:6] *= factors[:, None]
    new_boxes[:, 6] = wrap_angle(boxes[:, 6] + angles)

    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    moved = owner >= 0
    local = world_to_box(frame.points[moved, :3], boxes[owner[moved]])
    points = frame.points.copy()
    points[moved, :3] = box_to_world(local * factors[owner[moved], None], new_boxes[owner[moved]])
    keypoint_local = world_to_box(frame.keypoints, boxes[:, None])
    keypoints = box_to_world(keypoint_local * factors[:, None, None], new_boxes[:, None])
    return frame.replace(points=points, boxes=new_boxes.astype(np.float32),
                         keypoints=keypoints.astype(np.float32))


def random_object_rotation(frame: FrameRecord, rng: np.random.Generator, *,
                           max_angle: float = np.pi / 20) -> FrameRecord:
    """Rotates every object by its own angle from U[-max_angle, max_angle]."""
    return transform_objects(frame, rng.uniform(-max_angle, max_angle, frame.num_boxes), 1.0)


def random_object_scaling(frame: FrameRecord, rng: np.random.Generator, *, low: float = 0.95,
                          high: float = 1.05) -> FrameRecord:
    """Scales every object by its own factor from U[low, high]."""
    return transform_objects(frame, 0.0, rng.uniform(low, high, frame.num_boxes))


def frustum_dropout(frame: FrameRecord, rng: np.random.Generator, *, prob: float = 0.05,
                    max_fraction: float = 0.2) -> FrameRecord:
    """Cuts slices off objects: per object and per direction (top, bottom, left, right), with
    probability `prob`, drops the object's points beyond a cut placed U[0, max_fraction] of the
    box's extent in from that face (box frame: top/bottom along height, left/right along width).
    """
    m = frame.num_boxes
    apply = rng.random((m, 4)) < prob
    fraction = rng.uniform(0.0, max_fraction, (m, 4))
    if not apply.any():
        return frame
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    in_box = np.flatnonzero(owner >= 0)
    own = owner[in_box]
    local = world_to_box(frame.points[in_box, :3], frame.boxes[own])
    extent = frame.boxes[own][:, 3:6][:, _DROPOUT_AXIS]
    beyond = _DROPOUT_SIDE * local[:, _DROPOUT_AXIS] > extent * (0.5 - fraction[own])
    keep = np.ones(frame.num_points, bool)
    keep[in_box[np.any(beyond & apply[own], axis=1)]] = False
    return frame.replace(points=frame.points[keep])


def inter_object_noise(frame: FrameRecord, rng: np.random.Generator, *, prob: float = 0.3,
                       fraction: float = 0.1) -> FrameRecord:
    """Confuses objects with each other: each object, with probability `prob`, receives copies of
    `fraction` of another random object's points, placed at the same size-normalised box-frame
    position inside its own box. Needs at least two objects; the source points stay where they are.
    """
    m = frame.num_boxes
    if m < 2:
        return frame
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    boxes = frame.boxes
    copies = []
    for target in np.flatnonzero(rng.random(m) < prob):
        source = rng.integers(m - 1)
        source += source >= target
        chosen = _choose_fraction(rng, np.flatnonzero(owner == source), fraction)
        local = world_to_box(frame.points[chosen, :3], boxes[source])
        copy = frame.points[chosen].copy()
        copy[:, :3] = box_to_world(local / boxes[source, 3:6] * boxes[target, 3:6], boxes[target])
        copies.append(copy)
    return frame.replace(points=np.concatenate([frame.points, *copies]))


def point_jitter(frame: FrameRecord, rng: np.random.Generator, *, prob: float = 0.3,
                 fraction: float = 0.2, sigma: float = 0.2) -> FrameRecord:
    """Adds noisy copies: each object, with probability `prob`, gains copies of `fraction` of its
    points moved by box-frame Gaussian noise N(0, sigma * (l, w, h)); the originals stay.
    """
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    boxes = frame.boxes
    copies = []
    for target in np.flatnonzero(rng.random(frame.num_boxes) < prob):
        chosen = _choose_fraction(rng, np.flatnonzero(owner == target), fraction)
        local = world_to_box(frame.points[chosen, :3], boxes[target])
        local += rng.normal(0.0, 1.0, local.shape) * sigma * boxes[target, 3:6]
        copy = frame.points[chosen].copy()
        copy[:, :3] = box_to_world(local, boxes[target])
        copies.append(copy)
    return frame.replace(points=np.concatenate([frame.points, *copies]))


def _choose_fraction(rng: np.random.Generator, indices: np.ndarray, fraction: float) -> np.ndarray:
    """A random subset of `round(fraction * len(indices))` of `indices`, without repeats."""
    return rng.choice(indices, int(round(fraction * len(indices))), replace=False)
