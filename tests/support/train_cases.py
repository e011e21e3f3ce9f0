"""A tiny trainable configuration and batches of the tiny scenes, shared by the trainer tests (and
the multi-device check they run in a subprocess)."""

import numpy as np

from experiments.configs import default
from support.tiny_scenes import make_scene
from voxelkp_jax.data.batch import Batch, BatchConfig, Batcher

# 25.6 m square at 0.2 m x 0.2 m x 0.1 m: sparse shape (61, 128, 128), head grid 16 x 16 cells of
# 1.6 m. The z extents halve as on Waymo (61, 31, 16, 8, 4, 2), as the height collapse needs.
POINT_RANGE = (-12.8, -12.8, -2.0, 12.8, 12.8, 4.0)
VOXEL_SIZE = (0.2, 0.2, 0.1)
VOXELS_PER_FRAME = 256


def tiny_config():
    """The default config with a few channels, one SSK stage (its squeeze batch norm is what
    needs the replicas' samples) and no attention or hybrid branch (fewer ops to compile)."""
    config = default.get_config()
    config.data.point_range = POINT_RANGE
    config.data.voxel_size = VOXEL_SIZE
    config.data.max_voxels = VOXELS_PER_FRAME
    config.model.update(dict(
        stem_channels=4, conv2_channels=8, stem_blocks=1, stage_channels=(8, 8, 8, 8),
        block_layout="ssk;res;res;res", attention="none", hybrid=False, compensated_channels=12,
        neck_channels=12, head_channels=8,
        capacities=dict(conv2=1200, conv3=600, conv4=250, conv5=100, conv6=40, bev=150,
                        neck=250)))
    config.train.num_steps = 10
    # Adam's first steps are sign(g) x lr, so gradients that are zero but for float noise (a
    # bias ahead of a batch norm) would step +-lr at random; a larger epsilon makes the update
    # continuous in the gradient, which lets the drivers' parameters be compared.
    config.train.adam_epsilon = 1e-3
    return config


def batch_of_scenes(seeds) -> Batch:
    """One frame per seed: three humans with keypoints among background points."""
    batcher = Batcher(BatchConfig(point_range=POINT_RANGE, voxel_size=VOXEL_SIZE,
                                  max_voxels=VOXELS_PER_FRAME, point_capacity=512,
                                  max_objects=4))
    frames = [make_scene(seed, with_vehicle=False) for seed in seeds]
    return batcher(frames, np.random.default_rng(0))
