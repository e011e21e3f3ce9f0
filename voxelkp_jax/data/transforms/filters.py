"""Training-time filters of a frame's points and boxes (docs/design.md, Data).

What happens to each kind of object when training:
- Boxes without keypoint labels (vehicles, signs, humans nobody labelled): their points are removed,
  so the network never sees an unlabelled human it would be punished for finding, and the boxes are
  dropped by `keep_training_objects`.
- Humans with keypoints are the training objects. One left with no points (cut by augmentation, or
  never seen by the sensor) is dropped: there is nothing to predict it from.
- A box whose centre leaves the point-cloud range is dropped. Every drop removes the box's keypoint,
  visibility and has-keypoints rows with it (`FrameRecord.select_boxes`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from voxelkp_jax.boxes import points_in_boxes
from voxelkp_jax.data.frame import HUMAN, FrameRecord


def remove_points_in_unlabelled_boxes(frame: FrameRecord) -> FrameRecord:
    """Removes the points inside every box (any class) that has no keypoint labels."""
    unlabelled = frame.boxes[~frame.has_keypoints]
    if len(unlabelled) == 0:
        return frame
    inside_any = points_in_boxes(frame.points[:, :3], unlabelled).any(axis=1)
    return frame.replace(points=frame.points[~inside_any])


def keep_training_objects(frame: FrameRecord) -> FrameRecord:
    """Keeps only the boxes that are humans with keypoint labels."""
    return frame.select_boxes((frame.box_class == HUMAN) & frame.has_keypoints)


def drop_empty_boxes(frame: FrameRecord, min_points: int = 1) -> FrameRecord:
    """Drops the boxes holding fewer than `min_points` points."""
    counts = points_in_boxes(frame.points[:, :3], frame.boxes).sum(axis=0)
    return frame.select_boxes(counts >= min_points)


def drop_boxes_outside_range(frame: FrameRecord, point_range: Sequence[float]) -> FrameRecord:
    """Drops the boxes whose centre lies outside `point_range` (x0, y0, z0, x1, y1, z1)."""
    if len(point_range) != 6:
        raise ValueError(f"point_range must be (x0, y0, z0, x1, y1, z1), got {tuple(point_range)}")
    low, high = np.asarray(point_range[:3]), np.asarray(point_range[3:])
    centres = frame.boxes[:, :3]
    return frame.select_boxes(np.all((centres >= low) & (centres < high), axis=1))


def frames_with_keypoints(source) -> np.ndarray:
    """[F] int positions of the frames of `source` (indexable, with len) with keypoint labels.

    Training keeps only these; pass them as the input iterator's `indices`. Reads every frame once,
    so on an `OnTheFlyFrames` source it generates them all (100k procedural frames: about 9 hours);
    there train on all positions instead (`indices=None`): a frame without labelled humans only
    adds background.
    """
    labelled = [i for i in range(len(source)) if source[i].has_keypoints.any()]
    return np.array(labelled, dtype=np.int64)
