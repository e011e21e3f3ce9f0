"""The paper's VoxelKP on Waymo: full range, 0.1 m voxels, 150k voxel capacity (the shared base).

    python -m experiments.convert_waymo --root WAYMO_V2 --split training --out data/waymo/train
    python -m experiments.convert_waymo --root WAYMO_V2 --split validation --out data/waymo/val
    python -m experiments.train --config=experiments/configs/voxelkp_waymo.py --workdir=runs/waymo \
        --config.input.dataset=folder --config.input.data_dir=data/waymo

Expected (the paper, Waymo v2 v1.4.2 validation, docs/design.md): MPJPE 0.0887 m, OKS AP 0.730,
PEM 0.1695, after the released schedule on 8 GPUs; not yet reproduced here (no Waymo access). Its
train step needs 25.5 GiB at 2 frames as XLA:CPU compiles it, 7.44 GiB with
`--config.train.remat=blocks` (docs/performance.md, Training memory): a GPU config.
"""

from experiments.configs import default


def get_config():
    return default.get_config()
