"""Poses given from outside: they come back as the labels (up to the placement: a uniform scale, a
turn about z and a shift), the body is built around them, bad arrays are refused, the dataset
command takes them from a file."""

import numpy as np
import pytest

from experiments import make_synthetic
from voxelkp_jax.data.frame import HUMAN, Dataset
from voxelkp_jax.keypoints import NAMES
from voxelkp_jax.synthetic import (
    generate_synthetic_frame,
    synthetic_config,
)
from voxelkp_jax.synthetic.body import BodyShape, Pose, keypoint_array, skeleton
from voxelkp_jax.synthetic.crowd import GIVEN, make_person
from voxelkp_jax.synthetic.diversity import sample_repertoire
from voxelkp_jax.synthetic.given_poses import check_poses, given_skeleton
from voxelkp_jax.synthetic.lidar import lidar_config, scan
from voxelkp_jax.synthetic.primitives import CAPSULE, ELLIPSOID, rot_z
from voxelkp_jax.synthetic.raycast import Ground
from voxelkp_jax.synthetic.solids import body_primitives

COARSE = synthetic_config(num_humans=(5, 7), lidar=dict(num_azimuths=600))
LIMBS = ((1, 3), (3, 5), (2, 4), (4, 6), (7, 9), (9, 11), (8, 10), (10, 12))
BONES_FOR_SCALE = LIMBS  # plus mid-hip to mid-shoulder


def _motion_capture(count: int = 6) -> np.ndarray:
    """Poses unlike the generator's own: other proportions, jittered joints, anywhere, any
    heading."""
    rng = np.random.default_rng(42)
    kinds = ("running", "waving", "bending", "jumping", "carrying", "playing")
    poses = np.concatenate([sample_repertoire(k, 1, seed=i) for i, k in enumerate(kinds)])[:count]
    poses = poses * rng.uniform(0.8, 1.25, (count, 1, 3)) + rng.normal(0, 0.015, poses.shape)
    turns = np.stack([rot_z(a) for a in rng.uniform(-np.pi, np.pi, count)])
    return np.einsum("pij,pkj->pki", turns, poses) + rng.uniform(-30, 30, (count, 1, 3))


def _similarity(src: np.ndarray, dst: np.ndarray):
    """(scale, rotation, shift) minimising |scale * rotation @ src + shift - dst| (Umeyama)."""
    xs, ys = src - src.mean(0), dst - dst.mean(0)
    u, sv, vt = np.linalg.svd(ys.T @ xs / len(src))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    scale = np.trace(np.diag(sv) @ d) / np.mean(np.sum(xs ** 2, axis=1))
    return scale, rot, dst.mean(0) - scale * rot @ src.mean(0)


def _bone_sum(kp: np.ndarray) -> float:
    trunk = np.linalg.norm(kp[[1, 2]].mean(0) - kp[[7, 8]].mean(0))
    return trunk + sum(np.linalg.norm(kp[b] - kp[a]) for a, b in BONES_FOR_SCALE)


def test_given_poses_come_back_as_the_labels():
    poses = _motion_capture()
    frame = generate_synthetic_frame(3, COARSE, poses)
    humans = np.flatnonzero(frame.record.box_class == HUMAN)
    assert len(humans) >= 3 and set(frame.pose_kind[humans]) == {GIVEN}
    for i in humans:
        given, label = poses[frame.pose_index[i]], frame.true_keypoints[i].astype(np.float64)
        scale, rot, shift = _similarity(given, label)
        np.testing.assert_allclose(scale * given @ rot.T + shift, label, atol=2e-5)
        assert rot[2, 2] == pytest.approx(1.0, abs=1e-9)  # turned about the vertical only
        body = BodyShape(stature=float(frame.stature[i]))
        thigh_to_forearm = 2 * (body.thigh + body.shank + body.upper_arm + body.forearm)
        assert _bone_sum(label) == pytest.approx(thigh_to_forearm + body.torso, rel=1e-5)
        labelled = frame.record.visibility[i] > 0
        np.testing.assert_array_equal(frame.record.keypoints[i][labelled], label[labelled])
    again = generate_synthetic_frame(3, COARSE, poses)
    np.testing.assert_array_equal(again.record.points, frame.record.points)
    np.testing.assert_array_equal(again.true_keypoints, frame.true_keypoints)


def _surface_distance(points: np.ndarray, prims) -> np.ndarray:
    """[N] distance (negative inside) from points to the nearest capsule or ellipsoid surface;
    first-order for ellipsoids, which is exact on the surface."""
    best = np.full(len(points), np.inf)
    for p in range(len(prims)):
        if prims.kind[p] == CAPSULE:
            a, b, r = prims.p0[p], prims.p1[p], prims.size[p, 0]
            s = np.clip((points - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
            d = np.linalg.norm(points - a - s[:, None] * (b - a), axis=1) - r
        else:
            assert prims.kind[p] == ELLIPSOID
            m = prims.rot[p].T / prims.size[p][:, None]  # body -> unit-sphere coordinates
            q = (points - prims.p0[p]) @ m.T
            g = np.linalg.norm(q, axis=1)
            grad = np.linalg.norm((q / g[:, None]) @ m, axis=1)
            d = (g - 1.0) / grad
        best = np.where(np.abs(d) < np.abs(best), d, best)
    return best


def test_points_lie_on_the_body_built_around_the_given_joints():
    rng = np.random.default_rng(5)
    shape = BodyShape(stature=1.65, bulk=1.1)
    person = make_person(GIVEN, shape, (7.0, 2.0), 0.7, 0.0, rng,
                         given_pose=_motion_capture()[0], pose_index=0)
    kp, prims = person.keypoints, person.prims
    for a, b in LIMBS:  # each limb is a capsule from one given joint to the next
        ends = np.concatenate([prims.p0, prims.p1], axis=1)
        match = np.all(np.abs(ends - np.concatenate([kp[a], kp[b]])) < 1e-9, axis=1)
        assert np.sum(match & (prims.kind == CAPSULE)) == 1, (NAMES[a], NAMES[b])
    lidar = lidar_config(drop_base=0.0, drop_far=0.0)
    result = scan(lidar, prims.with_owner(0), Ground(), rng)
    own = result.points[result.owner == 0, :3].astype(np.float64)
    assert len(own) > 300
    gap = np.abs(_surface_distance(own, prims))
    assert np.median(gap) < lidar.range_noise and np.quantile(gap, 0.99) < 4 * lidar.range_noise


def test_a_generated_pose_given_back_rebuilds_the_same_body():
    shape = BodyShape(stature=1.8, bulk=1.2, coat=True, bag="backpack")
    pose = Pose(lean=0.3, neck_pitch=0.2, hip_flex=(0.5, -0.2), knee_flex=(0.3, 0.8),
                shoulder_flex=(-0.4, 0.6), elbow_flex=(1.4, 1.7))
    joints = skeleton(shape, pose)
    moved = 1.3 * keypoint_array(joints) @ rot_z(2.0).T + (10.0, -4.0, 0.3)
    again = given_skeleton(shape, moved)
    for name in joints:
        np.testing.assert_allclose(again[name], joints[name], atol=1e-9, err_msg=name)
    a, b = body_primitives(shape, joints), body_primitives(shape, again)
    for field in ("kind", "p0", "p1", "rot", "size"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-9)


def test_bad_pose_arrays_are_refused_with_the_reason():
    good = _motion_capture(2)
    with pytest.raises(ValueError, match=r"\[P, 14, 3\]"):
        check_poses(good[0])
    with pytest.raises(ValueError, match=r"\[P, 14, 3\]"):
        check_poses(good[:, :13])
    nan = good.copy()
    nan[1, 4, 2] = np.nan
    with pytest.raises(ValueError, match="NaN.*pose 1"):
        check_poses(nan)
    flat = good.copy()
    flat[0, 5] = flat[0, 3]  # wrist on the elbow
    with pytest.raises(ValueError, match="shorter than 1 mm.*pose 0"):
        check_poses(flat)
    with pytest.raises(ValueError, match="numbers"):
        check_poses(np.full((1, 14, 3), "x"))


def test_make_synthetic_draws_people_in_poses_from_a_file(tmp_path):
    poses = _motion_capture(3)
    np.save(tmp_path / "poses.npy", poses)

    def make(folder, *extra):
        return make_synthetic.main(["--split", "train", f"--config.input.data_dir={folder}",
                                    "--config.input.train_frames=2",
                                    "--config.input.synthetic.num_humans=(2, 3)",
                                    "--config.input.synthetic.lidar.num_azimuths=300", *extra])

    make(tmp_path / "ds", "--poses", str(tmp_path / "poses.npy"))
    info = Dataset(tmp_path / "ds" / "train").info["poses"]
    assert info["count"] == 3 and info["file"].endswith("poses.npy") and len(info["sha256"]) == 64
    poses[0, 0, 0] = np.inf
    np.save(tmp_path / "bad.npy", poses)
    with pytest.raises(ValueError, match="--poses .*bad.npy.*infinite"):
        make(tmp_path / "x", "--poses", str(tmp_path / "bad.npy"))
    with pytest.raises(FileNotFoundError, match="no such file"):
        make(tmp_path / "x", "--poses", str(tmp_path / "missing.npy"))
