"""The solid body around a skeleton: capsule limbs between the joints, ellipsoid trunk and head,
clothing and bags, in the body frame."""

from __future__ import annotations

import numpy as np

from voxelkp_jax.synthetic.body import SIDES, SOLE_RADIUS, BodyShape, unit
from voxelkp_jax.synthetic.primitives import Primitives, rot_y


def trunk_rotation(joints: dict[str, np.ndarray]) -> np.ndarray:
    """[3, 3] trunk axes as columns: forward, left (across the shoulders), up (along the spine)."""
    up = unit(joints["neck"] - joints["pelvis"])
    left = joints["left_shoulder"] - joints["right_shoulder"]
    left = unit(left - np.dot(left, up) * up)
    return np.stack([np.cross(left, up), left, up], axis=1)


def head_rotation(shape: BodyShape, joints: dict[str, np.ndarray], trunk: np.ndarray) -> np.ndarray:
    """[3, 3] head axes as columns, from the nose direction (which sits below the head's forward
    axis) and the trunk's left; the trunk's axes where the nose gives no direction."""
    rx, _, rz = shape.head_radii
    gaze = joints["nose"] - joints["head_center"]
    left = trunk[:, 1] - np.dot(trunk[:, 1], unit(gaze)) * unit(gaze)
    if np.linalg.norm(gaze) < 1e-6 or np.linalg.norm(left) < 1e-6:
        return trunk
    forward, left = unit(gaze), unit(left)
    along_nose = np.stack([forward, left, np.cross(forward, left)], axis=1)
    return along_nose @ rot_y(np.arctan2(0.25 * rz, 0.9 * rx)).T


def body_primitives(shape: BodyShape, joints: dict[str, np.ndarray]) -> Primitives:
    """The solid body around `joints` (capsules, ellipsoids, clothing, bags), in the body frame.

    Everything follows the joints: limbs are capsules between them, the trunk ellipsoids lie along
    pelvis-neck turned with the shoulders, the head is centred on head_center facing the nose.
    """
    s, j = shape, joints
    thick = s.scale * s.bulk * (1.0 + s.looseness)  # girth of clothed torso and limbs
    torso_rot = trunk_rotation(j)
    spine = j["neck"] - j["pelvis"]
    head_rot = head_rotation(s, j, torso_rot)
    chin = j["head_center"] - head_rot[:, 2] * 0.6 * s.head_radii[2]
    parts = [
        Primitives.ellipsoid(j["head_center"], s.head_radii, head_rot, s.skin),
        Primitives.capsule(j["neck"], chin, 0.055 * s.scale, s.skin),
    ]
    # Chest, abdomen and pelvis: (height up the spine, semi-axes at unit girth, reflectivity).
    for up, radii, reflectivity in ((0.72, (0.115, 0.17, 0.19), s.top),
                                    (0.38, (0.11, 0.15, 0.15), s.top),
                                    (0.03, (0.11, 0.165, 0.12), s.bottom)):
        parts.append(Primitives.ellipsoid(j["pelvis"] + up * spine, np.array(radii) * thick,
                                          torso_rot, reflectivity))
    # Limb segments: (from joint, to joint, radius at unit girth, clothed, reflectivity).
    segments = (("shoulder", "elbow", 0.045, True, s.top), ("elbow", "wrist", 0.037, True, s.top),
                ("wrist", "hand", 0.028, False, s.skin), ("hip", "knee", 0.075, True, s.bottom),
                ("knee", "ankle", 0.052, True, s.bottom), ("heel", "toe", SOLE_RADIUS, False, 0.12))
    for side in SIDES:
        for a, b, radius, clothed, reflectivity in segments:
            girth = thick if clothed else s.scale
            parts.append(Primitives.capsule(j[f"{side}_{a}"], j[f"{side}_{b}"], radius * girth,
                                            reflectivity))
    if s.coat:
        top = j["pelvis"] + 0.15 * spine
        hem = j["pelvis"] + 1.15 * (0.5 * (j["left_knee"] + j["right_knee"]) - j["pelvis"])
        half_length = 0.5 * np.linalg.norm(hem - top) + 0.02
        radii = (0.16 * thick, 0.21 * thick, half_length)
        parts.append(Primitives.ellipsoid(0.5 * (top + hem), radii, _aligned(hem - top, torso_rot),
                                          s.bottom))
    parts += _bag(s, j, torso_rot, spine, thick)
    return Primitives.concat(parts)


def _aligned(axis: np.ndarray, reference_rot: np.ndarray) -> np.ndarray:
    """A rotation whose z column is along `axis` and whose x column stays near the reference's x."""
    z = axis / np.linalg.norm(axis)
    x = reference_rot[:, 0] - np.dot(reference_rot[:, 0], z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _bag(s: BodyShape, j, torso_rot, spine, girth) -> list[Primitives]:
    if s.bag == "backpack":
        back = j["pelvis"] + 0.65 * spine - torso_rot[:, 0] * (0.115 * girth + 0.07 * s.scale)
        return [Primitives.box(back, np.array([0.07, 0.15, 0.2]) * s.scale, torso_rot, 0.25)]
    if s.bag == "shoulder_bag":
        at = j["pelvis"] + torso_rot @ np.array([0.0, 0.19 * girth, 0.05 * s.scale])
        return [Primitives.ellipsoid(at, np.array([0.13, 0.05, 0.12]) * s.scale, torso_rot, 0.2)]
    if s.bag == "hand_bag":
        at = j["right_hand"] + np.array([0.0, 0.0, -0.13 * s.scale])
        return [Primitives.box(at, np.array([0.15, 0.04, 0.13]) * s.scale, torso_rot, 0.3)]
    return []
