"""The ablations' VoxelNeXt baseline: plain residual stages, no attention, no MLP branch, VoxelNeXt
BEV (sum over z, no offsets, no height conv); same heads.

    python -m experiments.train --config=experiments/configs/voxelnext_baseline.py \
        --workdir=runs/voxelnext --config.input.dataset=folder --config.input.data_dir=data/waymo

Expected (the paper's ablation table, Waymo v2 validation): MPJPE 0.1612 m, PEM 0.2350; not yet
reproduced here (no Waymo access).
"""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.model.ssk = False
    config.model.attention = "none"
    config.model.hybrid = False
    config.model.bev = "voxelnext"
    return config
