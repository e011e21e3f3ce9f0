"""The articulated human: joints inside the body, limb lengths kept by every pose, proportions from
stature, tight boxes."""

import numpy as np
import pytest

from voxelkp_jax.keypoints import NAMES
from voxelkp_jax.synthetic import synthetic_config
from voxelkp_jax.synthetic.body import (
    BodyShape,
    Pose,
    keypoint_array,
    skeleton,
    two_link,
)
from voxelkp_jax.synthetic.crowd import make_person, sample_shape
from voxelkp_jax.synthetic.labels import in_box, tight_box
from voxelkp_jax.synthetic.poses import POSE_KINDS, sample_pose
from voxelkp_jax.synthetic.primitives import Primitives, rot_x, rot_z
from voxelkp_jax.synthetic.solids import body_primitives

LIMBS = {"thigh": ("hip", "knee"), "shank": ("knee", "ankle"), "upper_arm": ("shoulder", "elbow"),
         "forearm": ("elbow", "wrist")}


def _people(kind, seeds=range(6)):
    for seed in seeds:
        rng = np.random.default_rng(seed)
        shape = sample_shape(synthetic_config(child_fraction=0.5), rng)
        yield make_person(kind, shape, rng.uniform(-20, 20, 2), rng.uniform(-np.pi, np.pi),
                          rng.uniform(-1, 1),
                          rng)


@pytest.mark.parametrize("kind", POSE_KINDS)
def test_keypoints_lie_inside_the_body_and_its_box(kind):
    for person in _people(kind):
        inside_solid = person.prims.contains(person.keypoints).any(axis=0)
        assert inside_solid.all(), [NAMES[k] for k in np.flatnonzero(~inside_solid)]
        assert in_box(person.keypoints, person.box).all()


@pytest.mark.parametrize("kind", POSE_KINDS)
def test_every_pose_keeps_the_limb_lengths(kind):
    for seed in range(6):
        rng = np.random.default_rng(seed)
        shape = sample_shape(synthetic_config(child_fraction=0.5), rng)
        joints = skeleton(shape, sample_pose(kind, shape, rng).pose)
        for limb, (a, b) in LIMBS.items():
            for side in ("left", "right"):
                length = np.linalg.norm(joints[f"{side}_{b}"] - joints[f"{side}_{a}"])
                assert length == pytest.approx(getattr(shape, limb), abs=1e-6), (kind, side, limb)


@pytest.mark.parametrize("stature", [1.0, 1.3, 1.75, 2.0])
def test_standing_proportions_follow_stature(stature):
    shape = BodyShape(stature=stature)
    joints = skeleton(shape, Pose(knee_flex=(0.0, 0.0), hip_abduction=(0.0, 0.0)))
    body = body_primitives(shape, joints)
    sole = min(joints["left_heel"][2], joints["left_toe"][2]) - 0.035 * shape.scale
    top = joints["head_center"][2] + shape.head_radii[2]
    assert top - sole == pytest.approx(stature, rel=0.01)
    assert (joints["left_ankle"][2] - sole) == pytest.approx(0.039 * stature, rel=1e-6)
    shoulder = (joints["left_shoulder"][2] - sole) / stature
    assert 0.76 <= shoulder <= 0.84  # adults 0.82, small children lower (bigger heads)
    assert joints["left_shoulder"][1] > 0 > joints["right_shoulder"][1]
    # Nose on the face: inside the head, close to its front surface, ahead of the head centre.
    head = Primitives.ellipsoid(joints["head_center"], shape.head_radii)
    assert head.contains(joints["nose"][None])[0, 0]
    local = (joints["nose"] - joints["head_center"]) / shape.head_radii
    assert 0.85 <= np.linalg.norm(local) <= 1.0 and local[0] > 0.8
    assert len(body) == 17  # head, neck, three torso ellipsoids, six segments per side


def test_children_have_relatively_larger_heads():
    child, adult = BodyShape(stature=1.1), BodyShape(stature=1.8)
    assert child.head_radii[2] / child.stature > 1.2 * adult.head_radii[2] / adult.stature


def test_two_link_reaches_and_clamps():
    mid, end = two_link((0, 0, 0), (0.3, 0.0, -0.6), 0.45, 0.45, (1, 0, 0))
    np.testing.assert_allclose(end, (0.3, 0.0, -0.6), atol=1e-12)
    assert np.linalg.norm(mid) == pytest.approx(0.45)
    assert np.linalg.norm(end - mid) == pytest.approx(0.45)
    assert mid[0] > 0.15  # bent towards the hint
    _, far = two_link((0, 0, 0), (0.0, 0.0, -3.0), 0.45, 0.45, (1, 0, 0))
    assert np.linalg.norm(far) == pytest.approx(0.9, abs=1e-3)


def test_cyclist_box_holds_the_bicycle():
    for person in _people("cycling"):
        assert person.box[3] > 1.3  # wheelbase plus wheels
        assert person.box[5] > 1.0
        forward = np.array([np.cos(person.box[6]), np.sin(person.box[6])])
        feet = person.keypoints[[11, 12], :2] - person.box[:2]
        assert np.all(np.abs(feet @ forward) < 0.5)  # feet on the pedals, near the middle


def test_tight_box_is_exact_for_known_shapes():
    sphere = Primitives.ellipsoid((1.0, 2.0, 3.0), (0.5, 0.5, 0.5))
    np.testing.assert_allclose(tight_box(sphere, 0.7), [1, 2, 3, 1, 1, 1, 0.7], atol=1e-12)
    block = Primitives.box((0.0, 0.0, 1.0), (2.0, 1.0, 0.5), rot_z(0.3))
    np.testing.assert_allclose(tight_box(block, 0.3), [0, 0, 1, 4, 2, 1, 0.3], atol=1e-12)
    # A tilted capsule against dense samples of its surface.
    capsule = Primitives.capsule((0.0, 0.0, 0.0), (1.0, 0.5, 1.0), 0.2)
    rng = np.random.default_rng(0)
    s, u = rng.random(200000), rng.normal(size=(200000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surface = s[:, None] * np.array([1.0, 0.5, 1.0]) + 0.2 * u
    box = tight_box(capsule, 0.4)
    c, sn = np.cos(0.4), np.sin(0.4)
    local = (surface - box[:3]) @ np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(np.abs(local).max(axis=0), box[3:6] / 2, atol=2e-3)
    assert np.all(np.abs(local) <= box[3:6] / 2 + 1e-9)


def test_half_extents_match_rotated_ellipsoid_and_cylinder_samples():
    rot = rot_z(0.5) @ rot_x(0.8)
    ell = Primitives.ellipsoid((0, 0, 0), (0.3, 0.6, 0.9), rot)
    cyl = Primitives.cylinder((0, 0, 0), (0.4, -0.2, 0.9), 0.25)
    rng = np.random.default_rng(1)
    u = rng.normal(size=(200000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ell_pts = (u * (0.3, 0.6, 0.9)) @ rot.T
    np.testing.assert_allclose(ell.half_extents_along(np.eye(3))[0], np.abs(ell_pts).max(axis=0),
                               atol=2e-3)
    axis = np.array([0.4, -0.2, 0.9])
    ring = u - (u @ axis)[:, None] * axis / (axis @ axis)
    ring = 0.25 * ring / np.linalg.norm(ring, axis=1, keepdims=True)
    cyl_pts = np.concatenate([ring, ring + axis]) - axis / 2
    np.testing.assert_allclose(cyl.half_extents_along(np.eye(3))[0], np.abs(cyl_pts).max(axis=0),
                               atol=2e-3)


def test_keypoint_array_order():
    joints = skeleton(BodyShape(), Pose())
    kp = keypoint_array(joints)
    assert kp.shape == (14, 3)
    np.testing.assert_array_equal(kp[13], joints["head_center"])
    np.testing.assert_array_equal(kp[11], joints["left_ankle"])


def test_shape_rejects_bad_values():
    with pytest.raises(ValueError, match="stature"):
        BodyShape(stature=3.0)
    with pytest.raises(ValueError, match="bag"):
        BodyShape(bag="suitcase")
