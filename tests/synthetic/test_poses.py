"""The pose repertoire: joint angles on hand-made poses, joint limits of every activity, running
arms in phase with the legs and growing with speed, determinism, the report's pose summary."""

import numpy as np
import pytest

from experiments import synthetic_report
from voxelkp_jax.keypoints import NAMES
from voxelkp_jax.synthetic import synthetic_config
from voxelkp_jax.synthetic.body import BodyShape, keypoint_array, skeleton
from voxelkp_jax.synthetic.diversity import (
    angle_percentiles,
    limb_angles,
    repertoire_summary,
    sample_repertoire,
)
from voxelkp_jax.synthetic.gaits import run_pose
from voxelkp_jax.synthetic.poses import POSE_KINDS
from voxelkp_jax.synthetic.primitives import rot_x, rot_z

K = {name: k for k, name in enumerate(NAMES)}


def _hand_made() -> np.ndarray:
    """Left arm hanging with the forearm level (elbow 90, elevation 0), right arm level out to the
    side with the forearm up (elbow 90, elevation 90); left knee straight, right thigh level with
    the shank down (knee 90); upright trunk."""
    at = {"left_shoulder": (0, 0.2, 1.4), "left_elbow": (0, 0.2, 1.1),
          "left_wrist": (0.3, 0.2, 1.1), "right_shoulder": (0, -0.2, 1.4),
          "right_elbow": (0, -0.5, 1.4), "right_wrist": (0, -0.5, 1.7), "left_hip": (0, 0.1, 0.9),
          "left_knee": (0, 0.1, 0.5),
          "left_ankle": (0, 0.1, 0.1), "right_hip": (0, -0.1, 0.9), "right_knee": (0.4, -0.1, 0.9),
          "right_ankle": (0.4, -0.1, 0.5), "nose": (0.1, 0, 1.6), "head_center": (0, 0, 1.6)}
    return np.array([at[name] for name in NAMES], float)


def test_limb_angles_on_a_hand_made_pose_in_any_placement():
    pose = _hand_made()
    moved = pose @ (rot_z(1.1) @ rot_x(0.4)).T + (3.0, -7.0, 0.5)
    for kp in (pose, moved):
        a = limb_angles(kp)
        np.testing.assert_allclose(a["elbow_flexion"], [90, 90], atol=1e-9)
        np.testing.assert_allclose(a["knee_flexion"], [0, 90], atol=1e-9)
        np.testing.assert_allclose(a["arm_elevation"], [0, 90], atol=1e-9)
    assert limb_angles(pose)["trunk_lean"] == pytest.approx(0.0, abs=1e-9)
    assert limb_angles(moved)["trunk_lean"] == pytest.approx(np.degrees(0.4))


def test_arm_elevation_follows_the_trunk_and_reaches_180_overhead():
    pose = _hand_made()
    lean = pose.copy()
    for name in ("left_shoulder", "right_shoulder"):  # trunk leaning 45 degrees forward
        lean[K[name]] += (0.5, 0.0, 0.0)
    lean[K["left_elbow"]] = lean[K["left_shoulder"]] - (0.3, 0.0, 0.3)  # along the trunk, down
    lean[K["right_elbow"]] = lean[K["right_shoulder"]] + (0.3, 0.0, 0.3)  # along it, up
    a = limb_angles(lean)
    assert a["trunk_lean"] == pytest.approx(45.0)
    np.testing.assert_allclose(a["arm_elevation"], [0, 180], atol=1e-6)
    stacked = limb_angles(np.stack([pose, lean]))
    assert stacked["elbow_flexion"].shape == (2, 2) and stacked["trunk_lean"].shape == (2,)
    p10, p50, p90 = angle_percentiles(np.stack([pose, pose]))["knee_flexion"]
    assert (p10, p50, p90) == pytest.approx((0.0, 45.0, 90.0))  # of 0, 0, 90, 90
    with pytest.raises(ValueError, match="14, 3"):
        limb_angles(np.zeros((13, 3)))


def _trunk_axes(kp: np.ndarray):
    up = kp[..., [1, 2], :].mean(-2) - kp[..., [7, 8], :].mean(-2)
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    left = kp[..., 1, :] - kp[..., 2, :]
    forward = np.cross(left, up)
    return forward / np.linalg.norm(forward, axis=-1, keepdims=True), up


@pytest.mark.parametrize("kind", POSE_KINDS)
def test_joint_limits_are_anatomical(kind):
    poses = sample_repertoire(kind, 60, seed=3)
    a = limb_angles(poses)
    assert a["elbow_flexion"].max() <= 150.0 + 1e-6 and a["knee_flexion"].max() <= 150.0 + 1e-6
    # Knees bend only backwards: thigh x shank points to the body's left (hips give the axis).
    hip_axis = poses[:, 7] - poses[:, 8]
    for side, (hip, knee, ankle) in enumerate(((7, 9, 11), (8, 10, 12))):
        bend = np.cross(poses[:, knee] - poses[:, hip], poses[:, ankle] - poses[:, knee])
        flexed = a["knee_flexion"][:, side] > 1.0
        assert np.all(np.sum(bend * hip_axis, axis=-1)[flexed] > 0), kind
    # Shoulders within reach: an upper arm goes at most 60 degrees behind the trunk's plane.
    forward, _ = _trunk_axes(poses)
    for shoulder, elbow in ((1, 3), (2, 4)):
        arm = poses[:, elbow] - poses[:, shoulder]
        arm /= np.linalg.norm(arm, axis=-1, keepdims=True)
        behind = np.degrees(np.arcsin(np.clip(-np.sum(arm * forward, axis=-1), -1, 1)))
        assert behind.max() <= 60.0, (kind, behind.max())


def test_runners_swing_the_arm_opposite_the_leading_leg_with_bent_elbows():
    shape, rng = BodyShape(), np.random.default_rng(0)
    poses = np.stack([keypoint_array(skeleton(shape, run_pose(rng, rng.random(), t).pose))
                      for t in np.linspace(0, 1, 40, endpoint=False)])
    legs = poses[:, K["left_knee"], 0] - poses[:, K["right_knee"], 0]
    arms = poses[:, K["left_elbow"], 0] - poses[:, K["right_elbow"], 0]
    clear = (np.abs(legs) > 0.1) & (np.abs(arms) > 0.05)
    assert clear.sum() >= 20 and np.all(np.sign(legs[clear]) == -np.sign(arms[clear]))
    elbows = limb_angles(poses)["elbow_flexion"]
    assert elbows.min() > 65 and elbows.max() < 125
    assert 80 <= np.median(elbows) <= 110


def test_faster_runs_have_longer_strides_higher_knees_and_more_lean():
    shape = BodyShape()

    def measures(speed):
        rng = np.random.default_rng(1)
        kp = np.stack([keypoint_array(skeleton(shape, run_pose(rng, speed, t).pose))
                       for t in np.linspace(0, 1, 40, endpoint=False)])
        a = limb_angles(kp)
        stride = np.abs(kp[:, K["left_ankle"], 0] - kp[:, K["right_ankle"], 0]).max()
        return stride, a["knee_flexion"].max(), np.median(a["trunk_lean"])

    jog, sprint = measures(0.0), measures(1.0)
    assert all(fast > slow for fast, slow in zip(sprint, jog, strict=True)), (jog, sprint)
    assert sprint[1] > 115 and jog[1] < 100


def test_the_repertoire_is_deterministic_and_varied():
    a, b = sample_repertoire("waving", 5, seed=7), sample_repertoire("waving", 5, seed=7)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, sample_repertoire("waving", 5, seed=8))
    walking = angle_percentiles(sample_repertoire("walking", 80, seed=0))
    running = angle_percentiles(sample_repertoire("running", 80, seed=0))
    assert 10 <= walking["elbow_flexion"][1] <= 40 and 80 <= running["elbow_flexion"][1] <= 110
    assert running["knee_flexion"][2] > walking["knee_flexion"][2]


def test_synthetic_report_prints_the_pose_repertoire(capsys):
    summary = repertoire_summary(synthetic_config(), count=20, seed=0)
    synthetic_report.print_poses(summary)
    printed = capsys.readouterr().out
    assert set(summary) == set(POSE_KINDS)
    assert sum(row["share"] for row in summary.values()) == pytest.approx(1.0)
    for kind, row in summary.items():
        p10, p50, p90 = row["elbow_flexion"]
        assert 0 <= p10 <= p50 <= p90 <= 150
        cells = "/".join(f"{v:.0f}" for v in row["elbow_flexion"])
        line = next(line for line in printed.splitlines() if line.startswith(f"| {kind} "))
        assert [c.strip() for c in line.strip("|").split("|")][:3] == [
            kind, f"{100 * row['share']:.0f} %", cells]
