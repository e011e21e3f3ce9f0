"""A trained run ready to predict: its config, variables and step (`voxelkp_jax.train.restore_step`)
and the `Predictor` built from the config's capacities (`voxelkp_jax.build.predictor`), the
checkpoint checked against the network the config builds (every parameter's shape).

    run = voxelkp_jax.trained.load(workdir)              # the latest checkpoint
    cloud = run.predictor.prepare(points)
    output = run.predictor(run.variables, cloud.points, cloud.mask)

`experiments.eval`, `experiments.predict`, `experiments.export` and `experiments.probe` load a run
here, with the config their `--config.SECTION.KEY=VALUE` overrides make of its config.json
(`experiments.run_config.trained_config`). Like `build`, nothing else in the library imports this
module.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from voxelkp_jax import build
from voxelkp_jax.data.batch import voxelize_points
from voxelkp_jax.evaluation.predictor import Predictor
from voxelkp_jax.sparse.voxelize import POINT_CHANNELS
from voxelkp_jax.train import restore_step
from voxelkp_jax.train.checkpoint import check_fits


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A restored checkpoint of a run folder."""

    workdir: Path
    step: int
    config: ml_collections.ConfigDict
    variables: dict[str, Any]
    predictor: Predictor


def load(workdir: str | os.PathLike, step: int | None = None,
         config: ml_collections.ConfigDict | None = None) -> TrainedRun:
    """The run in `workdir` at checkpoint `step` (None: the latest), its predictor built from
    `config` (None: the run's config.json as `voxelkp_jax.train.restore` reads it). Raises
    `CheckpointError` naming the parameters when the checkpoint does not fit that config."""
    stored, variables, step = restore_step(workdir, step)
    config = stored if config is None else config
    predictor = build.predictor(config)
    check_fits(variables, model_variables(predictor), f"checkpoint {step} of {workdir}")
    return TrainedRun(Path(workdir), step, config, variables, predictor)


def model_variables(predictor: Predictor) -> dict[str, Any]:
    """The shapes of the variables of `predictor`'s model (`jax.ShapeDtypeStruct`s; traced,
    nothing computed)."""
    def init(points, mask):
        voxels, _ = voxelize_points(points[None], mask[None], predictor.batch_config)
        return predictor.model.init(jax.random.key(0), voxels)

    capacity = predictor.point_capacity
    return jax.eval_shape(init, jax.ShapeDtypeStruct((capacity, POINT_CHANNELS), jnp.float32),
                          jax.ShapeDtypeStruct((capacity,), jnp.bool_))
