"""Procedural LiDAR humans: articulated people in street scenes, ray cast by a Waymo-like top LiDAR.

NumPy only and deterministic from a seed. `generate_frame(seed, config)` returns a `FrameRecord`;
`generate_synthetic_frame` also returns what the generator knows (true joints, pose kinds, raw
scan). It produces what the other sources do, `voxelkp_jax.data.frame.FrameRecord`s, and imports
only that, the Waymo grid and `keypoints` of the project; docs/synthetic.md describes it.
"""

from voxelkp_jax.synthetic.config import SyntheticConfig
from voxelkp_jax.synthetic.generate import (
    SyntheticFrame,
    dataset_frame_seed,
    frame_id_of,
    generate_frame,
    generate_synthetic_frame,
)
from voxelkp_jax.synthetic.lidar import LidarConfig

__all__ = ["LidarConfig", "SyntheticConfig", "SyntheticFrame", "dataset_frame_seed", "frame_id_of",
           "generate_frame", "generate_synthetic_frame"]
