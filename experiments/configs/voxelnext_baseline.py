"""The ablations' VoxelNeXt baseline: plain residual stages, no attention, no MLP branch, VoxelNeXt
BEV
(sum over z, no offsets, no height conv); same heads."""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.model.ssk = False
    config.model.attention = "none"
    config.model.hybrid = False
    config.model.bev = "voxelnext"
    return config
