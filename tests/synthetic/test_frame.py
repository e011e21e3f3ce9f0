"""Procedural frames: determinism, record layout, labels consistent with the geometry, visibility on
a constructed occlusion, faithfulness to Waymo's statistics, the dataset command."""

import json

import ml_collections
import numpy as np
import pytest

from experiments import make_synthetic
from experiments.configs import default
from voxelkp_jax import inputs
from voxelkp_jax.data.frame import HUMAN, VEHICLE, Dataset
from voxelkp_jax.keypoints import PART_GROUPS, VIS_MISSING, VIS_OCCLUDED, VIS_VISIBLE
from voxelkp_jax.synthetic import (
    check_synthetic_config,
    dataset_frame_seed,
    generate_frame,
    generate_synthetic_frame,
    synthetic_config,
)
from voxelkp_jax.synthetic.body import BodyShape
from voxelkp_jax.synthetic.crowd import make_person
from voxelkp_jax.synthetic.faithfulness import (
    WAYMO,
    falloff_exponent,
    human_rows,
    voxel_stats,
)
from voxelkp_jax.synthetic.labels import in_box, keypoint_visibility
from voxelkp_jax.synthetic.lidar import lidar_config, scan
from voxelkp_jax.synthetic.primitives import Primitives
from voxelkp_jax.synthetic.raycast import GROUND, Ground


def coarse(**changes):
    """The default generator with a coarse LiDAR (600 azimuth steps), `changes` applied."""
    return synthetic_config(lidar=dict(num_azimuths=600), **changes)


COARSE = coarse()


@pytest.fixture(scope="module")
def coarse_frames():
    return [generate_synthetic_frame(seed, COARSE) for seed in range(4)]


def test_same_seed_same_frame_other_seed_other_frame():
    a, b, c = generate_frame(11, COARSE), generate_frame(11, COARSE), generate_frame(12, COARSE)
    assert a.frame_id == b.frame_id != c.frame_id
    for name in a.ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.num_points != c.num_points or not np.array_equal(a.points, c.points)


def test_record_layout_and_classes(coarse_frames):
    for f in coarse_frames:
        r = f.record
        assert r.points.dtype == np.float32 and r.points.shape[1] == 5 and r.num_points > 10000
        assert set(np.unique(r.box_class)) <= {HUMAN, VEHICLE}
        assert 1 <= f.num_placed_humans <= 15
        assert not r.has_keypoints[r.box_class == VEHICLE].any()
        assert np.all(r.visibility[r.box_class == VEHICLE] == VIS_MISSING)
        assert np.all(r.visibility[~r.has_keypoints] == VIS_MISSING)
        assert np.all(f.points_in_box >= COARSE.min_points_for_box)
        assert np.all(f.points_in_box[r.has_keypoints] >= COARSE.min_points_for_keypoints)
        assert np.all(np.isfinite(r.points)) and np.all(r.points[:, 3:] >= 0)


def test_labels_agree_with_the_geometry(coarse_frames):
    for f in coarse_frames:
        r = f.record
        humans = zip(r.boxes, r.keypoints, r.visibility, f.true_keypoints, strict=True)
        for box, kp, vis, true in humans:
            labelled = vis > VIS_MISSING
            np.testing.assert_array_equal(kp[labelled], true[labelled])
            np.testing.assert_array_equal(kp[~labelled],
                                          np.broadcast_to(box[:3], kp[~labelled].shape))
            assert in_box(true.astype(np.float64),
                          box.astype(np.float64) + [0, 0, 0, 1e-4, 1e-4, 1e-4, 0]).all()
        humans = r.box_class == HUMAN
        assert np.all((r.boxes[humans, 5] > 0.5) & (r.boxes[humans, 5] < 2.3))
        assert np.all(r.boxes[r.box_class == VEHICLE, 3] > 3.0)


def test_some_keypoints_are_missing_and_some_occluded(coarse_frames):
    vis = np.concatenate([f.record.visibility[f.record.has_keypoints] for f in coarse_frames])
    share = np.bincount(vis.ravel(), minlength=3) / vis.size
    assert 0.005 < share[VIS_MISSING] < 0.1
    assert share[VIS_OCCLUDED] > 0.1 and share[VIS_VISIBLE] > 0.4


def _wall_case(with_wall: bool):
    lidar = lidar_config(num_azimuths=2650, position=(0.0, 0.0, 2.2), drop_base=0.0, drop_far=0.0)
    rng = np.random.default_rng(0)
    person = make_person("standing", BodyShape(stature=1.75), (10.0, 0.0), np.pi, 0.0, rng)
    parts = [person.prims.with_owner(0)]
    if with_wall:  # a 1 m high wall across the line of sight, 3 m in front of the person
        parts.append(Primitives.box((7.0, 0.0, 0.5), (0.1, 2.0, 0.5)))
    prims = Primitives.concat(parts)
    result = scan(lidar, prims, Ground(), rng)
    return keypoint_visibility(np.asarray(lidar.position), person.keypoints[None], np.array([0]),
                               prims, Ground(),
                               result.points[:, :3].astype(float), result.owner)[0]


def test_a_wall_occludes_the_legs_but_not_the_head():
    open_view, walled = _wall_case(False), _wall_case(True)
    legs = list(PART_GROUPS["KNEES"] + PART_GROUPS["ANKLES"])
    upper = list(PART_GROUPS["HEAD"] + PART_GROUPS["SHOULDERS"])
    assert np.all(open_view[legs + upper] == VIS_VISIBLE)
    assert np.all(walled[legs] == VIS_OCCLUDED)
    assert np.all(walled[upper] == VIS_VISIBLE)


def test_a_person_behind_another_is_occluded():
    lidar = lidar_config(num_azimuths=2650, position=(0.0, 0.0, 2.2))
    rng = np.random.default_rng(1)
    front = make_person("standing", BodyShape(stature=1.9, bulk=1.3), (6.0, 0.0), np.pi, 0.0, rng)
    back = make_person("standing", BodyShape(stature=1.6), (8.0, 0.0), np.pi, 0.0, rng)
    prims = Primitives.concat([front.prims.with_owner(0), back.prims.with_owner(1)])
    result = scan(lidar, prims, Ground(), rng)
    keypoints = np.stack([front.keypoints, back.keypoints])
    vis = keypoint_visibility(np.asarray(lidar.position), keypoints, np.array([0, 1]), prims,
                              Ground(), result.points[:, :3].astype(float), result.owner)
    hips = list(PART_GROUPS["HIPS"])
    assert np.all(vis[0, hips] == VIS_VISIBLE) and np.all(vis[1, hips] == VIS_OCCLUDED)


def test_frames_are_waymo_like():
    """Full-resolution frames: points per frame and human, fall-off with distance, legs unseen."""
    config = synthetic_config(num_humans=(10, 15))
    frames = [generate_synthetic_frame(seed, config) for seed in range(5)]
    rows = human_rows(frames, config.lidar.position[:2])
    points = np.array([f.record.num_points for f in frames])
    assert np.all((points > 120_000) & (points < 190_000))
    assert 0.6 < rows.points.mean() / WAYMO["points_per_human"] < 1.5
    assert 0.75 < rows.distance.mean() / WAYMO["mean_human_distance_m"] < 1.3
    assert -2.4 < falloff_exponent(rows) < -1.5
    close, mid = rows.distance < 5.0, (rows.distance > 9.0) & (rows.distance < 25.0)
    assert close.sum() >= 3 and mid.sum() >= 3
    assert np.all(rows.lowest_return[close] > 0.35)  # the lowest beam passes above their knees
    assert np.median(rows.lowest_return[mid]) < 0.2
    # Only raised ankles (a cyclist's on the upper pedal) reach the lowest beam at that range.
    assert rows.ankles_visible[close].mean() < 0.35 and rows.ankles_visible[mid].mean() > 0.6
    voxels, neighbours = voxel_stats(frames[0].record.points)
    assert 50_000 < voxels < 130_000 and 5.0 < neighbours < 10.0


def test_voxel_stats_on_a_hand_made_cloud():
    # An L of three voxels (diagonal neighbours count, so each sees all three) and one lone voxel.
    cells = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [5, 5, 5]])
    points = np.concatenate([(cells + 0.5) * 0.1, np.zeros((4, 2))], axis=1)
    points = np.concatenate([points, points + [0.01, 0, 0, 0, 0]])  # two points per voxel
    assert voxel_stats(points, point_range=(0, 0, 0, 1, 1, 1)) == (4, 2.5)


def test_a_config_read_back_from_json_makes_the_same_frame_and_bad_values_are_refused():
    config = coarse(num_humans=(2, 5))
    config.lidar.max_range = 50.0
    # as a run's config.json and a dataset's index.json hold it: lists where tuples were
    stored = ml_collections.ConfigDict(json.loads(json.dumps(config.to_dict())))
    check_synthetic_config(stored)
    np.testing.assert_array_equal(generate_frame(3, stored).points,
                                  generate_frame(3, config).points)
    with pytest.raises(ValueError, match="unknown setting synthetic.lidar.beams"):
        synthetic_config(lidar=dict(beams=32))
    with pytest.raises(ValueError, match="num_humans"):
        synthetic_config(num_humans=(5, 2))
    with pytest.raises(ValueError, match="human_distance"):
        synthetic_config(human_distance=(0.0, 10.0))
    with pytest.raises(ValueError, match="pose kinds"):
        generate_frame(0, coarse(pose_weights=(("flying", 1.0),)))
    with pytest.raises(ValueError, match="seed"):
        generate_frame(-1, COARSE)


def test_dataset_frame_seeds_never_collide():
    seeds = {dataset_frame_seed(s, i) for s in range(3) for i in range(100)}
    assert len(seeds) == 300


def test_make_synthetic_writes_the_splits_of_a_config(tmp_path):
    overrides = [f"--config.input.data_dir={tmp_path / 'data'}", "--config.input.train_frames=3",
                 "--config.input.train_seed=7", "--config.input.synthetic.num_humans=(1, 3)",
                 "--config.input.synthetic.lidar.num_azimuths=300"]
    made = make_synthetic.main(["--split", "train", *overrides])
    ds = Dataset(tmp_path / "data" / "train")
    assert list(made) == ["train"] and made["train"].frame_ids == ds.frame_ids
    assert not (tmp_path / "data" / "val").exists()
    assert len(ds) == 3 and len(set(ds.frame_ids)) == 3
    assert ds.info["seed"] == 7 and ds.info["frames"] == 3
    config = ml_collections.ConfigDict(ds.info["config"])
    assert config.num_humans == [1, 3] and config.lidar.num_azimuths == 300
    expected = generate_frame(dataset_frame_seed(7, 2), config)
    np.testing.assert_array_equal(ds[2].points, expected.points)
    # The split the trainer would open is this one; another seed is refused, not overwritten.
    config = default.get_config()
    config.input.update(dict(data_dir=str(tmp_path / "data"), train_frames=3, train_seed=7))
    config.input.synthetic.num_humans = (1, 3)
    config.input.synthetic.lidar.num_azimuths = 300
    assert inputs.open_split(config.input, "train", make_missing=False).frame_ids == ds.frame_ids
    with pytest.raises(ValueError, match="made with another seed"):
        make_synthetic.main(["--split", "train", *overrides, "--config.input.train_seed=8"])
    with pytest.raises(FileNotFoundError, match="nope: no such file"):
        make_synthetic.main(["--split", "train", *overrides, "--poses", str(tmp_path / "nope")])


def test_an_empty_street_gives_ground_only():
    bare = coarse(num_humans=(0, 0), curbs=False, buildings=False, vehicles=False, poles=False,
                  vegetation=False)
    frame = generate_synthetic_frame(5, bare)
    assert frame.record.num_boxes == 0 and frame.record.num_points > 10000
    assert np.all(frame.scan.primitive == GROUND)


def test_worker_processes_write_the_same_dataset(tmp_path):
    config = synthetic_config(num_humans=(1, 2), lidar=dict(num_azimuths=200))
    serial = inputs.make_dataset(str(tmp_path / "one"), 3, 4, config, workers=1)
    parallel = inputs.make_dataset(str(tmp_path / "two"), 3, 4, config, workers=2)
    assert serial.frame_ids == parallel.frame_ids and serial.info == parallel.info
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
