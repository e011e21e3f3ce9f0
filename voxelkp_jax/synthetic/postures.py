"""Low and playful postures: crouching, bending down, sitting on a bench, children playing."""

from __future__ import annotations

import numpy as np

from voxelkp_jax.synthetic.body import BodyShape, Pose
from voxelkp_jax.synthetic.gaits import run_pose
from voxelkp_jax.synthetic.pose_parts import (
    PosedProps,
    pair,
    standing_stance,
    with_arm,
)
from voxelkp_jax.synthetic.primitives import Primitives


def crouching(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    hip = rng.uniform(1.7, 2.1)
    knees = pair(rng, 0.2, 0.4)
    return PosedProps(Pose(
        lean=rng.uniform(0.4, 0.9), neck_pitch=rng.uniform(-0.6, -0.2),
        hip_flex=(hip, hip + rng.uniform(-0.1, 0.1)), hip_abduction=pair(rng, 0.1, 0.3),
        knee_flex=(hip + knees[0], hip + knees[1]), shoulder_flex=pair(rng, 0.0, 0.8),
        shoulder_abduction=pair(rng, 0.1, 0.3), elbow_flex=pair(rng, 0.2, 0.9)))


def bending(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Bent forward from the hips, legs nearly straight, hands reaching towards the ground."""
    lean = rng.uniform(0.9, 1.45)
    hips = pair(rng, 0.05, 0.25)  # the pelvis moves back over the heels
    return PosedProps(Pose(
        lean=lean, twist=rng.uniform(-0.2, 0.2), neck_pitch=rng.uniform(-0.4, 0.2),
        hip_flex=hips, hip_abduction=pair(rng, 0.02, 0.15),
        knee_flex=(hips[0] + rng.uniform(0.0, 0.5), hips[1] + rng.uniform(0.0, 0.5)),
        shoulder_flex=(lean + rng.uniform(-0.3, 0.3), lean + rng.uniform(-0.3, 0.3)),
        shoulder_abduction=pair(rng, 0.05, 0.3), elbow_flex=pair(rng, 0.05, 0.5)))


def sitting(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Seated on a bench (scene geometry) with the feet on the ground in front."""
    s = shape
    seat_top = -0.1 * s.scale  # the pelvis ellipsoid rests on the seat
    floor = seat_top - rng.uniform(0.95, 1.05) * (s.shank + s.ankle_height)
    ankles = tuple(np.array([s.thigh * rng.uniform(0.85, 1.15),
                             side * s.hip_half * rng.uniform(1.0, 1.8),
                             floor + s.ankle_height]) for side in (1.0, -1.0))
    on_thighs = tuple(np.array([s.thigh * rng.uniform(0.4, 0.85), side * s.hip_half,
                                0.05 * s.scale])
                      + rng.normal(0, 0.04, 3) for side in (1.0, -1.0))
    pose = Pose(lean=rng.uniform(-0.2, 0.15), neck_pitch=rng.uniform(-0.1, 0.3),
                ankle_targets=ankles,
                wrist_targets=on_thighs if rng.random() < 0.7 else (None, None),
                shoulder_flex=pair(rng, 0.2, 0.6), elbow_flex=pair(rng, 0.4, 1.0))
    depth, width, wood = 0.45, rng.uniform(1.2, 2.0), 0.25
    seat = np.array([0.02, rng.uniform(-0.3, 0.3), seat_top - 0.025])
    height = seat_top - floor
    bench = [Primitives.box(seat, (depth / 2, width / 2, 0.025), reflectivity=wood),
             Primitives.box(seat + (-0.24, 0.0, 0.3), (0.02, width / 2, 0.2), reflectivity=wood)]
    for y in (-0.45 * width, 0.45 * width):
        leg = (seat[0], seat[1] + y, floor + height / 2 - 0.025)
        bench.append(Primitives.box(leg, (depth / 2 - 0.02, 0.03, height / 2 - 0.025),
                                    reflectivity=0.4))
    return PosedProps(pose, scene=Primitives.concat(bench))


def _aeroplane(rng: np.random.Generator) -> PosedProps:
    """Running with the arms spread wide like wings."""
    run = run_pose(rng, speed=rng.uniform(0.0, 0.5), phase=rng.random())
    tilt = rng.uniform(-0.3, 0.3)
    wings = dict(shoulder_flex=pair(rng, -0.2, 0.3),
                 shoulder_abduction=(1.4 + tilt + rng.uniform(-0.1, 0.1),
                                     1.4 - tilt + rng.uniform(-0.1, 0.1)),
                 elbow_flex=pair(rng, 0.0, 0.3))
    legs = {k: v for k, v in vars(run.pose).items() if k not in wings}
    return PosedProps(Pose(**legs, **wings), lift=run.lift)


def _hopping(rng: np.random.Generator) -> PosedProps:
    """On one leg, the other foot lifted behind, arms out for balance."""
    up = int(rng.random() < 0.5)
    hip, knee = [rng.uniform(-0.05, 0.1)] * 2, [rng.uniform(0.05, 0.35)] * 2
    hip[up], knee[up] = rng.uniform(0.2, 0.8), rng.uniform(1.3, 2.0)
    return PosedProps(Pose(
        lean=rng.uniform(0.0, 0.25), neck_pitch=rng.uniform(-0.2, 0.2),
        hip_flex=tuple(hip), knee_flex=tuple(knee), hip_abduction=pair(rng, 0.02, 0.15),
        shoulder_flex=pair(rng, -0.3, 0.6), shoulder_abduction=pair(rng, 0.4, 1.2),
        elbow_flex=pair(rng, 0.1, 0.8)), lift=float(rng.uniform(0.0, 0.15)))


def _reaching_up(rng: np.random.Generator) -> PosedProps:
    """On tiptoes, one or both arms stretched overhead."""
    stance = standing_stance(rng)
    stance.update(foot_pitch=pair(rng, 0.4, 0.8), knee_flex=pair(rng, 0.0, 0.1))
    arms = dict(shoulder_flex=pair(rng, 2.5, 3.0), shoulder_abduction=pair(rng, 0.05, 0.4),
                elbow_flex=pair(rng, 0.0, 0.4))
    if rng.random() < 0.4:
        arms = with_arm(arms, int(rng.random() < 0.5), shoulder_flex=rng.uniform(-0.1, 0.3))
    return PosedProps(Pose(**stance, **arms))


def _kicking(rng: np.random.Generator) -> PosedProps:
    """Kicking a ball: one leg swung forward, the opposite arm forward, the other back."""
    kick = int(rng.random() < 0.6)
    hip, knee = [rng.uniform(-0.1, 0.1)] * 2, [rng.uniform(0.1, 0.4)] * 2
    hip[kick], knee[kick] = rng.uniform(0.5, 1.2), rng.uniform(0.1, 1.0)
    arm = rng.uniform(0.4, 0.9)
    flex = (-arm, arm) if kick == 0 else (arm, -arm)
    return PosedProps(Pose(
        lean=rng.uniform(-0.15, 0.1), neck_pitch=rng.uniform(0.0, 0.5), hip_flex=tuple(hip),
        knee_flex=tuple(knee), hip_abduction=pair(rng, 0.02, 0.15), shoulder_flex=flex,
        shoulder_abduction=pair(rng, 0.2, 0.6), elbow_flex=pair(rng, 0.2, 0.9)))


_GAMES = (_aeroplane, _hopping, _reaching_up, _kicking)


def playing(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Children's play: running with arms spread, hopping, reaching up, kicking a ball."""
    return _GAMES[int(rng.integers(len(_GAMES)))](rng)
