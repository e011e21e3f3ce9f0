"""Procedural LiDAR humans: articulated people in street scenes, ray cast by a Waymo-like top LiDAR.

NumPy only and deterministic from a seed. `generate_frame(seed, config)` returns a `FrameRecord`;
`generate_synthetic_frame` also returns what the generator knows (true joints, pose kinds, raw
scan).
"""

from voxelkp_jax.data.sources.synthetic.config import SyntheticConfig
from voxelkp_jax.data.sources.synthetic.generate import (
    SyntheticFrame,
    dataset_frame_seed,
    frame_id_of,
    generate_frame,
    generate_synthetic_frame,
)
from voxelkp_jax.data.sources.synthetic.lidar import LidarConfig

__all__ = ["LidarConfig", "SyntheticConfig", "SyntheticFrame", "dataset_frame_seed", "frame_id_of",
           "generate_frame", "generate_synthetic_frame"]
