import numpy as np
import pytest

from support.tiny_scenes import make_scene
from voxelkp_jax.boxes import first_box_of_point
from voxelkp_jax.data.frame import HUMAN
from voxelkp_jax.data.transforms.filters import (
    drop_boxes_outside_range,
    drop_empty_boxes,
    frames_with_keypoints,
    keep_training_objects,
    remove_points_in_unlabelled_boxes,
)

POINT_RANGE = (-75.2, -75.2, -2, 75.2, 75.2, 4)


def test_points_of_unlabelled_boxes_go_and_the_rest_stay():
    frame = make_scene(0, num_humans=3)
    unlabelled = frame.has_keypoints.copy()
    unlabelled[1] = False  # a human nobody labelled: its points go too
    frame = frame.replace(has_keypoints=unlabelled)
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    out = remove_points_in_unlabelled_boxes(frame)
    np.testing.assert_array_equal(out.points, frame.points[(owner != 1) & (owner != 3)])
    assert out.num_boxes == frame.num_boxes


def test_keep_training_objects_keeps_rows_together():
    frame = make_scene(1, num_humans=3)
    out = keep_training_objects(frame)
    keep = (frame.box_class == HUMAN) & frame.has_keypoints
    assert out.num_boxes == 3 and keep.sum() == 3
    for field in ("boxes", "keypoints", "visibility", "has_keypoints", "box_class"):
        np.testing.assert_array_equal(getattr(out, field), getattr(frame, field)[keep])


def test_empty_and_out_of_range_boxes_are_dropped_with_their_keypoints():
    frame = make_scene(2, num_humans=3, with_vehicle=False)
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    emptied = frame.replace(points=frame.points[owner != 0])
    out = drop_empty_boxes(emptied)
    np.testing.assert_array_equal(out.keypoints, frame.keypoints[1:])
    np.testing.assert_array_equal(out.visibility, frame.visibility[1:])
    assert drop_empty_boxes(frame, min_points=41).num_boxes == 0
    boxes = frame.boxes.copy()
    boxes[2, 0] = 80.0
    out = drop_boxes_outside_range(frame.replace(boxes=boxes), POINT_RANGE)
    np.testing.assert_array_equal(out.keypoints, frame.keypoints[:2])
    with pytest.raises(ValueError, match="point_range"):
        drop_boxes_outside_range(frame, (0, 1))


def test_frames_with_keypoints_skips_unlabelled_frames():
    labelled = make_scene(3)
    unlabelled = labelled.replace(has_keypoints=np.zeros(labelled.num_boxes, bool))
    source = [unlabelled, labelled, unlabelled, labelled]
    np.testing.assert_array_equal(frames_with_keypoints(source), [1, 3])
