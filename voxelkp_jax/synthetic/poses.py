"""The pose repertoire: every activity a procedural person can be drawn in, by name.

Each sampler takes a body shape and a generator and returns the pose with its props
(`PosedProps`, in the body frame). Activities live in `gaits` (walking, running, jumping),
`gestures` (standing with the arms doing something), `postures` (crouching, bending, sitting,
children playing) and `wheels` (cycling, pushing a bicycle or a stroller).
"""

from __future__ import annotations

import numpy as np

from voxelkp_jax.synthetic.body import BodyShape
from voxelkp_jax.synthetic.gaits import jumping, running, walking
from voxelkp_jax.synthetic.gestures import (
    arms_folded,
    carrying,
    hands_in_pockets,
    phoning,
    pointing,
    standing,
    waving,
)
from voxelkp_jax.synthetic.pose_parts import PosedProps
from voxelkp_jax.synthetic.postures import bending, crouching, playing, sitting
from voxelkp_jax.synthetic.wheels import cycling, pushing

SAMPLERS = {"standing": standing, "walking": walking, "running": running, "cycling": cycling,
            "crouching": crouching, "sitting": sitting, "arms_folded": arms_folded,
            "hands_in_pockets": hands_in_pockets, "phoning": phoning, "carrying": carrying,
            "pushing": pushing, "waving": waving, "pointing": pointing, "bending": bending,
            "jumping": jumping, "playing": playing}
POSE_KINDS = tuple(SAMPLERS)
CHILD_KINDS = ("playing",)  # always drawn with a child's body

__all__ = ["CHILD_KINDS", "POSE_KINDS", "SAMPLERS", "PosedProps", "sample_pose"]


def sample_pose(kind: str, shape: BodyShape, rng: np.random.Generator) -> PosedProps:
    if kind not in SAMPLERS:
        raise ValueError(f"unknown pose kind {kind!r}; choose from {POSE_KINDS}")
    return SAMPLERS[kind](shape, rng)
