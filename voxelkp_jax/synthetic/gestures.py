"""What pedestrians do with their arms while standing or walking: resting, arms folded, hands in
pockets, a phone at the ear or in front of the face, waving, pointing, carrying bags or a box.

Wrist targets and elbow hints are written in the trunk frame (`on_trunk`) and scaled with
stature; the elbow angle follows from the two-link reach (at most 150 degrees of flexion).
"""

from __future__ import annotations

import numpy as np

from voxelkp_jax.synthetic.body import SIDES, BodyShape, Pose, skeleton
from voxelkp_jax.synthetic.gaits import swinging_arms, walking_stance
from voxelkp_jax.synthetic.pose_parts import (
    PosedProps,
    hanging_arms,
    on_trunk,
    standing_stance,
    with_arm,
)
from voxelkp_jax.synthetic.primitives import Primitives

_SIGNS = tuple(SIDES.values())


def _stance_and_arms(rng: np.random.Generator, walking_share: float) -> tuple[dict, dict]:
    """Standing with relaxed arms, or (with probability `walking_share`) walking with swinging
    arms."""
    if rng.random() < walking_share:
        phase = rng.random()
        return walking_stance(rng, phase, stride=rng.uniform(0.6, 1.0)), swinging_arms(rng, phase)
    return standing_stance(rng), hanging_arms(rng)


def standing(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Relaxed, hands on the hips, or hands clasped in front or behind the back."""
    s, stance = shape.scale, standing_stance(rng)
    arms, style = hanging_arms(rng), rng.random()
    for i, sign in enumerate(_SIGNS):
        if style < 0.15:  # hands on the hips, elbows out
            target = (0.0, sign * (shape.hip_half + 0.1 * s), 0.12 * s)
            arms = with_arm(arms, i, wrist_targets=on_trunk(stance, target),
                            elbow_hints=on_trunk(stance, (-0.2, sign, 0.0)))
        elif style < 0.3:  # hands clasped in front of or behind the pelvis
            front = 1.0 if style < 0.22 else -1.0
            target = (front * 0.14 * s, sign * 0.04 * s, 0.02 * s)
            arms = with_arm(arms, i, wrist_targets=on_trunk(stance, target),
                            elbow_hints=on_trunk(stance, (-0.3 * front, sign, -0.5)))
    return PosedProps(Pose(**stance, **arms))


def arms_folded(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Forearms crossed in front of the chest, one above the other."""
    s, stance = shape.scale, standing_stance(rng)
    arms, top = hanging_arms(rng), rng.choice([0, 1])
    for i, sign in enumerate(_SIGNS):
        target = (rng.uniform(0.17, 0.23) * s, -sign * rng.uniform(0.0, 0.05) * s,
                  (0.31 + (0.025 if i == top else -0.025)) * s)
        arms = with_arm(arms, i, wrist_targets=on_trunk(stance, target),
                        elbow_hints=on_trunk(stance, (0.3, sign, -0.6)))
    return PosedProps(Pose(**stance, **arms))


def hands_in_pockets(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Both hands in the trouser pockets (front or back) or the jacket pockets; standing or
    strolling."""
    s = shape.scale
    stance, arms = _stance_and_arms(rng, walking_share=0.3)
    pocket = rng.choice(["trousers", "back", "jacket"], p=(0.5, 0.2, 0.3))
    for i, sign in enumerate(_SIGNS):
        if pocket == "trousers":
            target = (rng.uniform(0.03, 0.08) * s, sign * (shape.hip_half + 0.06 * s),
                      rng.uniform(-0.05, 0.02) * s)
            hint = (-1.0, 0.8 * sign, 0.0)
        elif pocket == "back":
            target = (-0.11 * s, sign * (shape.hip_half + 0.02 * s), -0.03 * s)
            hint = (-0.3, sign, 0.0)
        else:
            target = (0.12 * s, sign * 0.15 * s, rng.uniform(0.08, 0.14) * s)
            hint = (-0.5, sign, -0.3)
        on_pelvis = pocket != "jacket"  # the pelvis does not lean with the trunk
        arms = with_arm(arms, i, elbow_hints=hint, wrist_targets=np.asarray(target) if on_pelvis
                        else on_trunk(stance, target))
    return PosedProps(Pose(**stance, **arms))


def phoning(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """A phone at the ear (the hand beside the head, elbow bent to its limit) or held in front of
    the chest while looking down at it."""
    s = shape.scale
    stance, arms = _stance_and_arms(rng, walking_share=0.4)
    i = int(rng.random() < 0.3)  # mostly the right hand
    sign = _SIGNS[i]
    head = np.array([0.01 * s, 0.0, shape.torso + shape.neck + shape.head_radii[2]])
    if rng.random() < 0.6:
        target = head + s * np.array([rng.uniform(0.02, 0.06), sign * 0.08, -0.13])
        arms = with_arm(arms, i, wrist_targets=on_trunk(stance, target),
                        elbow_hints=on_trunk(stance, (0.4, 0.6 * sign, -1.0)))
    else:
        stance["neck_pitch"] = rng.uniform(0.4, 0.7)
        both = rng.random() < 0.5
        for side in (0, 1) if both else (i,):
            target = s * np.array([rng.uniform(0.22, 0.3), _SIGNS[side] * 0.04, 0.3])
            arms = with_arm(arms, side, wrist_targets=on_trunk(stance, target),
                            elbow_hints=on_trunk(stance, (-0.3, _SIGNS[side], -1.0)))
    return PosedProps(Pose(**stance, **arms))


def waving(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """One hand raised beside the head and swung from side to side."""
    s = shape.scale
    stance, arms = _stance_and_arms(rng, walking_share=0.2)
    i = int(rng.random() < 0.7)
    sign = _SIGNS[i]
    shoulder = np.array([0.0, sign * shape.shoulder_half, shape.torso])
    swing = 0.1 * np.sin(2 * np.pi * rng.random())
    target = shoulder + s * np.array([rng.uniform(0.0, 0.25), sign * (rng.uniform(0.12, 0.3)
                                                                      + swing),
                                      rng.uniform(0.2, 0.42)])
    arms = with_arm(arms, i, wrist_targets=on_trunk(stance, target),
                    elbow_hints=on_trunk(stance, (0.1, sign, -0.8)))
    return PosedProps(Pose(**stance, **arms))


def pointing(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """One arm stretched forward or to the side, about horizontal, elbow nearly straight."""
    stance, arms = _stance_and_arms(rng, walking_share=0.15)
    stance["twist"] = rng.uniform(-0.3, 0.3)
    i = int(rng.random() < 0.75)
    arms = with_arm(arms, i, shoulder_flex=rng.uniform(1.1, 1.9),
                    shoulder_abduction=rng.uniform(0.0, 0.9), elbow_flex=rng.uniform(0.0, 0.25))
    return PosedProps(Pose(**stance, **arms))


def carrying(shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    """Shopping bags hanging from one or both hands, or a box held in front of the belly."""
    s = shape.scale
    stance, arms = _stance_and_arms(rng, walking_share=0.6)
    if rng.random() < 0.6:
        sides = (0, 1) if rng.random() < 0.4 else (int(rng.random() < 0.6),)
        for i in sides:
            arms = with_arm(arms, i, shoulder_flex=0.4 * arms["shoulder_flex"][i],
                            shoulder_abduction=rng.uniform(0.2, 0.35),
                            elbow_flex=rng.uniform(0.05, 0.3))
        pose = Pose(**stance, **arms)
        joints = skeleton(shape, pose)
        bags = []
        for i in sides:
            half = np.array([rng.uniform(0.12, 0.22), rng.uniform(0.04, 0.08),
                             rng.uniform(0.12, 0.2)]) * s
            hand = joints[f"{tuple(SIDES)[i]}_hand"]
            bags.append(Primitives.box(hand - (0.0, 0.0, half[2]), half,
                                       reflectivity=rng.uniform(0.1, 0.6)))
        return PosedProps(pose, carried=Primitives.concat(bags))
    half = np.array([rng.uniform(0.12, 0.2), rng.uniform(0.15, 0.24), rng.uniform(0.1, 0.2)]) * s
    centre = np.array([0.14 * s * shape.bulk + half[0], 0.0, rng.uniform(0.05, 0.25) * s])
    for i, sign in enumerate(_SIGNS):
        target = centre + (0.0, sign * (half[1] + 0.02 * s), -0.3 * half[2])
        arms = with_arm(arms, i, wrist_targets=target, elbow_hints=(-0.2, sign, -1.0))
    box = Primitives.box(centre, half, reflectivity=rng.uniform(0.2, 0.6))
    return PosedProps(Pose(**stance, **arms), carried=box)
