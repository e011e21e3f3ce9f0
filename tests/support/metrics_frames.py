"""Small hand-built humans for the metrics tests."""

import numpy as np

from voxelkp_jax.metrics import Poses

K = 14
C = 0.25
# Keypoint offsets from the box centre, all inside a 0.6 x 0.6 x 1.8 box.
PATTERN = np.stack(
    [np.linspace(-0.2, 0.2, K), np.linspace(0.2, -0.2, K), np.linspace(-0.8, 0.8, K)], axis=1)


def human(x, y, visibility=2, heading=0.0, offset=(0.0, 0.0, 0.0), size=(0.6, 0.6, 1.8)):
    """(box [7], keypoints [K, 3], visibility [K]) of a human standing at (x, y)."""
    box = np.array([x, y, 0.9, *size, heading])
    keypoints = box[:3] + PATTERN + np.asarray(offset)
    return box, keypoints, np.broadcast_to(np.asarray(visibility), (K,)).astype(np.int8)


def poses(*humans) -> Poses:
    if not humans:
        return Poses.empty(K)
    boxes, keypoints, visibility = zip(*humans, strict=True)
    return Poses.create(np.stack(boxes), np.stack(keypoints), np.stack(visibility))
