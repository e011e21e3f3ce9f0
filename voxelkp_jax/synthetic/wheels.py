"""People with wheels: riding a bicycle, pushing a bicycle or a stroller.

A ridden bicycle is part of the person's box; a pushed one or a stroller is not (scene props).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from voxelkp_jax.synthetic.body import BodyShape, Pose
from voxelkp_jax.synthetic.gaits import swinging_arms, walking_stance
from voxelkp_jax.synthetic.pose_parts import PosedProps, floor_height, with_arm
from voxelkp_jax.synthetic.primitives import Primitives

_SEAT_TUBE = np.deg2rad(17)  # from vertical: a 73-degree seat tube


@dataclasses.dataclass(frozen=True)
class Bicycle:
    """parts: the frame, wheels and bar; pedals, grips: [2, 3] (left, right) contact points."""

    parts: Primitives
    pedals: np.ndarray
    grips: np.ndarray


def bicycle(bracket, saddle, bar_height: float, scale: float, crank_angle: float,
            paint: float) -> Bicycle:
    """A bicycle in the x-z plane through `bracket` (bottom bracket [3], 0.28 m above the ground),
    sized for a rider of `scale`, its bar at `bar_height` and its cranks at `crank_angle`."""
    bracket, saddle = np.asarray(bracket, float), np.asarray(saddle, float)
    crank, size = 0.17 * scale ** 0.5, scale ** 0.5
    wheel_r = 0.34 * min(1.0, scale ** 0.6)
    wheel_z = bracket[2] - 0.28 + wheel_r
    rear = np.array([bracket[0] - 0.42 * size, bracket[1], wheel_z])
    front = np.array([bracket[0] + 0.62 * size, bracket[1], wheel_z])
    bar = np.array([front[0] - 0.12, bracket[1], bar_height])
    pedals = np.array([bracket + (crank * np.cos(a), side * 0.1, crank * np.sin(a))
                       for a, side in ((crank_angle, 1.0), (crank_angle + np.pi, -1.0))])
    grips = np.array([bar + (0.0, side * 0.22, 0.0) for side in (1.0, -1.0)])
    tube = 0.018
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
    return Bicycle(Primitives.concat(parts), pedals, grips)


def _wheel(hub: np.ndarray, radius: float, segments: int = 12) -> list[Primitives]:
    """A tyre as a ring of capsules in the x-z plane: mostly see-through, like a spoked wheel."""
    tyre = 0.025
    angles = np.linspace(0, 2 * np.pi, segments + 1)
    ring = hub + (radius - tyre) * np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)],
                                            1)
    return [Primitives.capsule(ring[i], ring[i + 1], tyre, 0.08) for i in range(segments)]


def cycling(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """On a bicycle: feet on the pedals, hands on the bar."""
    s = shape
    crank = 0.17 * s.scale ** 0.5
    # Bottom bracket below and ahead of the saddle along the seat tube, so that the leg is 93 %
    # extended at the bottom of the stroke.
    seat_dir = np.array([np.sin(_SEAT_TUBE), 0.0, -np.cos(_SEAT_TUBE)])
    low = np.array([0.0, 0.0, -(crank - 0.06 * s.scale)])
    b = np.dot(seat_dir, low)
    bracket = (-b
               + np.sqrt(b * b - np.dot(low, low) + (0.93 * (s.thigh + s.shank)) ** 2)) * seat_dir
    bike = bicycle(bracket, (-0.02, 0.0, -0.12 * s.scale), 0.1 * s.scale, s.scale,
                   rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.6))
    lean = rng.uniform(0.45, 0.85)
    pose = Pose(lean=lean, neck_pitch=-0.7 * lean,
                ankle_targets=tuple(bike.pedals + (0.0, 0.0, 0.06 * s.scale)),
                wrist_targets=tuple(bike.grips), foot_pitch=(0.1, 0.1))
    return PosedProps(pose, carried=bike.parts)


def pushing(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Walking behind a stroller with both hands on its handle, or beside a bicycle (on its
    left) with the right hand on its near grip."""
    s, phase = shape, rng.random()
    stance = walking_stance(rng, phase, stride=rng.uniform(0.6, 0.9))
    stance["lean"] = rng.uniform(0.05, 0.25)
    arms = swinging_arms(rng, phase)
    floor = floor_height(s, stance)
    if rng.random() < 0.4:
        bar_x = rng.uniform(0.3, 0.45) * s.scale
        size = s.scale ** 0.5
        bracket = np.array([bar_x + 0.12 - 0.62 * size, -0.55 * size, floor + 0.28])
        saddle_z = floor + s.hip_height - 0.12 * s.scale
        saddle = bracket + (saddle_z - bracket[2]) * np.array([-np.tan(_SEAT_TUBE), 0.0, 1.0])
        bike = bicycle(bracket, saddle, floor + s.hip_height + 0.1 * s.scale, s.scale,
                       rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.6))
        arms = with_arm(arms, 1, wrist_targets=bike.grips[0], elbow_hints=(-0.5, -0.5, -1.0))
        return PosedProps(Pose(**stance, **arms), scene=bike.parts)
    handle = np.array([rng.uniform(0.4, 0.55) * s.scale, 0.0, floor + rng.uniform(0.9, 1.05)])
    for i, sign in enumerate((1.0, -1.0)):
        arms = with_arm(arms, i, wrist_targets=handle + (0.0, sign * 0.2, 0.0),
                        elbow_hints=(-0.5, sign, -1.0))
    return PosedProps(Pose(**stance, **arms), scene=_stroller(handle, floor,
                                                              rng.uniform(0.1, 0.5)))


def _stroller(handle: np.ndarray, floor: float, paint: float) -> Primitives:
    """A pram: handle bar, push tubes, a seat tub under a hood, four small wheels."""
    ahead = np.array([1.0, 0.0, 0.0])
    parts = [Primitives.capsule(handle + (0, 0.25, 0), handle - (0, 0.25, 0), 0.015, 0.1)]
    for y in (0.25, -0.25):
        low = np.array([handle[0] + 0.3, y, floor + 0.35])
        parts.append(Primitives.capsule(handle + (0, y, 0), low, 0.012, paint))
        for x in (0.2, 0.75):
            hub = np.array([handle[0] + x, y, floor + 0.09])
            parts.append(Primitives.cylinder(hub - (0, 0.02, 0), hub + (0, 0.02, 0), 0.09, 0.1))
    tub = np.array([handle[0] + 0.5, 0.0, floor + 0.55])
    parts.append(Primitives.box(tub, (0.3, 0.25, 0.18), reflectivity=paint))
    parts.append(Primitives.ellipsoid(tub + 0.15 * ahead + (0, 0, 0.2), (0.2, 0.26, 0.2),
                                      reflectivity=paint))
    return Primitives.concat(parts)
