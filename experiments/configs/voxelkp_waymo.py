"""The paper's VoxelKP on Waymo: full range, 0.1 m voxels, 150k voxel capacity (the shared base)."""

from experiments.configs import default


def get_config():
    return default.get_config()
