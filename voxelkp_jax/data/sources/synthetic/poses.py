"""Pose samplers: standing, walking and running cycles, cycling, crouching and sitting.

Each sampler returns the joint angles plus the props that come with the pose, in the body frame:
`carried` props belong to the person's box (a bicycle), `scene` props do not (a bench). Gait curves
are smooth periodic approximations of measured hip and knee flexion over a stride.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from voxelkp_jax.data.sources.synthetic.body import BodyShape, Pose
from voxelkp_jax.data.sources.synthetic.primitives import Primitives


@dataclasses.dataclass(frozen=True)
class PosedProps:
    pose: Pose
    carried: Primitives
    scene: Primitives


def _pair(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float]:
    """Independent (left, right) angles drawn from U[lo, hi]."""
    return float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi))


def _alone(pose: Pose) -> PosedProps:
    return PosedProps(pose, Primitives.empty(), Primitives.empty())


def standing(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    on_phone = rng.random() < 0.25  # right hand raised to the face or chest
    elbows = _pair(rng, 0.05, 0.5)
    shoulders = _pair(rng, -0.2, 0.3)
    return _alone(Pose(
        lean=rng.uniform(-0.05, 0.1), twist=rng.uniform(-0.15, 0.15),
        neck_pitch=rng.uniform(-0.1, 0.3),
        hip_flex=_pair(rng, -0.08, 0.12), hip_abduction=_pair(rng, 0.0, 0.12),
        knee_flex=_pair(rng, 0.0, 0.15), shoulder_abduction=_pair(rng, 0.08, 0.3),
        shoulder_flex=(shoulders[0], 0.4 if on_phone else shoulders[1]),
        elbow_flex=(elbows[0], 1.9 if on_phone else elbows[1])))


def _gait(phase: float, hip_amp: float, knee_swing: float, knee_stance: float, swing_start: float):
    """(hip flexion, knee flexion, foot pitch) at stride `phase` in [0, 1); heel strike at 0."""
    hip = hip_amp * np.cos(2 * np.pi * phase) + 0.15 * hip_amp
    if phase >= swing_start:
        swing = np.sin(np.pi * (phase - swing_start) / (1 - swing_start))
        return hip, knee_stance * 0.3 + knee_swing * swing, 0.3 * swing
    stance = np.pi * phase / swing_start
    return hip, knee_stance * np.sin(stance), -0.15 * np.cos(stance)


def _cycle(rng, hip_amp, knee_swing, knee_stance, swing_start, lean, arm_amp, elbow) -> PosedProps:
    phase = rng.random()
    left, right = (_gait((phase + 0.5 * i) % 1.0, hip_amp, knee_swing, knee_stance, swing_start)
                   for i in (0, 1))
    arm = arm_amp * np.cos(2 * np.pi * phase)  # arms swing against the leg of the same side
    return _alone(Pose(
        lean=lean, twist=0.1 * hip_amp * np.cos(2 * np.pi * phase),
        neck_pitch=rng.uniform(-0.1, 0.2),
        hip_flex=(left[0], right[0]), knee_flex=(left[1], right[1]), foot_pitch=(left[2], right[2]),
        hip_abduction=_pair(rng, 0.0, 0.06), shoulder_flex=(-arm, arm),
        shoulder_abduction=_pair(rng, 0.08, 0.2), elbow_flex=(elbow, elbow)))


def walking(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    return _cycle(rng, hip_amp=rng.uniform(0.3, 0.45), knee_swing=rng.uniform(0.9, 1.1),
                  knee_stance=0.25, swing_start=0.6, lean=rng.uniform(0.0, 0.1),
                  arm_amp=rng.uniform(0.15, 0.4), elbow=rng.uniform(0.15, 0.5))


def running(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    return _cycle(rng, hip_amp=rng.uniform(0.5, 0.7), knee_swing=rng.uniform(1.5, 1.9),
                  knee_stance=0.5, swing_start=0.4, lean=rng.uniform(0.1, 0.25),
                  arm_amp=rng.uniform(0.5, 0.8), elbow=rng.uniform(1.2, 1.6))


def crouching(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    hip = rng.uniform(1.7, 2.1)
    knees = _pair(rng, 0.2, 0.4)
    return _alone(Pose(
        lean=rng.uniform(0.4, 0.9), neck_pitch=rng.uniform(-0.6, -0.2),
        hip_flex=(hip, hip + rng.uniform(-0.1, 0.1)), hip_abduction=_pair(rng, 0.1, 0.3),
        knee_flex=(hip + knees[0], hip + knees[1]), shoulder_flex=_pair(rng, 0.4, 1.1),
        shoulder_abduction=_pair(rng, 0.1, 0.3), elbow_flex=_pair(rng, 0.2, 0.9)))


def sitting(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Seated on a bench (scene geometry) with the feet on the ground in front."""
    s = shape
    seat_top = -0.1 * s.scale  # the pelvis ellipsoid rests on the seat
    floor = seat_top - rng.uniform(0.95, 1.05) * (s.shank + s.ankle_height)
    ankles = np.array([[s.thigh * rng.uniform(0.85, 1.15),
                        side * s.hip_half * rng.uniform(1.0, 1.8),
                        floor + s.ankle_height] for side in (1.0, -1.0)])
    on_thighs = np.array([[s.thigh * 0.9, side * s.hip_half, 0.05 * s.scale]
                          for side in (1.0, -1.0)])
    pose = Pose(lean=rng.uniform(-0.2, 0.15), neck_pitch=rng.uniform(-0.1, 0.3),
                ankle_targets=ankles,
                wrist_targets=on_thighs + rng.normal(0, 0.04, (2, 3)) if rng.random() < 0.7
                else None,
                shoulder_flex=_pair(rng, 0.2, 0.6), elbow_flex=_pair(rng, 0.4, 1.0))
    depth, width, wood = 0.45, rng.uniform(1.2, 2.0), 0.25
    seat = np.array([0.02, rng.uniform(-0.3, 0.3), seat_top - 0.025])
    height = seat_top - floor
    bench = [Primitives.box(seat, (depth / 2, width / 2, 0.025), reflectivity=wood),
             Primitives.box(seat + (-0.24, 0.0, 0.3), (0.02, width / 2, 0.2), reflectivity=wood)]
    for y in (-0.45 * width, 0.45 * width):
        leg = (seat[0], seat[1] + y, floor + height / 2 - 0.025)
        bench.append(Primitives.box(leg, (depth / 2 - 0.02, 0.03, height / 2 - 0.025),
                                    reflectivity=0.4))
    return PosedProps(pose, Primitives.empty(), Primitives.concat(bench))


def cycling(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """On a bicycle: feet on the pedals, hands on the bar; the bicycle is part of the person's
    box."""
    s = shape
    crank = 0.17 * s.scale ** 0.5
    wheel_r = 0.34 * min(1.0, s.scale ** 0.6)
    # Bottom bracket below and ahead of the saddle along a 73-degree seat tube, so that the leg is
    # 93 % extended at the bottom of the stroke.
    seat_dir = np.array([np.sin(np.deg2rad(17)), 0.0, -np.cos(np.deg2rad(17))])
    low = np.array([0.0, 0.0, -(crank - 0.06 * s.scale)])
    b = np.dot(seat_dir, low)
    bracket = (-b
               + np.sqrt(b * b - np.dot(low, low) + (0.93 * (s.thigh + s.shank)) ** 2)) * seat_dir
    wheel_z = bracket[2] - 0.28 + wheel_r  # bottom bracket 0.28 m above the ground
    rear = np.array([bracket[0] - 0.42 * s.scale ** 0.5, 0.0, wheel_z])
    front = np.array([bracket[0] + 0.62 * s.scale ** 0.5, 0.0, wheel_z])
    bar = np.array([front[0] - 0.12, 0.0, 0.1 * s.scale])
    saddle = np.array([-0.02, 0.0, -0.12 * s.scale])
    theta = rng.uniform(0, 2 * np.pi)
    pedals = np.array([bracket + (crank * np.cos(a), side * 0.1, crank * np.sin(a))
                       for a, side in ((theta, 1.0), (theta + np.pi, -1.0))])
    grips = np.array([bar + (0.0, side * 0.22, 0.0) for side in (1.0, -1.0)])
    lean = rng.uniform(0.45, 0.85)
    pose = Pose(lean=lean, neck_pitch=-0.7 * lean,
                ankle_targets=pedals + (0.0, 0.0, 0.06 * s.scale),
                wrist_targets=grips, foot_pitch=(0.1, 0.1))
    paint, tube = rng.uniform(0.1, 0.6), 0.018
    seat_post = saddle + (0.0, 0.0, -0.05)
    head_tube = front + 0.6 * (bar - front) - (0.0, 0.0, 0.05)
    parts = [
        Primitives.ellipsoid(saddle, (0.12, 0.06, 0.03), reflectivity=0.1),
        Primitives.capsule(seat_post, bracket, tube, paint),
        Primitives.capsule(seat_post, head_tube + (0, 0, 0.05), tube, paint),
        Primitives.capsule(bracket, head_tube, tube * 1.3, paint),
        Primitives.capsule(bracket, rear, tube * 0.8, paint),
        Primitives.capsule(seat_post, rear, tube * 0.8, paint),
        Primitives.capsule(front, bar, tube, paint),
        Primitives.capsule(grips[0], grips[1], 0.015, 0.15),
        Primitives.capsule(pedals[0], pedals[1], 0.012, 0.3),
    ]
    for hub in (rear, front):
        parts.append(Primitives.cylinder(hub - (0, 0.05, 0), hub + (0, 0.05, 0), 0.04, 0.3))
        parts += _wheel(hub, wheel_r)
    return PosedProps(pose, Primitives.concat(parts), Primitives.empty())


def _wheel(hub: np.ndarray, radius: float, segments: int = 12) -> list[Primitives]:
    """A tyre as a ring of capsules in the x-z plane: mostly see-through, like a spoked wheel."""
    tyre = 0.025
    angles = np.linspace(0, 2 * np.pi, segments + 1)
    ring = hub + (radius - tyre) * np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)],
                                            1)
    return [Primitives.capsule(ring[i], ring[i + 1], tyre, 0.08) for i in range(segments)]


SAMPLERS = {"standing": standing, "walking": walking, "running": running, "cycling": cycling,
            "crouching": crouching, "sitting": sitting}
POSE_KINDS = tuple(SAMPLERS)


def sample_pose(kind: str, shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    if kind not in SAMPLERS:
        raise ValueError(f"unknown pose kind {kind!r}; choose from {POSE_KINDS}")
    return SAMPLERS[kind](shape, rng)
