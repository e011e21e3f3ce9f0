"""The mean-pose baseline: every ground-truth human gets the training split's mean pose, placed in
its own ground-truth box (docs/design.md, Metrics).

The pose is averaged in box coordinates: a keypoint's offset from its box centre, rotated by minus
the box heading, divided by the box's (l, w, h). Placed back into a ground-truth box with every
keypoint visible and score 1, it is a baseline with perfect detection: a model beats it only by
reading each human's own pose from the points.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from voxelkp_jax.boxes import box_to_world, world_to_box
from voxelkp_jax.data.frame import HUMAN, FrameRecord
from voxelkp_jax.keypoints import NUM_KEYPOINTS, VIS_MISSING, VIS_VISIBLE
from voxelkp_jax.metrics import FramePrediction


def fit_mean_pose(frames: Iterable[FrameRecord]) -> np.ndarray:
    """The mean pose in box units over the labelled keypoints of the frames' humans:
    [14, 3] float64, each keypoint averaged over the humans that label it.

    Raises ValueError when some keypoint is labelled on no human (there is nothing to average).
    """
    sums = np.zeros((NUM_KEYPOINTS, 3))
    counts = np.zeros(NUM_KEYPOINTS)
    for frame in frames:
        humans = frame.box_class == HUMAN
        boxes = frame.boxes[humans].astype(np.float64)
        local = world_to_box(frame.keypoints[humans], boxes[:, None]) / boxes[:, None, 3:6]
        labelled = frame.visibility[humans] > VIS_MISSING                 # [M, 14]
        sums += np.einsum("mk,mkd->kd", labelled, local)
        counts += labelled.sum(axis=0)
    if np.any(counts == 0):
        raise ValueError(f"keypoints {np.flatnonzero(counts == 0).tolist()} are labelled on no "
                         "human of the given frames; fit the mean pose on a split with labels")
    return sums / counts[:, None]


def mean_pose_prediction(frame: FrameRecord, mean_pose: np.ndarray) -> FramePrediction:
    """`mean_pose` [14, 3] (box units) placed into each human box of `frame`, every keypoint
    visible, every score 1."""
    mean_pose = np.asarray(mean_pose, np.float64)
    if mean_pose.shape != (NUM_KEYPOINTS, 3):
        raise ValueError(f"mean_pose must have shape ({NUM_KEYPOINTS}, 3), got {mean_pose.shape}")
    boxes = frame.boxes[frame.box_class == HUMAN].astype(np.float64)
    keypoints = box_to_world(mean_pose * boxes[:, None, 3:6], boxes[:, None])
    count = len(boxes)
    return FramePrediction(frame_id=frame.frame_id, boxes=boxes, scores=np.ones(count),
                           keypoints=keypoints,
                           visibility=np.full((count, NUM_KEYPOINTS), VIS_VISIBLE, np.int8),
                           visibility_score=np.ones((count, NUM_KEYPOINTS)))
