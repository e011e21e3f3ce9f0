"""Moving on foot: walking, running from a jog to a sprint, and jumping.

Each leg follows a stride phase in [0, 1) (heel strike at 0), the right leg half a stride behind
the left; each arm swings against the leg of its own side, so the arm opposite the leading leg is
forward. Curves are smooth approximations of measured sagittal joint angles over a stride.
"""

from __future__ import annotations

import numpy as np

from voxelkp_jax.synthetic.body import BodyShape, Pose
from voxelkp_jax.synthetic.pose_parts import PosedProps, keyframed, pair


def _walk_leg(phase: float, hip_amp: float, knee_swing: float):
    """(hip flexion, knee flexion, foot pitch) of a walking leg; swing from 60 % of the stride."""
    swing_start = 0.6
    hip = hip_amp * np.cos(2 * np.pi * phase) + 0.15 * hip_amp
    if phase >= swing_start:
        swing = np.sin(np.pi * (phase - swing_start) / (1 - swing_start))
        return hip, 0.075 + knee_swing * swing, 0.3 * swing
    stance = np.pi * phase / swing_start
    return hip, 0.25 * np.sin(stance), -0.15 * np.cos(stance)


def walking_stance(rng: np.random.Generator, phase: float, stride: float = 1.0) -> dict:
    """Trunk and legs at stride `phase`; `stride` scales the hip swing (short steps below 1)."""
    hip_amp = stride * rng.uniform(0.3, 0.45)
    knee_swing = rng.uniform(0.9, 1.1)
    left, right = (_walk_leg((phase + 0.5 * i) % 1.0, hip_amp, knee_swing) for i in (0, 1))
    return dict(lean=rng.uniform(0.0, 0.1), twist=0.1 * hip_amp * np.cos(2 * np.pi * phase),
                neck_pitch=rng.uniform(-0.1, 0.2), hip_flex=(left[0], right[0]),
                knee_flex=(left[1], right[1]), foot_pitch=(left[2], right[2]),
                hip_abduction=pair(rng, 0.0, 0.06))


def swinging_arms(rng: np.random.Generator, phase: float) -> dict:
    """Walking arms: each swings back while the leg of its side swings forward."""
    arm = rng.uniform(0.15, 0.4) * np.cos(2 * np.pi * phase)
    elbow = rng.uniform(0.15, 0.5)
    return dict(shoulder_flex=(-arm, arm), shoulder_abduction=pair(rng, 0.08, 0.2),
                elbow_flex=(elbow + 0.3 * max(-arm, 0.0), elbow + 0.3 * max(arm, 0.0)))


def walking(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    phase = rng.random()
    return PosedProps(Pose(**walking_stance(rng, phase), **swinging_arms(rng, phase)))


def run_pose(rng: np.random.Generator, speed: float, phase: float) -> PosedProps:
    """A runner at `speed` (0 a jog, 1 a sprint) and stride `phase` of the left leg.

    Faster: shorter ground contact, longer stride (hip flexion and extension), higher knee lift
    in the swing, more trunk lean, a wider arm swing and a longer flight. Elbows stay bent about
    85-100 degrees, more on the forward swing.
    """
    contact = 0.4 - 0.12 * speed  # share of the stride a foot is on the ground
    hip_fwd, hip_back = 0.55 + 0.5 * speed, 0.3 + 0.15 * speed
    knee_lift, knee_load = 1.6 + 0.6 * speed, 0.6 + 0.15 * speed
    elbow_mean, elbow_swing = rng.uniform(1.5, 1.75), rng.uniform(0.15, 0.3)
    arm_mid, arm_amp = -0.125, 0.425 + 0.35 * speed
    swing_peak = contact + 0.4 * (1.0 - contact)
    legs, arms = [], []
    for side in (0, 1):
        t = (phase + 0.5 * side) % 1.0
        legs.append((keyframed(t, (0, contact, 0.85, 1), (0.8 * hip_fwd, -hip_back, hip_fwd,
                                                          0.8 * hip_fwd)),
                     keyframed(t, (0, 0.45 * contact, contact, swing_peak, 0.92, 1),
                               (0.3, knee_load, 0.35, knee_lift, 0.5, 0.3)),
                     keyframed(t, (0, 0.45 * contact, contact, swing_peak, 0.9, 1),
                               (-0.25, 0.0, 0.6, 0.5, -0.1, -0.25))))
        forward = np.cos(2 * np.pi * (t - 0.35))  # 1 when the other leg is at full flexion
        arms.append((arm_mid + arm_amp * forward, elbow_mean + elbow_swing * forward))
    (hl, kl, fl), (hr, kr, fr) = legs
    lean = 0.08 + 0.2 * speed + rng.normal(0.0, 0.03)
    in_flight = (phase % 0.5 - contact) / (0.5 - contact)
    lift = (0.03 + 0.08 * speed) * np.sin(np.pi * in_flight) if in_flight > 0 else 0.0
    return PosedProps(Pose(
        lean=lean, twist=-0.1 * (1 + speed) * np.cos(2 * np.pi * (phase - 0.35)),
        neck_pitch=-0.5 * lean + rng.uniform(-0.1, 0.1), hip_flex=(hl, hr), knee_flex=(kl, kr),
        foot_pitch=(fl, fr), hip_abduction=pair(rng, 0.0, 0.05),
        shoulder_flex=(arms[0][0], arms[1][0]), shoulder_abduction=pair(rng, 0.1, 0.25),
        elbow_flex=(arms[0][1], arms[1][1])), lift=float(lift))


def running(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    return run_pose(rng, speed=rng.random(), phase=rng.random())


# A standing jump: crouch with the arms back, take off extended with the arms up, tuck at the apex,
# land with flexed knees and the arms forward.
_JUMP_KNOTS = (0.0, 0.25, 0.45, 0.6, 0.8, 1.0)
_JUMP = {"lean": (0.05, 0.6, 0.15, 0.05, 0.45, 0.05), "hip_flex": (0.0, 0.9, -0.1, 0.3, 0.7, 0.0),
         "knee_flex": (0.05, 1.7, 0.05, 0.6, 1.2, 0.05),
         "shoulder_flex": (0.0, -0.8, 2.6, 2.8, 1.0, 0.0),
         "elbow_flex": (0.2, 0.3, 0.2, 0.3, 0.5, 0.2), "foot_pitch": (0.0, 0.0, 0.6, 0.4, 0.0, 0.0),
         "lift": (0.0, 0.0, 0.05, 1.0, 0.0, 0.0)}


def jumping(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """A standing jump at a random moment; `lift` peaks at the apex (0.15 to 0.45 m)."""
    t, depth = rng.random(), rng.uniform(0.6, 1.0)  # depth scales crouch and tuck
    at = {name: keyframed(t, _JUMP_KNOTS, values) for name, values in _JUMP.items()}
    hip, knee = depth * at["hip_flex"], depth * at["knee_flex"]
    return PosedProps(Pose(
        lean=depth * at["lean"], neck_pitch=rng.uniform(-0.3, 0.1),
        hip_flex=(hip, hip + rng.uniform(-0.1, 0.1)), knee_flex=(knee, knee * rng.uniform(0.85, 1)),
        foot_pitch=(at["foot_pitch"],) * 2, hip_abduction=pair(rng, 0.02, 0.15),
        shoulder_flex=(at["shoulder_flex"] + rng.uniform(-0.2, 0.2),) * 2,
        shoulder_abduction=pair(rng, 0.1, 0.35), elbow_flex=(at["elbow_flex"],) * 2),
        lift=float(rng.uniform(0.15, 0.45) * at["lift"]))
