"""An articulated human: body proportions from stature, joint positions from a pose (the solids
around them are in `solids`).

Body frame: x forward, y left, z up, origin at the pelvis (mid-point of the hip joints). Segment
lengths follow anthropometric ratios of stature (Drillis and Contini); children get relatively
larger heads and shorter legs. The 14 keypoints are joint centres inside the solids: shoulders,
elbows, wrists, hips, knees and ankles at the ends of their limb capsules, the head centre at the
middle of the head ellipsoid (between the ears) and the nose just inside the face surface.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from voxelkp_jax.keypoints import NAMES
from voxelkp_jax.synthetic.primitives import rot_x, rot_y, rot_z

ADULT_STATURE = 1.75
SIDES = {"left": 1.0, "right": -1.0}


@dataclasses.dataclass(frozen=True)
class BodyShape:
    """Who is being drawn.

    Attributes:
      stature: standing height in metres (about 1.0 for a small child to 2.0 for a tall adult).
      bulk: girth factor of torso and limbs (1 = average build).
      looseness: extra girth of clothing on torso and legs, 0 (tight) to 0.3 (baggy).
      coat: a long coat or skirt that hides the thighs.
      bag: "none", "backpack", "shoulder_bag" or "hand_bag".
      skin, top, bottom: reflectivity of skin, upper-body and lower-body clothing.
    """

    stature: float = ADULT_STATURE
    bulk: float = 1.0
    looseness: float = 0.0
    coat: bool = False
    bag: str = "none"
    skin: float = 0.35
    top: float = 0.3
    bottom: float = 0.2

    def __post_init__(self):
        if not 0.8 <= self.stature <= 2.3:
            raise ValueError(f"stature {self.stature} m is outside the supported 0.8..2.3 m")
        if self.bag not in ("none", "backpack", "shoulder_bag", "hand_bag"):
            raise ValueError(f"unknown bag {self.bag!r}")

    @property
    def scale(self) -> float:
        return self.stature / ADULT_STATURE

    @property
    def head_radii(self) -> np.ndarray:
        """Semi-axes (depth, width, height) of the head: heads grow slower than bodies."""
        return np.array([0.100, 0.078, 0.114]) * self.scale ** 0.45

    @property
    def ankle_height(self) -> float:
        return 0.039 * self.stature

    @property
    def hip_height(self) -> float:
        childlike = np.clip((ADULT_STATURE - self.stature) / 0.75, 0.0, 1.0)
        return (0.51 - 0.04 * childlike) * self.stature

    @property
    def thigh(self) -> float:
        return 0.5 * (self.hip_height - self.ankle_height)

    @property
    def shank(self) -> float:
        return 0.5 * (self.hip_height - self.ankle_height)

    @property
    def neck(self) -> float:
        return 0.05 * self.stature

    @property
    def shoulder_height(self) -> float:
        return self.stature - 2.0 * self.head_radii[2] - self.neck

    @property
    def torso(self) -> float:
        return self.shoulder_height - self.hip_height

    @property
    def shoulder_half(self) -> float:
        return 0.115 * self.stature * np.sqrt(self.bulk)

    @property
    def hip_half(self) -> float:
        return 0.06 * self.stature * np.sqrt(self.bulk)

    @property
    def upper_arm(self) -> float:
        return 0.186 * self.stature

    @property
    def forearm(self) -> float:
        return 0.146 * self.stature

    @property
    def hand(self) -> float:
        return 0.09 * self.stature

    @property
    def foot(self) -> float:
        return 0.152 * self.stature


SOLE_RADIUS = 0.035  # of the heel-toe capsule, at unit scale: the sole sits this far below it
ELBOW_MAX_FLEX = np.deg2rad(150.0)
KNEE_MAX_FLEX = np.deg2rad(150.0)


@dataclasses.dataclass(frozen=True)
class Pose:
    """Joint angles in radians; per-side tuples are (left, right).

    Legs swing in the sagittal plane of the body frame and arms in that of the trunk (positive
    flexion brings the limb forward); both spread sideways by their abduction; elbows and knees
    flex forward and back respectively from straight (0). Targets and hints are per side, in the
    body frame, and override the angles of their limb: `ankle_targets` / `wrist_targets` entries
    ([3] or None) place the ankle / wrist by two-link inverse kinematics (feet on pedals, hands on
    a handlebar or at the ear), the knee / elbow bending towards `elbow_hints` (or a default: knees
    forward, elbows back, out and down).
    """

    lean: float = 0.0
    twist: float = 0.0
    neck_pitch: float = 0.0
    hip_flex: tuple[float, float] = (0.0, 0.0)
    hip_abduction: tuple[float, float] = (0.03, 0.03)
    knee_flex: tuple[float, float] = (0.05, 0.05)
    foot_pitch: tuple[float, float] = (0.0, 0.0)
    shoulder_flex: tuple[float, float] = (0.0, 0.0)
    shoulder_abduction: tuple[float, float] = (0.12, 0.12)
    elbow_flex: tuple[float, float] = (0.2, 0.2)
    ankle_targets: tuple = (None, None)
    wrist_targets: tuple = (None, None)
    elbow_hints: tuple = (None, None)


def _sagittal(angle: float) -> np.ndarray:
    """Unit vector hanging straight down at angle 0, swung forward (+x) by positive angles."""
    return np.array([np.sin(angle), 0.0, -np.cos(angle)])


def two_link(root, target, l1: float, l2: float, bend,
             max_flex: float = np.pi) -> tuple[np.ndarray, np.ndarray]:
    """(middle joint, end joint) of a two-segment limb reaching from `root` towards `target`.

    The middle joint bends towards `bend`, by at most `max_flex` from straight; a target out of
    that reach is approached along the straight line.
    """
    root, target, bend = (np.asarray(v, float) for v in (root, target, bend))
    gap = target - root
    dist = float(np.linalg.norm(gap))
    u = gap / max(dist, 1e-9)
    folded = np.sqrt(max(l1 ** 2 + l2 ** 2 + 2 * l1 * l2 * np.cos(max_flex), 0.0))
    dist = float(np.clip(dist, max(folded, abs(l1 - l2)) + 1e-4, l1 + l2 - 1e-4))
    along = (l1 ** 2 - l2 ** 2 + dist ** 2) / (2 * dist)
    across = np.sqrt(max(l1 ** 2 - along ** 2, 0.0))
    perp = bend - np.dot(bend, u) * u
    perp /= max(np.linalg.norm(perp), 1e-9)
    return root + along * u + across * perp, root + dist * u


def foot_points(shape: BodyShape, ankle: np.ndarray, forward: np.ndarray):
    """(heel, toe) [3] of a foot whose sole runs along the unit vector `forward` below `ankle`."""
    sole = np.array([0.0, 0.0, -(shape.ankle_height - SOLE_RADIUS * shape.scale)])
    return (ankle + sole - 0.22 * shape.foot * forward, ankle + sole + 0.7 * shape.foot * forward)


def skeleton(shape: BodyShape, pose: Pose) -> dict[str, np.ndarray]:
    """Joint positions [3] in the body frame: the 14 keypoints plus the helpers the geometry needs.

    Helpers: pelvis, neck (mid-shoulder), {side}_heel, {side}_toe, {side}_hand (finger tips).
    """
    s = shape
    j: dict[str, np.ndarray] = {"pelvis": np.zeros(3)}
    torso_rot = rot_z(pose.twist) @ rot_y(pose.lean)
    j["neck"] = torso_rot @ np.array([0.0, 0.0, s.torso])
    head_rot = torso_rot @ rot_y(pose.neck_pitch)
    rx, _, rz = s.head_radii
    j["head_center"] = j["neck"] + head_rot @ np.array([0.01 * s.scale, 0.0, s.neck + rz])
    j["nose"] = j["head_center"] + head_rot @ np.array([0.9 * rx, 0.0, -0.25 * rz])
    for i, (side, sign) in enumerate(SIDES.items()):
        hip = np.array([0.0, sign * s.hip_half, 0.0])
        spread = rot_x(sign * pose.hip_abduction[i])
        if pose.ankle_targets[i] is None:
            knee = hip + s.thigh * spread @ _sagittal(pose.hip_flex[i])
            ankle = knee + s.shank * spread @ _sagittal(pose.hip_flex[i] - pose.knee_flex[i])
        else:
            knee, ankle = two_link(hip, pose.ankle_targets[i], s.thigh, s.shank, (1.0, 0.0, 0.3),
                                   KNEE_MAX_FLEX)
        foot_dir = spread @ np.array([np.cos(pose.foot_pitch[i]), 0.0, -np.sin(pose.foot_pitch[i])])
        j[f"{side}_hip"], j[f"{side}_knee"], j[f"{side}_ankle"] = hip, knee, ankle
        j[f"{side}_heel"], j[f"{side}_toe"] = foot_points(s, ankle, foot_dir)

        shoulder = j["neck"] + torso_rot @ np.array([0.0, sign * s.shoulder_half, 0.0])
        if pose.wrist_targets[i] is None:
            arm_spread = torso_rot @ rot_x(sign * pose.shoulder_abduction[i])
            elbow = shoulder + s.upper_arm * arm_spread @ _sagittal(pose.shoulder_flex[i])
            wrist = elbow + s.forearm * arm_spread @ _sagittal(pose.shoulder_flex[i]
                                                               + pose.elbow_flex[i])
        else:
            hint = pose.elbow_hints[i]
            elbow, wrist = two_link(shoulder, pose.wrist_targets[i], s.upper_arm, s.forearm,
                                    (-0.6, sign * 0.7, -0.4) if hint is None else hint,
                                    ELBOW_MAX_FLEX)
        j[f"{side}_shoulder"], j[f"{side}_elbow"], j[f"{side}_wrist"] = shoulder, elbow, wrist
    add_hands(s, j)
    return j


def add_hands(shape: BodyShape, joints: dict[str, np.ndarray]) -> None:
    """Adds {side}_hand (finger tips): the hand continues the forearm."""
    for side in SIDES:
        forearm = joints[f"{side}_wrist"] - joints[f"{side}_elbow"]
        joints[f"{side}_hand"] = joints[f"{side}_wrist"] + shape.hand * forearm / np.linalg.norm(
            forearm)


def unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def keypoint_array(joints: dict[str, np.ndarray]) -> np.ndarray:
    """[14, 3] the keypoints in the Waymo laser order."""
    return np.stack([joints[name] for name in NAMES])
