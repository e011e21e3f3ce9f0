"""A trained run ready to predict, shared by `experiments.eval`, `experiments.predict` and
`experiments.export`: its config, variables and step (`voxelkp_jax.train.restore_step`) and the
`Predictor` built from the config's capacities."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import ml_collections

from experiments import inputs
from voxelkp_jax.predictor import Predictor
from voxelkp_jax.train import restore_step


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A restored checkpoint of a run folder."""

    workdir: Path
    step: int
    config: ml_collections.ConfigDict
    variables: dict[str, Any]
    predictor: Predictor


def load(workdir: str | os.PathLike, step: int | None = None) -> TrainedRun:
    """The run in `workdir` at checkpoint `step` (None: the latest)."""
    config, variables, step = restore_step(workdir, step)
    predictor = Predictor(inputs.batch_config(config), config.model, config.decode)
    return TrainedRun(Path(workdir), step, config, variables, predictor)
