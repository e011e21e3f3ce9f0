"""The paper-size VoxelKP on full-range procedural frames: the config for a GPU.

Everything of the paper (docs/design.md, Network, Training): the Waymo point range and 0.1 m
voxels (sparse shape (61, 1504, 1504)), the released block layout with SSK, box attention, hybrid
branch, spatial BEV and channel compensation at full width, the default capacities, 2 frames per
device, the full augmentation. The procedural generator's default street scene (buildings, parked
cars, trees, poles, people 3 to 50 m away, a Waymo TOP-like 64 x 2650 LiDAR): about 150k points
and 59k voxels a frame. The splits are made on first use (2.5 s a frame on one CPU core, so the
default 2000 + 200 frames take about an hour on 8 generator processes); point
`input.data_dir` at a copy to reuse them.

    python -m experiments.train --config=experiments/configs/synthetic_full.py --workdir=runs/full

Expected: not measured yet; it needs a GPU of 32 GB or more (its train step needs 25.5 GiB at 2
frames as XLA:CPU compiles it, docs/performance.md), and no GPU run has been made.
"""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.input.data_dir = "data/synthetic_full"
    config.input.generator_workers = 8
    config.train.num_steps = 30_000
    config.train.checkpoint_every = 1_000
    config.eval.every = 5_000
    return config
