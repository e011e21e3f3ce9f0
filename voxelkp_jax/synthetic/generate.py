"""One procedural frame: street, people, scan, labels -> a `FrameRecord`."""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from voxelkp_jax.data.frame import HUMAN, VEHICLE, FrameRecord
from voxelkp_jax.keypoints import NUM_KEYPOINTS, VIS_MISSING
from voxelkp_jax.synthetic.config import check_synthetic_config, synthetic_config
from voxelkp_jax.synthetic.crowd import place_people
from voxelkp_jax.synthetic.given_poses import check_poses
from voxelkp_jax.synthetic.labels import count_points_in_boxes, keypoint_visibility
from voxelkp_jax.synthetic.lidar import Scan, scan
from voxelkp_jax.synthetic.primitives import Primitives
from voxelkp_jax.synthetic.scene import build_street


@dataclasses.dataclass(frozen=True)
class SyntheticFrame:
    """A generated frame with what the generator knows beyond the record.

    Attributes:
      record: the frame record.
      pose_kind: [M] str, pose of each human box ("given" for a given pose, "" for other
        classes).
      pose_index: [M] int, the given pose each human box is drawn in (-1 for sampled poses and
        other classes).
      stature: [M] float, standing height of each human box (0 for other classes).
      true_keypoints: [M, 14, 3] float32, the true joints, also where the label says missing.
      points_in_box: [M] returns inside each box.
      lowest_return: [M] height above the surface of the lowest own return of each object.
      scan: the raw scan (per-return owner, primitive and beam, solved pair count).
      num_placed_humans: people placed before dropping those without returns.
    """

    record: FrameRecord
    pose_kind: np.ndarray
    pose_index: np.ndarray
    stature: np.ndarray
    true_keypoints: np.ndarray
    points_in_box: np.ndarray
    lowest_return: np.ndarray
    scan: Scan
    num_placed_humans: int


def frame_id_of(seed: int) -> str:
    return f"synthetic-{seed}"


def dataset_frame_seed(dataset_seed: int, index: int) -> int:
    """The seed of frame `index` of the dataset made with `dataset_seed` (never shared)."""
    if not 0 <= index < 2 ** 32 or dataset_seed < 0:
        raise ValueError(f"need dataset_seed >= 0 and 0 <= index < 2**32, "
                         f"got {dataset_seed}, {index}")
    return dataset_seed * 2 ** 32 + index


def generate_frame(seed: int, config: ml_collections.ConfigDict | None = None,
                   poses: np.ndarray | None = None) -> FrameRecord:
    """A Waymo-like LiDAR frame with labelled humans and vehicles; same seed, same frame.

    `config`: `synthetic_config()` or a run config's `input.synthetic` (the defaults when None).

    `poses` ([P, 14, 3] keypoints in the project order, metres, any position and heading), when
    given, replace the sampled activities: each person is drawn in one of them (at random, scaled
    to the body, placed as usual), its body built around the given joints, which become its
    keypoint labels.
    """
    return generate_synthetic_frame(seed, config, poses).record


def generate_synthetic_frame(seed: int, config: ml_collections.ConfigDict | None = None,
                             poses: np.ndarray | None = None) -> SyntheticFrame:
    """`generate_frame` with the generator's extra knowledge (see `SyntheticFrame`)."""
    config = synthetic_config() if config is None else config
    check_synthetic_config(config)  # a section read from a run's config.json is checked here
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    poses = None if poses is None else check_poses(poses)
    layout_rng, people_rng, sensor_rng, label_rng = (np.random.default_rng(s) for s in
                                                     np.random.SeedSequence(int(seed)).spawn(4))
    sensor = np.asarray(config.lidar.position, float)
    street = build_street(config, layout_rng)
    people = place_people(street, config, sensor[:2], people_rng, poses)

    objects = [(HUMAN, p.prims, p.box) for p in people]
    objects += [(VEHICLE, v.prims, v.box) for v in street.vehicles]
    prims = Primitives.concat(street.background + [p.scene_props for p in people]
                              + [obj.with_owner(i) for i, (_, obj, _) in enumerate(objects)])
    result = scan(config.lidar, prims, street.ground, sensor_rng)
    xyz = result.points[:, :3].astype(np.float64)

    m = len(objects)
    boxes = np.array([box for _, _, box in objects]).reshape(m, 7)
    box_class = np.array([cls for cls, _, _ in objects], np.int32)
    counts = count_points_in_boxes(xyz, boxes)
    keep = counts >= config.min_points_for_box
    n_people = len(people)

    true_kp = np.repeat(boxes[:, None, :3], NUM_KEYPOINTS, axis=1)
    true_kp[:n_people] = np.array([p.keypoints for p in people]).reshape(n_people, NUM_KEYPOINTS, 3)
    visibility = np.full((m, NUM_KEYPOINTS), VIS_MISSING, np.int8)
    visibility[:n_people] = keypoint_visibility(sensor, true_kp[:n_people], np.arange(n_people),
                                                prims, street.ground, xyz, result.owner,
                                                config.depth_tolerance, config.near_radius)
    labelled = (box_class == HUMAN) & (counts >= config.min_points_for_keypoints)
    dropped = label_rng.random((m, NUM_KEYPOINTS)) < config.missing_keypoint_rate
    missing = ~labelled[:, None] | dropped
    visibility[missing] = VIS_MISSING
    keypoints = np.where(missing[..., None], boxes[:, None, :3], true_kp)

    lowest = np.full(m, np.inf)
    for i in range(m):
        own = xyz[result.owner == i]
        if own.size:
            surface = street.surface_z(*boxes[i, :2])
            lowest[i] = own[:, 2].min() - surface
    record = FrameRecord.create(frame_id_of(seed), result.points, boxes[keep], box_class[keep],
                                keypoints[keep], visibility[keep], labelled[keep])
    return SyntheticFrame(
        record=record,
        pose_kind=np.array([p.kind for p in people] + [""] * (m - n_people))[keep],
        pose_index=np.array([p.pose_index for p in people] + [-1] * (m - n_people), int)[keep],
        stature=np.array([p.shape.stature for p in people] + [0.0] * (m - n_people))[keep],
        true_keypoints=true_kp[keep].astype(np.float32), points_in_box=counts[keep],
        lowest_return=lowest[keep], scan=result,
        num_placed_humans=n_people)

