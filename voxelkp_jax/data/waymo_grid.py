"""The voxel grid of the paper's Waymo runs (docs/design.md, Voxelization), defined once for the
configs, the batcher's defaults, the procedural data's statistics and the benchmarks."""

WAYMO_POINT_RANGE = (-75.2, -75.2, -2.0, 75.2, 75.2, 4.0)  # x0, y0, z0, x1, y1, z1 (metres)
WAYMO_VOXEL_SIZE = (0.1, 0.1, 0.1)                          # x, y, z (metres)
