"""Procedural LiDAR humans: articulated people in street scenes, ray cast by a Waymo-like top LiDAR.

NumPy only and deterministic from a seed. `generate_frame(seed, config)` returns a `FrameRecord`
(`config`: `synthetic_config(...)`, a locked ConfigDict as the run config's `input.synthetic`);
`generate_synthetic_frame` also returns what the generator knows (true joints, pose kinds, raw
scan). It produces what the other sources do, `voxelkp_jax.data.frame.FrameRecord`s, and imports
only that, the Waymo grid, `keypoints` and `settings` of the project; docs/synthetic.md describes
it.
"""

from voxelkp_jax.synthetic.config import check_synthetic_config, synthetic_config
from voxelkp_jax.synthetic.generate import (
    SyntheticFrame,
    dataset_frame_seed,
    frame_id_of,
    generate_frame,
    generate_synthetic_frame,
)
from voxelkp_jax.synthetic.lidar import lidar_config

__all__ = ["SyntheticFrame", "check_synthetic_config", "dataset_frame_seed", "frame_id_of",
           "generate_frame", "generate_synthetic_frame", "lidar_config", "synthetic_config"]
