"""Frame records, data sources (procedural LiDAR humans, Waymo v2 Parquet), augmentation and
batching."""
