"""An articulated human: body proportions from stature, joint positions from a pose, solid geometry.

Body frame: x forward, y left, z up, origin at the pelvis (mid-point of the hip joints). Segment
lengths follow anthropometric ratios of stature (Drillis and Contini); children get relatively
larger heads and shorter legs. The 14 keypoints are joint centres inside the solids: shoulders,
elbows, wrists, hips, knees and ankles at the ends of their limb capsules, the head centre at the
middle of the head ellipsoid (between the ears) and the nose just inside the face surface.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from voxelkp_jax.data.sources.synthetic.primitives import Primitives, rot_x, rot_y, rot_z
from voxelkp_jax.keypoints import NAMES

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


@dataclasses.dataclass(frozen=True)
class Pose:
    """Joint angles in radians; per-side tuples are (left, right).

    Legs and arms swing in the sagittal plane (positive flexion brings the limb forward) and spread
    sideways by their abduction. `ankle_targets` / `wrist_targets` ([2, 3] in the body frame), when
    given, place the ankles / wrists by two-link inverse kinematics instead (feet on pedals, hands
    on a handlebar).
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
    ankle_targets: np.ndarray | None = None
    wrist_targets: np.ndarray | None = None


def _sagittal(angle: float) -> np.ndarray:
    """Unit vector hanging straight down at angle 0, swung forward (+x) by positive angles."""
    return np.array([np.sin(angle), 0.0, -np.cos(angle)])


def two_link(root, target, l1: float, l2: float, bend) -> tuple[np.ndarray, np.ndarray]:
    """(middle joint, end joint) of a two-segment limb reaching from `root` towards `target`.

    The middle joint bends towards `bend`; an unreachable target is approached along the straight
    line.
    """
    root, target, bend = (np.asarray(v, float) for v in (root, target, bend))
    gap = target - root
    dist = float(np.linalg.norm(gap))
    u = gap / max(dist, 1e-9)
    dist = float(np.clip(dist, abs(l1 - l2) + 1e-4, l1 + l2 - 1e-4))
    along = (l1 ** 2 - l2 ** 2 + dist ** 2) / (2 * dist)
    across = np.sqrt(max(l1 ** 2 - along ** 2, 0.0))
    perp = bend - np.dot(bend, u) * u
    perp /= max(np.linalg.norm(perp), 1e-9)
    return root + along * u + across * perp, root + dist * u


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
        if pose.ankle_targets is None:
            knee = hip + s.thigh * spread @ _sagittal(pose.hip_flex[i])
            ankle = knee + s.shank * spread @ _sagittal(pose.hip_flex[i] - pose.knee_flex[i])
        else:
            knee, ankle = two_link(hip, pose.ankle_targets[i], s.thigh, s.shank, (1.0, 0.0, 0.3))
        foot_dir = spread @ np.array([np.cos(pose.foot_pitch[i]), 0.0, -np.sin(pose.foot_pitch[i])])
        sole = np.array([0.0, 0.0, -(s.ankle_height - 0.035 * s.scale)])
        j[f"{side}_hip"], j[f"{side}_knee"], j[f"{side}_ankle"] = hip, knee, ankle
        j[f"{side}_heel"] = ankle + sole - 0.22 * s.foot * foot_dir
        j[f"{side}_toe"] = ankle + sole + 0.7 * s.foot * foot_dir

        shoulder = j["neck"] + torso_rot @ np.array([0.0, sign * s.shoulder_half, 0.0])
        arm_spread = rot_x(sign * pose.shoulder_abduction[i])
        if pose.wrist_targets is None:
            elbow = shoulder + s.upper_arm * arm_spread @ _sagittal(pose.shoulder_flex[i])
            wrist = elbow + s.forearm * arm_spread @ _sagittal(pose.shoulder_flex[i]
                                                               + pose.elbow_flex[i])
        else:
            elbow, wrist = two_link(shoulder, pose.wrist_targets[i], s.upper_arm, s.forearm,
                                    (-0.6, sign * 0.7, -0.4))
        forearm_dir = (wrist - elbow) / np.linalg.norm(wrist - elbow)
        j[f"{side}_shoulder"], j[f"{side}_elbow"], j[f"{side}_wrist"] = shoulder, elbow, wrist
        j[f"{side}_hand"] = wrist + s.hand * forearm_dir
    return j


def keypoint_array(joints: dict[str, np.ndarray]) -> np.ndarray:
    """[14, 3] the keypoints in the Waymo laser order."""
    return np.stack([joints[name] for name in NAMES])


def body_primitives(shape: BodyShape, pose: Pose, joints: dict[str, np.ndarray]) -> Primitives:
    """The solid body around `joints` (capsules, ellipsoids, clothing, bags), in the body frame."""
    s, j = shape, joints
    thick = s.scale * s.bulk * (1.0 + s.looseness)  # girth of clothed torso and limbs
    torso_rot = rot_z(pose.twist) @ rot_y(pose.lean)
    spine = j["neck"] - j["pelvis"]
    head_rot = torso_rot @ rot_y(pose.neck_pitch)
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
                ("knee", "ankle", 0.052, True, s.bottom), ("heel", "toe", 0.035, False, 0.12))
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
