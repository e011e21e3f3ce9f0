"""What a run builds from its config, in one place. Each builder takes the whole run config
(experiments/configs/default.py defines its sections) and reads the sections named here, so every
command, benchmark and test builds the same objects from the same settings:

    grid = build.head_grid(config)          # data: the voxelization; model: its strides
    batcher = build.batcher(config)         # data; input: point capacity, objects per frame
    driver = build.train_driver(config)     # train: driver, optimizer, batch size; model; loss
    predictor = build.predictor(config)     # data; input: point capacity; model; decode

The network itself is `voxelkp_jax.model.build_model(config.model, batch_size=B)`, which the
driver, the predictor and validation call for their batch sizes. This module sits above `model`,
`data`, `train` and `evaluation`; of the library only `voxelkp_jax.trained` imports it.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import ml_collections

from voxelkp_jax.data.batch import BatchConfig, Batcher
from voxelkp_jax.evaluation.predictor import Predictor
from voxelkp_jax.model import grid as model_grid
from voxelkp_jax.train.optim import make_optimizer
from voxelkp_jax.train.step import TrainDriver, make_train_step


def head_grid(config: ml_collections.ConfigDict) -> model_grid.HeadGrid:
    """Where the head cells of `config.model`'s network lie for the voxels of `config.data`."""
    return model_grid.head_grid(config.data.point_range, config.data.voxel_size, config.model)


def batch_config(config: ml_collections.ConfigDict) -> BatchConfig:
    """The batcher's settings: the voxelization of `config.data`, the point capacity and the
    objects per frame of `config.input`."""
    data = config.data
    return BatchConfig(point_range=tuple(data.point_range), voxel_size=tuple(data.voxel_size),
                       max_points_per_voxel=data.max_points_per_voxel,
                       point_features=data.point_features,
                       max_voxels=data.max_voxels, point_capacity=config.input.point_capacity,
                       max_objects=config.input.max_objects)


def batcher(config: ml_collections.ConfigDict) -> Batcher:
    """Frames -> fixed-shape batches, as training, validation and the benchmarks make them."""
    return Batcher(batch_config(config))


def train_driver(config: ml_collections.ConfigDict, *, kind: str | None = None,
                 batch_size: int | None = None,
                 devices: Sequence[jax.Device] | None = None) -> TrainDriver:
    """The training step of `config.train.driver` (or `kind`) for `config.train.batch_size` (or
    `batch_size`) frames per device, with the optimizer, rematerialisation and compute dtype of
    `config.train`, the loss of `config.loss` and the network of `config.model`; devices: the
    mesh (default all)."""
    return make_train_step(config.train.driver if kind is None else kind,
                           model_config=config.model, optimizer=make_optimizer(config.train),
                           grid=head_grid(config), loss_config=config.loss,
                           batch_size=config.train.batch_size if batch_size is None
                           else batch_size, devices=devices, remat=config.train.remat,
                           compute_dtype=config.train.compute_dtype)


def predictor(config: ml_collections.ConfigDict, seed: int = 0) -> Predictor:
    """One frame's points -> its humans, compiled for the config's capacities (`seed`: which
    points stay when more than `input.point_capacity` lie in range)."""
    return Predictor(batch_config(config), config.model, config.decode, seed=seed)
