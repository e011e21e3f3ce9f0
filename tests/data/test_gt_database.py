import dataclasses

import numpy as np
import pytest

from support.tiny_scenes import make_scene
from voxelkp_jax.boxes import bev_overlap, points_in_boxes
from voxelkp_jax.data.frame import FrameFileError
from voxelkp_jax.data.transforms.gt_database import (
    GroundTruthSampler,
    GTDatabase,
    build_gt_database,
)


def _database(num_frames=6):
    return build_gt_database(make_scene(seed, num_humans=4, frame_id=f"train{seed}")
                             for seed in range(num_frames))


def test_build_cuts_labelled_humans_with_their_points():
    frames = [make_scene(0), make_scene(1)]
    db = build_gt_database(frames)
    assert len(db) == 6  # three humans each; the vehicle has no keypoints
    np.testing.assert_array_equal(db.num_points, 40)
    np.testing.assert_array_equal(db.boxes[3:], frames[1].boxes[:3])
    np.testing.assert_array_equal(db.keypoints[:3], frames[0].keypoints[:3])
    np.testing.assert_array_equal(db.visibility[3:], frames[1].visibility[:3])
    assert list(db.frame_ids) == ["scene0"] * 3 + ["scene1"] * 3
    assert points_in_boxes(db.entry_points(4)[:, :3], db.boxes[4:5]).all()
    assert len(build_gt_database([])) == 0


def test_save_load_roundtrip_and_bad_files(tmp_path):
    db = _database(2)
    db.save(tmp_path / "db.npz")
    loaded = GTDatabase.load(tmp_path / "db.npz")
    for field in dataclasses.fields(GTDatabase):
        np.testing.assert_array_equal(getattr(loaded, field.name), getattr(db, field.name))
    data = (tmp_path / "db.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FrameFileError, match="cut.npz"):
        GTDatabase.load(tmp_path / "cut.npz")
    with pytest.raises(FrameFileError, match="no such ground-truth database"):
        GTDatabase.load(tmp_path / "none.npz")
    make_scene(0).save(tmp_path / "frame.npz")
    with pytest.raises(FrameFileError, match="not a ground-truth database"):
        GTDatabase.load(tmp_path / "frame.npz")
    with pytest.raises(ValueError, match="offsets"):
        dataclasses.replace(db, offsets=db.offsets[::-1].copy())


def test_sampler_pastes_without_overlap_and_clears_the_site():
    db = _database()
    scene = make_scene(100, num_humans=1)
    sampler = GroundTruthSampler(db, max_objects=10, min_points=5)
    out = sampler(scene, np.random.default_rng(0))
    pasted = out.boxes[scene.num_boxes:]
    assert 2 <= len(pasted) <= 10
    np.testing.assert_array_equal(out.boxes[:scene.num_boxes], scene.boxes)
    overlaps = bev_overlap(out.boxes, out.boxes)
    assert not overlaps[~np.eye(out.num_boxes, dtype=bool)].any()
    entries = [int(np.flatnonzero(np.all(db.boxes == box, axis=1))[0]) for box in pasted]
    np.testing.assert_array_equal(out.keypoints[scene.num_boxes:], db.keypoints[entries])
    np.testing.assert_array_equal(out.visibility[scene.num_boxes:], db.visibility[entries])
    assert out.has_keypoints[scene.num_boxes:].all()
    # Scene points under pasted boxes are gone; everything else of the scene is kept.
    covered = points_in_boxes(scene.points[:, :3], pasted).any(axis=1)
    expected = np.concatenate([scene.points[~covered], *[db.entry_points(e) for e in entries]])
    np.testing.assert_array_equal(out.points, expected)
    again = sampler(scene, np.random.default_rng(0))
    np.testing.assert_array_equal(again.points, out.points)


def test_sampler_rejects_overlaps_and_small_entries():
    db = _database(1)
    scene = make_scene(0, num_humans=4)  # the very frame the database was cut from: all collide
    assert GroundTruthSampler(db)(scene, np.random.default_rng(0)) is scene
    empty_site = make_scene(0, num_humans=1, with_vehicle=False).replace(boxes=np.array(
        [[30, 30, 1, 1, 1, 1, 0]], np.float32))
    few = dataclasses.replace(db, offsets=np.array([0, 3, 3, 3, 3]), points=db.points[:3])
    assert GroundTruthSampler(few, min_points=5)(empty_site, np.random.default_rng(0)) is empty_site
    out = GroundTruthSampler(few, min_points=3)(empty_site, np.random.default_rng(0))
    assert out.num_boxes == 2 and out.num_points == empty_site.num_points + 3
    capped = GroundTruthSampler(_database(), max_objects=1)(empty_site, np.random.default_rng(0))
    assert capped.num_boxes == 2
