"""The mean-pose baseline against poses worked by hand in rotated boxes."""

import numpy as np
import pytest

from voxelkp_jax.data.frame import HUMAN, VEHICLE, FrameRecord
from voxelkp_jax.evaluation.baseline import fit_mean_pose, mean_pose_prediction
from voxelkp_jax.keypoints import NUM_KEYPOINTS

K = NUM_KEYPOINTS


def _frame(frame_id, boxes, box_class, keypoints, visibility):
    return FrameRecord.create(frame_id, np.zeros((1, 5)), boxes=np.array(boxes),
                              box_class=np.array(box_class), keypoints=np.array(keypoints),
                              visibility=np.array(visibility))


def test_mean_pose_in_box_units_over_labelled_keypoints():
    # Box A faces +y (heading pi/2): a world offset (dx, dy, dz) is (dy, -dx, dz) in its frame.
    box_a = [1.0, 2.0, 0.9, 0.8, 0.6, 1.8, np.pi / 2]
    offsets_a = np.zeros((K, 3))
    offsets_a[:, 1] = 0.4            # 0.4 ahead along +y: u = 0.4 / l = 0.5
    offsets_a[:, 0] = -0.15          # 0.15 towards -x, the box's left: v = 0.15 / w = 0.25
    offsets_a[:, 2] = np.linspace(-0.9, 0.9, K)   # w = dz / 1.8
    # Box B is axis-aligned and twice as big; its keypoint 3 is unlabelled (and far away, so
    # counting it would show).
    box_b = [-5.0, 0.0, 1.0, 1.6, 1.2, 2.0, 0.0]
    offsets_b = np.tile([-0.8, 0.0, 0.5], (K, 1))      # u = -0.5, v = 0, w = 0.25
    offsets_b[3] = [50.0, 50.0, 50.0]
    visibility_b = np.full(K, 2)
    visibility_b[3] = 0
    # A vehicle's "keypoints" are never part of the pose.
    car = [10.0, 10.0, 1.0, 4.0, 2.0, 1.5, 0.3]
    frames = [
        _frame("a", [box_a, car], [HUMAN, VEHICLE],
               [np.array(box_a[:3]) + offsets_a, np.full((K, 3), 9.0)],
               [np.full(K, 1), np.full(K, 2)]),
        _frame("b", [box_b], [HUMAN], [np.array(box_b[:3]) + offsets_b], [visibility_b]),
    ]
    mean_pose = fit_mean_pose(frames)

    local_a = np.stack([np.full(K, 0.5), np.full(K, 0.25), np.linspace(-0.5, 0.5, K)], axis=1)
    local_b = np.tile([-0.5, 0.0, 0.25], (K, 1))
    expected = (local_a + local_b) / 2
    expected[3] = local_a[3]
    np.testing.assert_allclose(mean_pose, expected, atol=1e-6)


def test_mean_pose_placed_into_each_human_box():
    mean_pose = np.tile([0.5, 0.25, -0.5], (K, 1))
    mean_pose[0] = [0.0, 0.0, 0.5]
    boxes = [[3.0, 4.0, 1.0, 0.8, 0.4, 2.0, np.pi], [0.0, 0.0, 1.0, 5.0, 2.0, 1.5, 0.0]]
    frame = _frame("f", boxes, [HUMAN, VEHICLE], np.zeros((2, K, 3)), np.zeros((2, K)))
    prediction = mean_pose_prediction(frame, mean_pose)

    # Heading pi turns (u, v) = (0.4, 0.1) metres into world (-0.4, -0.1).
    expected = np.tile([3.0 - 0.4, 4.0 - 0.1, 1.0 - 1.0], (K, 1))
    expected[0] = [3.0, 4.0, 2.0]
    assert prediction.frame_id == "f" and len(prediction) == 1
    np.testing.assert_allclose(prediction.keypoints[0], expected, atol=1e-6)
    np.testing.assert_allclose(prediction.boxes[0], boxes[0], atol=1e-6)
    np.testing.assert_array_equal(prediction.scores, [1.0])
    np.testing.assert_array_equal(prediction.visibility, np.full((1, K), 2))


def test_a_keypoint_labelled_nowhere_is_refused():
    box = [0.0, 0.0, 0.9, 0.6, 0.6, 1.8, 0.0]
    visibility = np.full(K, 2)
    visibility[5] = 0
    frame = _frame("f", [box], [HUMAN], [np.zeros((K, 3))], [visibility])
    with pytest.raises(ValueError, match=r"keypoints \[5\] are labelled on no human"):
        fit_mean_pose([frame])
