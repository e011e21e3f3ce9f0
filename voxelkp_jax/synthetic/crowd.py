"""People: who they are (shape), what they do (pose), where they stand (placement, groups)."""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from voxelkp_jax.synthetic.body import BodyShape, keypoint_array, skeleton
from voxelkp_jax.synthetic.given_poses import given_skeleton
from voxelkp_jax.synthetic.labels import tight_box
from voxelkp_jax.synthetic.poses import CHILD_KINDS, POSE_KINDS, sample_pose
from voxelkp_jax.synthetic.primitives import Primitives, rot_z
from voxelkp_jax.synthetic.scene import Street
from voxelkp_jax.synthetic.solids import body_primitives

_BAGS = ("none", "backpack", "shoulder_bag", "hand_bag")
_MOVING = ("walking", "running", "cycling", "pushing")
GIVEN = "given"  # the kind of a person drawn in a given pose


@dataclasses.dataclass(frozen=True)
class Person:
    """A placed person in the vehicle frame.

    Attributes:
      kind: pose kind (GIVEN for a given pose); shape: the body.
      prims: the person's geometry, with anything carried (a bicycle); inside `box`.
      scene_props: geometry the pose needs that is not the person's (a bench).
      keypoints: [14, 3] true joint positions.
      box: [7] tight box around `prims`.
      pose_index: which given pose the person is drawn in, -1 for a sampled pose.
    """

    kind: str
    shape: BodyShape
    prims: Primitives
    scene_props: Primitives
    keypoints: np.ndarray
    box: np.ndarray
    pose_index: int = -1


def sample_shape(config: ml_collections.ConfigDict, rng: np.random.Generator,
                 child: bool = False) -> BodyShape:
    """A random body; a child's for `child`, else a child's with `config.child_fraction`."""
    child = rng.random() < config.child_fraction or child
    stature = rng.uniform(1.0, 1.45) if child else float(np.clip(rng.normal(1.71, 0.09), 1.5, 2.0))
    return BodyShape(stature=stature, bulk=float(np.clip(rng.normal(1.0, 0.1), 0.8, 1.35)),
                     looseness=rng.uniform(0.0, 0.3) if rng.random() < 0.4 else 0.0,
                     coat=bool(rng.random() < 0.15),
                     bag=str(rng.choice(_BAGS, p=(0.55, 0.2, 0.15, 0.1))),
                     skin=rng.uniform(0.2, 0.5), top=rng.uniform(0.05, 0.7),
                     bottom=rng.uniform(0.05, 0.5))


def make_person(kind: str, shape: BodyShape, xy, heading: float, surface_z: float,
                rng: np.random.Generator, given_pose: np.ndarray | None = None,
                pose_index: int = -1) -> Person:
    """Poses `shape` (a sampled pose of `kind`, or `given_pose` [14, 3] scaled to the body), turns
    it to `heading` and stands its lowest point on `surface_z` at `xy` (lifted in a flight
    phase)."""
    if given_pose is None:
        posed = sample_pose(kind, shape, rng)
        joints = skeleton(shape, posed.pose)
        carried, scene, lift = posed.carried, posed.scene, posed.lift
    else:
        joints = given_skeleton(shape, given_pose)
        carried, scene, lift = Primitives.empty(), Primitives.empty(), 0.0
    body = Primitives.concat([body_primitives(shape, joints), carried])
    everything = Primitives.concat([body, scene])
    lowest = np.min(everything.centres()[:, 2] - everything.half_extents_along(np.eye(3))[:, 2])
    shift = np.array([xy[0], xy[1], surface_z - lowest + lift])
    rot = rot_z(heading)
    body = body.transformed(rot, shift)
    return Person(kind=kind, shape=shape, prims=body, scene_props=scene.transformed(rot, shift),
                  keypoints=keypoint_array(joints) @ rot.T + shift, box=tight_box(body, heading),
                  pose_index=pose_index)


def _footprint(person: Person) -> tuple:
    prims = Primitives.concat([person.prims, person.scene_props])
    box = tight_box(prims, person.box[6])
    return (box[0], box[1], box[3], box[4], box[6])


def place_people(street: Street, config: ml_collections.ConfigDict, sensor_xy,
                 rng: np.random.Generator, poses: np.ndarray | None = None,
                 tries: int = 200) -> list[Person]:
    """Places `num_humans` people at skewed log-uniform distances, some in groups.

    With `poses` ([P, 14, 3], checked by `given_poses.check_poses`) every person takes one of
    them, drawn at random, instead of a sampled activity. A person that finds no free walkable spot
    in `tries` attempts is left out.
    """
    kinds, weights = zip(*config.pose_weights, strict=True)
    unknown = set(kinds) - set(POSE_KINDS)
    if unknown:
        raise ValueError(f"unknown pose kinds {sorted(unknown)} in pose_weights; "
                         f"choose from {POSE_KINDS}")
    p = np.asarray(weights, float) / np.sum(weights)
    lo, hi = config.num_humans
    d_lo, d_hi = config.human_distance
    people: list[Person] = []
    for _ in range(rng.integers(lo, hi + 1)):
        kind = GIVEN if poses is not None else str(rng.choice(kinds, p=p))
        index = int(rng.integers(len(poses))) if poses is not None else -1
        shape = sample_shape(config, rng, child=kind in CHILD_KINDS)
        grouped = bool(people) and rng.random() < config.group_probability
        for _ in range(tries):
            if grouped:
                leader = people[-1]
                xy = leader.box[:2] + rng.uniform(0.7, 1.6) * _unit(rng.uniform(0, 2 * np.pi))
                heading = leader.box[6] + rng.normal(0, 0.3)
            else:
                distance = d_lo * (d_hi / d_lo) ** (rng.random() ** config.distance_skew)
                xy = _spot_at_distance(street, sensor_xy, distance, rng)
                along_street = kind in _MOVING and rng.random() < 0.75
                heading = (rng.choice([0.0, np.pi]) + rng.normal(0, 0.25)) if along_street \
                    else rng.uniform(-np.pi, np.pi)
            gap = np.linalg.norm(xy - np.asarray(sensor_xy))
            if not d_lo <= gap <= d_hi or not street.is_walkable(*xy):
                continue
            person = make_person(kind, shape, xy, heading, street.surface_z(*xy), rng,
                                 None if poses is None else poses[index], index)
            footprint = _footprint(person)
            if street.footprints.overlaps(footprint, margin=0.05):
                continue
            street.footprints.add(footprint)
            people.append(person)
            break
    return people


def _spot_at_distance(street: Street, sensor_xy, distance: float, rng) -> np.ndarray:
    """A point `distance` from the sensor on the walkable strip (so far spots are not rarer)."""
    lo, hi = street.walkable_y
    lo, hi = max(lo - sensor_xy[1], -distance), min(hi - sensor_xy[1], distance)
    dy = rng.uniform(lo, hi) if lo < hi else rng.uniform(-distance, distance)
    dx = np.sqrt(max(distance ** 2 - dy ** 2, 0.0)) * rng.choice([-1.0, 1.0])
    return np.asarray(sensor_xy, float) + (dx, dy)


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])
