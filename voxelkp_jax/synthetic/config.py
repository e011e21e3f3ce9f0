"""Everything a procedural frame depends on besides its seed."""

from __future__ import annotations

import dataclasses
from typing import Any

from voxelkp_jax.synthetic.lidar import LidarConfig

DEFAULT_POSE_WEIGHTS = (("standing", 0.12), ("walking", 0.26), ("running", 0.08), ("cycling", 0.1),
                        ("crouching", 0.04), ("sitting", 0.08), ("arms_folded", 0.03),
                        ("hands_in_pockets", 0.04), ("phoning", 0.05), ("carrying", 0.06),
                        ("pushing", 0.03), ("waving", 0.02), ("pointing", 0.02), ("bending", 0.02),
                        ("jumping", 0.02), ("playing", 0.03))


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Scene, people, sensor and labelling parameters of `generate_frame`.

    Attributes:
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
      lidar: the sensor (its `max_range` is the frame's range).
    """

    num_humans: tuple[int, int] = (1, 15)
    human_distance: tuple[float, float] = (3.0, 50.0)
    distance_skew: float = 1.3
    group_probability: float = 0.3
    pose_weights: tuple[tuple[str, float], ...] = DEFAULT_POSE_WEIGHTS
    child_fraction: float = 0.12
    max_slope: float = 0.03
    curbs: bool = True
    buildings: bool = True
    vehicles: bool = True
    poles: bool = True
    vegetation: bool = True
    missing_keypoint_rate: float = 0.03
    min_points_for_box: int = 1
    min_points_for_keypoints: int = 10
    depth_tolerance: float = 0.15
    near_radius: float = 0.25
    lidar: LidarConfig = LidarConfig()

    def __post_init__(self):
        lo, hi = self.num_humans
        if not 0 <= lo <= hi:
            raise ValueError(f"num_humans must be (min, max) with 0 <= min <= max, "
                             f"got {self.num_humans}")
        d_lo, d_hi = self.human_distance
        if not 0 < d_lo <= d_hi:
            raise ValueError(f"human_distance must be (min, max) with 0 < min <= max, got "
                             f"{self.human_distance}")
        if self.distance_skew <= 0:
            raise ValueError(f"distance_skew must be positive, got {self.distance_skew}")
        weights = [w for _, w in self.pose_weights]
        if min(weights, default=-1) < 0 or sum(weights) <= 0:
            raise ValueError("pose_weights need non-negative weights with a positive sum")
        for name in ("group_probability", "child_fraction", "missing_keypoint_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary (tuples become lists); `from_dict` reads it back."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> SyntheticConfig:
        values = dict(values)
        if "lidar" in values:
            lidar = dict(values["lidar"])
            if "position" in lidar:
                lidar["position"] = tuple(lidar["position"])
            values["lidar"] = LidarConfig(**lidar)
        for name in ("num_humans", "human_distance"):
            if name in values:
                values[name] = tuple(values[name])
        if "pose_weights" in values:
            values["pose_weights"] = tuple((str(k), float(w)) for k, w in values["pose_weights"])
        return cls(**values)
