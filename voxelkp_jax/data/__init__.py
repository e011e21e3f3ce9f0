"""Frames, from their sources to the batches a step consumes.

`frame`: the frame record every source produces, and datasets of them on disk. `sources/`: where
frames come from (procedural LiDAR humans, Waymo v2 Parquet). `transforms/`: what training does to
a frame (filters, ground-truth pasting, augmentation). `pipeline`: the input iterator that reads,
transforms and collates frames; `batch`: voxelization and padding into fixed-shape batches.
"""
