"""Where frames come from: each source produces `FrameRecord`s (`voxelkp_jax.data.frame`).

`synthetic`: procedural LiDAR humans in street scenes (NumPy only). `waymo`: the Waymo Open Dataset
v2 Parquet files (pyarrow only). Neither is imported here, so using one does not load the other.
"""

__all__ = ["synthetic", "waymo"]
