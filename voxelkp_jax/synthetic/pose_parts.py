"""What the pose samplers share: their result, smooth keyframed cycles, relaxed arms, one-arm
overrides and points on the trunk.

A sampler composes a `Pose` from two keyword dictionaries: the stance (trunk, head and legs) and
the arms (angles per side, or wrist targets with elbow hints). Gestures override one arm.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from voxelkp_jax.synthetic.body import SOLE_RADIUS, BodyShape, Pose, skeleton
from voxelkp_jax.synthetic.primitives import Primitives, rot_y, rot_z

ARM_FIELDS = ("shoulder_flex", "shoulder_abduction", "elbow_flex", "wrist_targets", "elbow_hints")


@dataclasses.dataclass(frozen=True)
class PosedProps:
    """A sampled pose and what comes with it, in the body frame.

    carried: props that belong to the person's box (a bicycle ridden, a box carried); scene: props
    that do not (a bench, a pushed stroller); lift: height of the lowest point above the ground
    (the flight phase of a run or a jump).
    """

    pose: Pose
    carried: Primitives = dataclasses.field(default_factory=Primitives.empty)
    scene: Primitives = dataclasses.field(default_factory=Primitives.empty)
    lift: float = 0.0


def pair(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float]:
    """Independent (left, right) values drawn from U[lo, hi]."""
    return float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi))


def keyframed(phase: float, knots, values) -> float:
    """The periodic curve through (knots[k], values[k]) at `phase` in [0, 1), eased between knots.

    `knots` rise from 0 to 1 and the last value repeats the first, so the curve closes smoothly.
    """
    k = int(np.searchsorted(knots, phase, side="right")) - 1
    u = (phase - knots[k]) / (knots[k + 1] - knots[k])
    ease = 0.5 - 0.5 * np.cos(np.pi * u)
    return float(values[k] + (values[k + 1] - values[k]) * ease)


def standing_stance(rng: np.random.Generator) -> dict:
    return dict(lean=rng.uniform(-0.05, 0.1), twist=rng.uniform(-0.15, 0.15),
                neck_pitch=rng.uniform(-0.1, 0.3), hip_flex=pair(rng, -0.08, 0.12),
                hip_abduction=pair(rng, 0.0, 0.12), knee_flex=pair(rng, 0.0, 0.15))


def hanging_arms(rng: np.random.Generator) -> dict:
    return dict(shoulder_flex=pair(rng, -0.15, 0.25), shoulder_abduction=pair(rng, 0.08, 0.3),
                elbow_flex=pair(rng, 0.05, 0.5))


def with_arm(arms: dict, side: int, **values) -> dict:
    """`arms` with the given fields of arm `side` (0 left, 1 right) replaced."""
    out = {name: list(arms.get(name, (None, None))) for name in ARM_FIELDS}
    for name, value in values.items():
        out[name][side] = value
    return {name: tuple(v) for name, v in out.items()}


def on_trunk(stance: dict, local) -> np.ndarray:
    """[3] body-frame position of `local` given in the stance's leaning, twisted trunk frame."""
    return rot_z(stance.get("twist", 0.0)) @ rot_y(stance.get("lean", 0.0)) @ np.asarray(local)


def floor_height(shape: BodyShape, stance: dict) -> float:
    """Height of the ground under the stance's lowest sole, in the body frame."""
    joints = skeleton(shape, Pose(**stance))
    soles = [joints[f"{side}_{end}"][2] for side in ("left", "right") for end in ("heel", "toe")]
    return float(min(soles)) - SOLE_RADIUS * shape.scale
