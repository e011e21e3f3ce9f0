"""Frames, from where they come from to the batches a step consumes.

`frame`: the frame record every source produces, and datasets of them on disk; `clouds`: bare point
clouds from files (`.npy`, `.npz`, KITTI `.bin`) as frame records. `waymo/`: the Waymo Open Dataset
v2 Parquet files to frame records (pyarrow only; the procedural source is its own package,
`voxelkp_jax.synthetic`). `transforms/`: what training does to a frame (filters, ground-truth
pasting, augmentation). `pipeline`: the input iterator that reads, transforms and collates frames;
`batch`: voxelization and padding into fixed-shape batches. `waymo_grid`: the paper's voxel grid.
"""
