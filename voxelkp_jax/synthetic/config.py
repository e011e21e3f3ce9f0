"""Everything a procedural frame depends on besides its seed."""

from __future__ import annotations

import ml_collections

from voxelkp_jax import settings
from voxelkp_jax.synthetic.lidar import check_lidar_config, lidar_config

DEFAULT_POSE_WEIGHTS = (("standing", 0.12), ("walking", 0.26), ("running", 0.08), ("cycling", 0.1),
                        ("crouching", 0.04), ("sitting", 0.08), ("arms_folded", 0.03),
                        ("hands_in_pockets", 0.04), ("phoning", 0.05), ("carrying", 0.06),
                        ("pushing", 0.03), ("waving", 0.02), ("pointing", 0.02), ("bending", 0.02),
                        ("jumping", 0.02), ("playing", 0.03))


def synthetic_config(**overrides) -> ml_collections.ConfigDict:
    """Scene, people, sensor and labelling settings of `generate_frame`, `overrides` applied
    (`lidar=dict(...)` for the sensor's) and checked.

    Settings:
      num_humans: (min, max) people placed per frame, inclusive.
      human_distance: (min, max) horizontal distance of a person from the sensor, metres.
      distance_skew: distances are `min * (max / min) ** (u ** distance_skew)`, u ~ U[0, 1]: 1 is
        log-uniform, larger values favour near people; 1.3 puts the mean distance of labelled
        humans near Waymo's 14.5 m.
      group_probability: chance that a person joins the previous one's group (close by, so they
        occlude each other).
      pose_weights: (pose kind, weight) pairs.
      child_fraction: share of children (stature 1.0 to 1.45 m) among people, besides those
        playing (always children).
      max_slope: largest ground gradient along x and y.
      curbs, buildings, vehicles, poles, vegetation: scene clutter toggles.
      missing_keypoint_rate: chance that a labelled keypoint is left unlabelled (visibility 0).
      min_points_for_box: objects with fewer returns inside their box get no label at all.
      min_points_for_keypoints: people with fewer returns inside their box get a box but no
      keypoints.
      depth_tolerance, near_radius: visibility test parameters (see `labels.keypoint_visibility`).
      lidar: the sensor, `lidar.lidar_config` (its `max_range` is the frame's range).
    """
    config = settings.section(dict(
        num_humans=(1, 15),
        human_distance=(3.0, 50.0),
        distance_skew=1.3,
        group_probability=0.3,
        pose_weights=DEFAULT_POSE_WEIGHTS,
        child_fraction=0.12,
        max_slope=0.03,
        curbs=True,
        buildings=True,
        vehicles=True,
        poles=True,
        vegetation=True,
        missing_keypoint_rate=0.03,
        min_points_for_box=1,
        min_points_for_keypoints=10,
        depth_tolerance=0.15,
        near_radius=0.25,
        lidar=lidar_config(),
    ), overrides, "synthetic")
    check_synthetic_config(config)
    return config


def check_synthetic_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first setting the generator cannot use."""
    lo, hi = config.num_humans
    if not 0 <= lo <= hi:
        raise ValueError(f"num_humans must be (min, max) with 0 <= min <= max, "
                         f"got {tuple(config.num_humans)}")
    d_lo, d_hi = config.human_distance
    if not 0 < d_lo <= d_hi:
        raise ValueError(f"human_distance must be (min, max) with 0 < min <= max, got "
                         f"{tuple(config.human_distance)}")
    if config.distance_skew <= 0:
        raise ValueError(f"distance_skew must be positive, got {config.distance_skew}")
    weights = [w for _, w in config.pose_weights]
    if min(weights, default=-1) < 0 or sum(weights) <= 0:
        raise ValueError("pose_weights need non-negative weights with a positive sum")
    for name in ("group_probability", "child_fraction", "missing_keypoint_rate"):
        if not 0.0 <= config[name] <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {config[name]}")
    check_lidar_config(config.lidar)
