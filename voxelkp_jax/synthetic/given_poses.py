"""Poses given from outside (motion capture, another generator): checked, then turned into the
body-frame skeleton of a person so the usual body is built around the given joints.

A given pose is [14, 3] keypoints in the project order (`voxelkp_jax.keypoints.NAMES`), metres,
z up, at any position and heading. It is moved to the body frame (pelvis = mid-hip at the origin,
facing +x as told by the hips and shoulders), then scaled uniformly so that its bones (thighs,
shanks, upper arms, forearms, pelvis-to-neck) add up to those of the drawn body.
"""

from __future__ import annotations

import numpy as np

from voxelkp_jax.keypoints import NAMES, NUM_KEYPOINTS
from voxelkp_jax.synthetic.body import SIDES, BodyShape, add_hands, foot_points
from voxelkp_jax.synthetic.primitives import rot_z

_SLOT = {name: k for k, name in enumerate(NAMES)}
_LIMBS = (("hip", "knee", "thigh"), ("knee", "ankle", "shank"),
          ("shoulder", "elbow", "upper_arm"), ("elbow", "wrist", "forearm"))


def check_poses(poses) -> np.ndarray:
    """[P, 14, 3] float64 copy of `poses`, or ValueError saying what is wrong with them."""
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] != (NUM_KEYPOINTS, 3) or poses.shape[0] < 1:
        raise ValueError(f"poses must be [P, {NUM_KEYPOINTS}, 3] keypoints with P >= 1, "
                         f"got shape {poses.shape}")
    if not np.issubdtype(poses.dtype, np.number):
        raise ValueError(f"poses must be numbers, got dtype {poses.dtype}")
    poses = poses.astype(np.float64)
    bad = ~np.isfinite(poses).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{int(bad.sum())} of {len(poses)} poses have NaN or infinite "
                         f"coordinates (first: pose {int(np.flatnonzero(bad)[0])})")
    lengths = np.stack([_bone_lengths(p) for p in poses])
    short = (lengths < 1e-3).any(axis=1)
    if short.any():
        raise ValueError(f"{int(short.sum())} poses have a bone or the hip or shoulder width "
                         f"shorter than 1 mm (first: pose {int(np.flatnonzero(short)[0])}); "
                         "give every keypoint its own position")
    return poses


def _bone_lengths(keypoints: np.ndarray) -> np.ndarray:
    """[10] limb lengths (per side), pelvis-to-neck, hip width and shoulder width."""
    k = {name: keypoints[slot] for name, slot in _SLOT.items()}
    limbs = [np.linalg.norm(k[f"{side}_{b}"] - k[f"{side}_{a}"])
             for a, b, _ in _LIMBS for side in SIDES]
    mid_hip = 0.5 * (k["left_hip"] + k["right_hip"])
    mid_shoulder = 0.5 * (k["left_shoulder"] + k["right_shoulder"])
    return np.array(limbs + [np.linalg.norm(mid_shoulder - mid_hip),
                             np.linalg.norm(k["left_hip"] - k["right_hip"]),
                             np.linalg.norm(k["left_shoulder"] - k["right_shoulder"])])


def scale_to_body(shape: BodyShape, keypoints: np.ndarray) -> float:
    """The factor that makes the pose's limbs and trunk add up to the body's."""
    body = 2 * sum(getattr(shape, limb) for _, _, limb in _LIMBS) + shape.torso
    return float(body / _bone_lengths(keypoints)[:9].sum())


def given_skeleton(shape: BodyShape, keypoints: np.ndarray) -> dict[str, np.ndarray]:
    """Body-frame joints (the 14 keypoints and the helpers `body.skeleton` gives) of a given pose.

    Feet point forward (the pose carries no foot direction); hands continue the forearms.
    """
    k = np.asarray(keypoints, float)
    pelvis = 0.5 * (k[_SLOT["left_hip"]] + k[_SLOT["right_hip"]])
    left = (k[_SLOT["left_hip"]] - k[_SLOT["right_hip"]]
            + k[_SLOT["left_shoulder"]] - k[_SLOT["right_shoulder"]])
    if np.hypot(left[0], left[1]) < 1e-6:  # lying along the view: keep the given heading
        left = np.array([0.0, 1.0, 0.0])
    facing = np.arctan2(-left[0], left[1])  # forward is left turned by -90 degrees
    local = scale_to_body(shape, k) * (k - pelvis) @ rot_z(-facing).T
    joints = {name: local[slot] for name, slot in _SLOT.items()}
    joints["pelvis"] = np.zeros(3)
    joints["neck"] = 0.5 * (joints["left_shoulder"] + joints["right_shoulder"])
    for side in SIDES:
        joints[f"{side}_heel"], joints[f"{side}_toe"] = foot_points(
            shape, joints[f"{side}_ankle"], np.array([1.0, 0.0, 0.0]))
    add_hands(shape, joints)
    return joints
