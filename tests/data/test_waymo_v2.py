"""Waymo v2 Parquet reader and converter, on small files with the official column names and types.

The files and the points their range images were made from come from `waymo_v2_segment`.
"""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from experiments import cli, convert_waymo
from support.waymo_v2_segment import (
    BOXES,
    HKP,
    INT8,
    INT32,
    LASERS,
    SEG,
    column_azimuth,
    frame_pose,
    hkp_locations,
    in_no_label_zone,
    points_on_pixels,
    pose_matrix,
    project,
    row_major,
    top_pixel_poses,
    write_segment,
)
from voxelkp_jax.data.frame import HUMAN, OTHER, SIGN, VEHICLE, Dataset
from voxelkp_jax.data.waymo.range_image import (
    beam_inclinations,
    range_image_to_points,
    rotate_by_euler,
)
from voxelkp_jax.data.waymo.reader import WaymoFileError, WaymoSegment, list_segments


def test_decode_hand_computed_pixel():
    # W = 4: columns look along 0.75 pi, 0.25 pi, -0.25 pi, -0.75 pi; given values come ascending.
    incl = beam_inclinations(2, -1.0, 1.0, values=[-0.1, 0.2])
    np.testing.assert_allclose(incl, [0.2, -0.1])
    image = np.zeros((2, 4, 4), np.float32)
    image[0, 1] = (2.0, 0.5, 0.25, 0.0)
    image[1, 3] = (-1.0, 9.0, 9.0, 0.0)  # no return
    points = range_image_to_points(image, np.eye(4), incl)
    c = np.cos(0.2) * 2
    expected = [c * np.cos(np.pi / 4), c * np.sin(np.pi / 4), 2 * np.sin(0.2), 0.5, 0.25]
    np.testing.assert_allclose(points, [expected], rtol=1e-6)
    with pytest.raises(ValueError, match="no no-label-zone channel"):
        range_image_to_points(image[..., :3], np.eye(4), incl, drop_no_label_zone=True)


def test_uniform_inclinations_highest_first():
    np.testing.assert_allclose(beam_inclinations(4, -0.4, 0.4), [0.3, 0.1, -0.1, -0.3])
    with pytest.raises(ValueError, match="min < max"):
        beam_inclinations(4, 0.4, -0.4)
    with pytest.raises(ValueError, match="5 rows"):
        beam_inclinations(5, -0.4, 0.4, values=[0.0, 0.1])


def test_column_azimuth_is_fixed_in_vehicle_frame():
    # With a pure yaw extrinsic, a column's points lie along the same vehicle azimuth for every yaw.
    width = 12
    image = np.zeros((1, width, 3), np.float32)
    image[0, :, 0] = 5.0
    for yaw in (0.0, 0.7, -2.0):
        points = range_image_to_points(image, pose_matrix(0, 0, yaw, [1.0, 0, 2.0]), np.zeros(1))
        az = np.arctan2(points[:, 1], points[:, 0] - 1.0)
        np.testing.assert_allclose(np.exp(1j * az), np.exp(1j * column_azimuth(width)), atol=1e-6)


@pytest.mark.parametrize("given_values", [True, False])
def test_decode_equals_points_the_image_was_made_from(given_values):
    rng = np.random.default_rng(1)
    height, width = 32, 200
    low, high = -0.31, 0.04
    ascending = np.sort(rng.uniform(low, high, height)) if given_values else None
    incl = beam_inclinations(height, low, high, ascending)
    extrinsic = pose_matrix(-0.02, 0.03, 2.5, [1.4, -0.1, 2.2])
    points, rows, cols = points_on_pixels(rng, extrinsic, incl, width, 500)
    image, got_rows, got_cols = project(points, extrinsic, incl, width)
    np.testing.assert_array_equal(got_rows, rows)
    np.testing.assert_array_equal(got_cols, cols)
    decoded = range_image_to_points(image, extrinsic, incl)
    np.testing.assert_allclose(decoded, row_major(points, rows, cols, width), rtol=1e-6, atol=2e-5)


def test_rotate_by_euler_is_z_then_y_then_x():
    rng = np.random.default_rng(2)
    angles = rng.uniform(-np.pi, np.pi, (10, 3))
    vectors = rng.normal(size=(10, 3))
    expected = Rotation.from_euler("ZYX", angles[:, ::-1]).apply(vectors)
    np.testing.assert_allclose(rotate_by_euler(vectors, *angles.T), expected, atol=1e-12)


def test_ego_motion_correction():
    rng = np.random.default_rng(3)
    height, width = 6, 30
    incl = beam_inclinations(height, -0.3, 0.05)
    extrinsic = pose_matrix(0.0, 0.0, 0.1, [1.4, 0.0, 2.2])
    points, rows, cols = points_on_pixels(rng, extrinsic, incl, width, 80)
    image, _, _ = project(points, extrinsic, incl, width)
    plain = range_image_to_points(image, extrinsic, incl)

    # The vehicle stood still: every pixel pose is the frame pose, nothing moves.
    frame = (0.01, -0.02, 0.7, [100.0, -50.0, 3.0])
    still = np.broadcast_to(np.array([*frame[:3], *frame[3]]), (height, width, 6))
    corrected = range_image_to_points(image, extrinsic, incl, still, pose_matrix(*frame))
    np.testing.assert_allclose(corrected, plain, atol=2e-4)

    # Pure forward motion with an identity frame pose: each point moves by its column's offset.
    offset = np.linspace(-0.5, 0.5, width)
    moving = np.zeros((height, width, 6))
    moving[..., 3] = offset[None, :]
    corrected = range_image_to_points(image, extrinsic, incl, moving, np.eye(4))
    shift = offset[np.sort(rows * width + cols) % width]
    np.testing.assert_allclose(corrected[:, 0] - plain[:, 0], shift, atol=2e-5)
    np.testing.assert_allclose(corrected[:, 1:], plain[:, 1:], atol=2e-5)

    # General poses: vehicle frame at frame time = inverse(frame pose) @ pixel pose @ point.
    poses = np.concatenate([rng.uniform(-0.05, 0.05, (height, width, 3)),
                            rng.uniform(-2, 2, (height, width, 3))], -1)
    world_from_frame = pose_matrix(0.02, 0.01, -0.4, [1.0, 2.0, 0.1])
    corrected = range_image_to_points(image, extrinsic, incl, poses, world_from_frame)
    ordered = row_major(points, rows, cols, width)
    pixel = np.sort(rows * width + cols)
    expected = []
    for point, p in zip(ordered, pixel, strict=True):
        pose = pose_matrix(*poses[p // width, p % width, :3], poses[p // width, p % width, 3:])
        expected.append((np.linalg.inv(world_from_frame) @ pose @ np.append(point[:3], 1.0))[:3])
    np.testing.assert_allclose(corrected[:, :3], expected, atol=2e-4)
    np.testing.assert_allclose(corrected[:, 3:], ordered[:, 3:], atol=1e-6)
    with pytest.raises(ValueError, match="needs both"):
        range_image_to_points(image, extrinsic, incl, poses, None)


def test_frames_points_and_ids_in_timestamp_order(tmp_path, monkeypatch):
    images = write_segment(tmp_path)
    assert list_segments(tmp_path, "validation") == [SEG]
    segment = WaymoSegment(tmp_path, "validation", SEG, returns=(1, 2))
    groups_read = []
    read_row_group = pq.ParquetFile.read_row_group

    def counting_read_row_group(self, i, **kwargs):
        groups_read.append(i)
        return read_row_group(self, i, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", counting_read_row_group)
    frames = list(segment.frames())
    # 15 lidar rows in row groups of 3, frames spread over them: each group is read exactly once.
    assert sorted(groups_read) == [0, 1, 2, 3, 4]
    assert [f.frame_id for f in frames] == [f"{SEG}_1000", f"{SEG}_2000", f"{SEG}_3000"]
    for frame, ts in zip(frames, (1000, 2000, 3000), strict=True):
        expected = np.concatenate([images[ts, laser, ret][1] for laser in LASERS for ret in (1, 2)])
        np.testing.assert_allclose(frame.points, expected, rtol=1e-6, atol=5e-5)
    assert segment.counts.frames == 3
    assert segment.counts.points == sum(len(images[k][1]) for k in images)


def test_segment_ego_motion_correction_of_top_lidar(tmp_path):
    images = write_segment(tmp_path)
    segment = WaymoSegment(tmp_path, "validation", SEG, returns=(1, 2), ego_motion_correction=True)
    frame = next(segment.frames())
    width = LASERS[1][2]
    poses = top_pixel_poses(1000).astype(np.float32)
    expected = []
    for ret in (1, 2):
        _, points, pixels = images[1000, 1, ret]
        for point, pixel in zip(points, pixels, strict=True):
            p = poses[pixel // width, pixel % width]
            world = pose_matrix(*p[:3], p[3:]) @ np.append(point[:3], 1.0)
            expected.append([*(np.linalg.inv(frame_pose(1000)) @ world)[:3], *point[3:]])
    others = np.concatenate([images[1000, laser, ret][1] for laser in (2, 3, 4, 5)
                             for ret in (1, 2)])
    np.testing.assert_allclose(frame.points, np.concatenate([expected, others]), atol=2e-4)
    uncorrected = next(WaymoSegment(tmp_path, "validation", SEG, returns=(1, 2)).frames())
    assert np.abs(uncorrected.points[:len(expected)] - frame.points[:len(expected)]).max() > 0.5
    # Without the TOP lidar there is nothing to correct, and the pose files are not needed.
    (tmp_path / "validation" / "lidar_pose" / f"{SEG}.parquet").unlink()
    assert WaymoSegment(tmp_path, "validation", SEG, lasers=(2,),
                        ego_motion_correction=True).num_frames() == 3
    with pytest.raises(WaymoFileError, match=r"lidar_pose/segment-123_with_camera_labels\.parquet"):
        WaymoSegment(tmp_path, "validation", SEG, ego_motion_correction=True)


def test_no_label_zone_points_dropped_and_counted(tmp_path):
    images = write_segment(tmp_path)
    segment = WaymoSegment(tmp_path, "validation", SEG, lasers=(1, 3), drop_no_label_zone=True)
    frame = next(segment.frames())
    expected, dropped = [], 0
    for laser in (1, 3):
        _, points, pixels = images[1000, laser, 1]
        expected.append(points[~in_no_label_zone(pixels)])
        dropped += int(in_no_label_zone(pixels).sum())
    np.testing.assert_allclose(frame.points, np.concatenate(expected), rtol=1e-6, atol=5e-5)
    assert dropped > 0 and segment.counts.no_label_zone_points_dropped == dropped
    assert next(WaymoSegment(tmp_path, "validation", SEG, lasers=(1, 3)).frames()).num_points == (
        frame.num_points + dropped)


def test_laser_and_return_subsets(tmp_path):
    images = write_segment(tmp_path)
    frame = next(WaymoSegment(tmp_path, "validation", SEG, lasers=(2,)).frames())
    np.testing.assert_allclose(frame.points, images[1000, 2, 1][1], rtol=1e-6, atol=5e-5)
    with pytest.raises(ValueError, match="distinct values"):
        WaymoSegment(tmp_path, "validation", SEG, lasers=(6,))


@pytest.mark.parametrize("hkp_type", [INT8, INT32])
def test_boxes_keypoints_join_types_and_visibility(tmp_path, hkp_type):
    write_segment(tmp_path, hkp_type=hkp_type)
    segment = WaymoSegment(tmp_path, "validation", SEG)
    f1000, f2000, f3000 = segment.frames()

    # Frame 1000: pedestrian with 3 of the 14 keypoints (type 3 ignored), car without keypoints.
    np.testing.assert_array_equal(f1000.box_class, [HUMAN, VEHICLE])
    np.testing.assert_array_equal(f1000.has_keypoints, [True, False])
    np.testing.assert_allclose(f1000.boxes[0], [5.0, 1.0, 0.9, 0.8, 0.7, 1.8, 0.3], rtol=1e-6)
    loc = hkp_locations(1000, "ped", HKP[0][2])
    expected_vis = np.zeros(14, np.int8)
    expected_vis[[0, 1, 13]] = [2, 1, 1]  # nose visible, left shoulder and head centre occluded
    np.testing.assert_array_equal(f1000.visibility[0], expected_vis)
    np.testing.assert_allclose(f1000.keypoints[0, [0, 1, 13]], loc[[0, 1, 3]], rtol=1e-6)
    missing = expected_vis == 0
    np.testing.assert_allclose(f1000.keypoints[0, missing], np.tile([5.0, 1.0, 0.9], (11, 1)),
                               rtol=1e-6)
    assert not f1000.visibility[1].any()
    np.testing.assert_allclose(f1000.keypoints[1], np.tile([12.0, -3.0, 0.8], (14, 1)), rtol=1e-6)

    # Frame 2000: the cyclist lists all 14 types in reverse; each lands in its slot.
    np.testing.assert_array_equal(f2000.box_class, [HUMAN, SIGN, HUMAN])
    np.testing.assert_array_equal(f2000.has_keypoints, [True, False, False])
    loc = hkp_locations(2000, "cyc", HKP[1][2])[::-1]
    occluded = np.array(HKP[1][3])[::-1]
    np.testing.assert_allclose(f2000.keypoints[0], loc, rtol=1e-6)
    np.testing.assert_array_equal(f2000.visibility[0], np.where(occluded, 1, 2))

    np.testing.assert_array_equal(f3000.box_class, [OTHER])
    assert not f3000.has_keypoints.any()
    assert segment.counts.keypoint_objects_without_box == 1
    assert segment.counts.keypoint_labels_of_other_types == 1
    assert segment.counts.keypoint_boxes == 2


def test_a_keypoint_row_of_other_types_only_is_no_keypoint_label(tmp_path):
    others = [(2000, "ped", [2, 3], [False, False]), (3000, "thing", [4], [True])]
    write_segment(tmp_path, hkp=HKP + others)
    segment = WaymoSegment(tmp_path, "validation", SEG)
    assert segment.num_frames(keypoint_frames_only=True) == 2
    f1000, f2000, f3000 = segment.frames()
    np.testing.assert_array_equal(f2000.has_keypoints, [True, False, False])
    assert not f2000.visibility[2].any() and not f3000.has_keypoints.any()
    assert segment.counts.keypoint_boxes == 2
    assert segment.counts.keypoint_labels_of_other_types == 4


def test_keypoint_frames_only(tmp_path):
    write_segment(tmp_path)
    segment = WaymoSegment(tmp_path, "validation", SEG)
    assert segment.num_frames(keypoint_frames_only=True) == 2
    ids = [f.frame_id for f in segment.frames(keypoint_frames_only=True)]
    assert ids == [f"{SEG}_1000", f"{SEG}_2000"]
    assert segment.counts.frames_without_keypoints_skipped == 1


def test_segment_without_labels(tmp_path):
    write_segment(tmp_path, boxes=[], hkp=[])
    segment = WaymoSegment(tmp_path, "validation", SEG)
    assert [f.num_boxes for f in segment.frames()] == [0, 0, 0]
    assert segment.num_frames(keypoint_frames_only=True) == 0


@pytest.mark.parametrize("boxes,hkp,message", [
    (BOXES, HKP + [(1000, "ped", [9], [False])],
     "object 'ped' has two keypoint rows at timestamp 1000"),
    (BOXES, [(2000, "cyc", [1, 9, 9], [False] * 3)],
     "type 9 appears twice for object 'cyc' at timestamp 2000"),
    (BOXES + [BOXES[0]], HKP, "two boxes at timestamp 1000"),
    (BOXES + [(4000, "late", (1, 1, 1), (1, 1, 1), 0.0, 1)], HKP, "boxes at 1 timestamps that"),
])
def test_inconsistent_labels_are_errors(tmp_path, boxes, hkp, message):
    write_segment(tmp_path, boxes=boxes, hkp=hkp)
    with pytest.raises(WaymoFileError, match=message):
        WaymoSegment(tmp_path, "validation", SEG)


def test_missing_column_is_named(tmp_path):
    heading = "[LiDARBoxComponent].box.heading"
    write_segment(tmp_path, drop_columns=(heading,))
    with pytest.raises(WaymoFileError, match=r"lidar_box/.*missing columns \['\[LiDARBoxComponent\]"
                                             r"\.box\.heading'\]"):
        WaymoSegment(tmp_path, "validation", SEG)


def test_missing_return2_column_is_named_only_when_asked(tmp_path):
    write_segment(tmp_path, drop_columns=("[LiDARComponent].range_image_return2.values",
                                          "[LiDARComponent].range_image_return2.shape"))
    assert WaymoSegment(tmp_path, "validation", SEG).num_frames() == 3
    with pytest.raises(WaymoFileError, match=r"range_image_return2\.values"):
        WaymoSegment(tmp_path, "validation", SEG, returns=(1, 2))


def test_missing_files_and_folders_are_named(tmp_path):
    write_segment(tmp_path)
    (tmp_path / "validation" / "lidar_hkp" / f"{SEG}.parquet").unlink()
    with pytest.raises(WaymoFileError, match=r"lidar_hkp/segment-123_with_camera_labels\.parquet"):
        WaymoSegment(tmp_path, "validation", SEG)
    with pytest.raises(WaymoFileError, match=r"training/lidar: no such folder"):
        list_segments(tmp_path, "training")


def test_corrupt_file_is_named(tmp_path):
    write_segment(tmp_path)
    path = tmp_path / "validation" / "lidar_box" / f"{SEG}.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(WaymoFileError, match="lidar_box/.*not a readable Parquet file"):
        WaymoSegment(tmp_path, "validation", SEG)


def test_converter_end_to_end(tmp_path, capsys):
    images = write_segment(tmp_path / "waymo")
    out, report = tmp_path / "dataset", tmp_path / "report.json"
    convert_waymo.main(["--root", str(tmp_path / "waymo"), "--split", "validation",
                        "--out", str(out), "--json", str(report)])
    dataset = Dataset(out)
    assert dataset.frame_ids == [f"{SEG}_1000", f"{SEG}_2000"]
    frame = dataset[1]
    expected = np.concatenate([images[2000, laser, 1][1] for laser in LASERS])
    np.testing.assert_allclose(frame.points, expected, rtol=1e-6, atol=5e-5)
    assert dataset.info["source"] == "waymo_v2" and dataset.info["segments"] == [SEG]
    summary = json.loads(report.read_text())
    assert summary["total"]["frames"] == 2
    assert summary["total"]["frames_without_keypoints_skipped"] == 1
    assert summary["total"]["keypoint_objects_without_box"] == 1
    assert SEG in capsys.readouterr().out

    write_segment(tmp_path / "waymo", segment="z_later_segment")
    convert_waymo.main(["--root", str(tmp_path / "waymo"), "--split", "validation", "--out",
                        str(tmp_path / "all"), "--config.input.waymo.keypoint_frames_only=False",
                        "--segments", "1", "--config.input.waymo.ego_motion_correction=True"])
    corrected = Dataset(tmp_path / "all")
    assert corrected.info["segments"] == [SEG] and corrected.info["ego_motion_correction"]
    assert corrected.frame_ids == [f"{SEG}_1000", f"{SEG}_2000", f"{SEG}_3000"]
    top_points = len(images[2000, 1, 1][1])
    assert np.abs(corrected[1].points[:top_points] - frame.points[:top_points]).max() > 0.5

    convert_waymo.main(["--root", str(tmp_path / "waymo"), "--split", "validation", "--out",
                        str(tmp_path / "two")])
    assert Dataset(tmp_path / "two").frame_ids[2:] == ["z_later_segment_1000",
                                                       "z_later_segment_2000"]



def test_converter_names_a_missing_component_in_one_line(tmp_path, capsys):
    write_segment(tmp_path / "waymo")
    (tmp_path / "waymo" / "validation" / "lidar_calibration" / f"{SEG}.parquet").unlink()
    argv = ["--root", str(tmp_path / "waymo"), "--out", str(tmp_path / "none")]
    with pytest.raises(WaymoFileError, match="1 component files are missing.*lidar_calibration/"):
        convert_waymo.main(argv)
    with pytest.raises(SystemExit) as exit_info:
        cli.run(convert_waymo.main, argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1
    assert "error: 1 component files are missing" in err and "Traceback" not in err
    assert not (tmp_path / "none").exists()
