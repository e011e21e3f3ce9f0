"""Pose diversity: joint angles of 14-keypoint poses and their spread over the pose repertoire, to
compare with published gait data (running elbow flexion about 80-110 degrees, walking 10-40).

Angles are in degrees and use the keypoints only, so they apply to any pose in any frame:
  elbow_flexion, knee_flexion: 0 when the limb is straight (between the two bone directions).
  arm_elevation: upper arm against the trunk's downward axis (mid-shoulder to mid-hip); 0 hanging,
    90 level, 180 straight overhead.
  trunk_lean: trunk's upward axis against vertical (+z).
"""

from __future__ import annotations

import ml_collections
import numpy as np

from voxelkp_jax.keypoints import NAMES, NUM_KEYPOINTS
from voxelkp_jax.synthetic.body import keypoint_array, skeleton
from voxelkp_jax.synthetic.config import synthetic_config
from voxelkp_jax.synthetic.crowd import sample_shape
from voxelkp_jax.synthetic.poses import CHILD_KINDS, sample_pose

_K = {name: k for k, name in enumerate(NAMES)}
ANGLES = ("elbow_flexion", "knee_flexion", "arm_elevation", "trunk_lean")
PERCENTILES = (10, 50, 90)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[...] degrees between vectors a, b [..., 3] (atan2 form: exact near 0 and 180)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def limb_angles(keypoints: np.ndarray) -> dict[str, np.ndarray]:
    """Angles of poses [..., 14, 3]: per side ([..., 2], left then right) for elbows, knees and
    arms, one per pose ([...]) for the trunk."""
    kp = np.asarray(keypoints, float)
    if kp.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints must be [..., {NUM_KEYPOINTS}, 3], got {kp.shape}")

    def at(part: str) -> np.ndarray:  # [..., 2, 3] left and right
        return np.stack([kp[..., _K[f"{side}_{part}"], :] for side in ("left", "right")], -2)

    shoulder, elbow, wrist = at("shoulder"), at("elbow"), at("wrist")
    hip, knee, ankle = at("hip"), at("knee"), at("ankle")
    trunk_up = shoulder.mean(-2) - hip.mean(-2)
    return {"elbow_flexion": angle_between(elbow - shoulder, wrist - elbow),
            "knee_flexion": angle_between(knee - hip, ankle - knee),
            "arm_elevation": angle_between(elbow - shoulder, -trunk_up[..., None, :]),
            "trunk_lean": angle_between(trunk_up, np.array([0.0, 0.0, 1.0]))}


def angle_percentiles(keypoints: np.ndarray, percentiles=PERCENTILES) -> dict[str, list[float]]:
    """Percentiles of each angle over poses [N, 14, 3], both sides pooled."""
    return {name: [float(v) for v in np.percentile(values, percentiles)]
            for name, values in limb_angles(keypoints).items()}


def sample_repertoire(kind: str, count: int, seed: int,
                      config: ml_collections.ConfigDict | None = None) -> np.ndarray:
    """[count, 14, 3] body-frame keypoints of `count` people drawn in activity `kind`."""
    config = synthetic_config() if config is None else config
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(count):
        shape = sample_shape(config, rng, child=kind in CHILD_KINDS)
        poses.append(keypoint_array(skeleton(shape, sample_pose(kind, shape, rng).pose)))
    return np.stack(poses).reshape(count, NUM_KEYPOINTS, 3)


def repertoire_summary(config: ml_collections.ConfigDict, count: int, seed: int) -> dict[str, dict]:
    """Per activity of `config.pose_weights`: its share of people and the `PERCENTILES` of each
    angle over `count` sampled people."""
    weights = dict(config.pose_weights)
    total = sum(weights.values())
    return {kind: {"share": weights[kind] / total,
                   **angle_percentiles(sample_repertoire(kind, count, seed + i, config))}
            for i, kind in enumerate(weights)}
