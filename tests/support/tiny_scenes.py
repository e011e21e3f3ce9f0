"""Tiny hand-made scenes for the data-pipeline tests: a few humans with points and keypoints
strictly inside their boxes, an optional vehicle box without keypoints, and background points
away from all boxes."""

import numpy as np

from voxelkp_jax.boxes import box_to_world
from voxelkp_jax.data.frame import HUMAN, VEHICLE, FrameRecord


def make_scene(seed=0, num_humans=3, points_per_human=40, num_background=60, with_vehicle=True,
               frame_id=None):
    rng = np.random.default_rng(seed)
    sizes = np.stack([rng.uniform(0.6, 1.0, num_humans), rng.uniform(0.5, 0.9, num_humans),
                      rng.uniform(1.5, 1.9, num_humans)], axis=1)
    centres = np.stack([4.0 * np.arange(num_humans) + rng.uniform(-1, 1, num_humans) - 6,
                        rng.uniform(-3, 3, num_humans), sizes[:, 2] / 2], axis=1)
    boxes = np.concatenate([centres, sizes, rng.uniform(-np.pi, np.pi, (num_humans, 1))], axis=1)
    classes = [HUMAN] * num_humans
    if with_vehicle:
        boxes = np.concatenate([boxes, [[6.0, -8.0, 0.8, 4.5, 1.9, 1.6, 0.3]]])
        classes.append(VEHICLE)
    m = len(boxes)
    local = rng.uniform(-0.45, 0.45, (m, points_per_human, 3)) * boxes[:, None, 3:6]
    object_xyz = box_to_world(local, boxes[:, None]).reshape(-1, 3)
    background = np.stack([rng.uniform(-20, 20, num_background),
                           rng.uniform(12, 20, num_background),
                           rng.uniform(0, 2, num_background)], axis=1)
    xyz = np.concatenate([object_xyz, background])
    points = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 2))], axis=1)
    keypoints = box_to_world(rng.uniform(-0.4, 0.4, (m, 14, 3)) * boxes[:, None, 3:6],
                             boxes[:, None])
    visibility = rng.integers(0, 3, (m, 14))
    has_keypoints = np.array(classes) == HUMAN
    visibility[~has_keypoints] = 0
    missing = visibility == 0
    keypoints[missing] = np.broadcast_to(boxes[:, None, :3], keypoints.shape)[missing]
    return FrameRecord.create(frame_id or f"scene{seed}", points, boxes, np.array(classes),
                              keypoints, visibility, has_keypoints)
