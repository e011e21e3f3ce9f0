"""A trained run ready to predict, shared by `experiments.eval`, `experiments.predict` and
`experiments.export`: its config, variables and step (`voxelkp_jax.train.restore_step`) and the
`Predictor` built from the config's capacities.

The config is the run's `config.json`, and like every command these take `--config.SECTION.KEY=
VALUE` overrides (`experiments.run_config`), but only of settings that leave the trained network
as it is (`CHANGEABLE`): scoring (`eval`), decoding (`decode`), the data (`input`) and the
capacities (`model.capacities`, `data.max_voxels`). The config is checked whole, and the
checkpoint against it (every parameter's shape as the config builds the model), before anything
runs: a config.json edited after training is refused with the parameters that differ.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from experiments import run_config
from voxelkp_jax import build
from voxelkp_jax.data.batch import voxelize_points
from voxelkp_jax.evaluation.predictor import Predictor
from voxelkp_jax.sparse.voxelize import POINT_CHANNELS
from voxelkp_jax.train import restore_step, run_dir
from voxelkp_jax.train.checkpoint import check_fits
from voxelkp_jax.train.run_dir import CONFIG_FILE

CHANGEABLE = ("eval.", "decode.", "input.", "model.capacities.", "data.max_voxels")


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A restored checkpoint of a run folder."""

    workdir: Path
    step: int
    config: ml_collections.ConfigDict
    variables: dict[str, Any]
    predictor: Predictor


def split_argv(argv: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """(the `--config.KEY=VALUE` overrides, the other arguments) of a command line (default:
    this process's)."""
    return run_config.split_overrides(sys.argv[1:] if argv is None else argv)


def load(workdir: str | os.PathLike, step: int | None = None,
         overrides: Sequence[str] = ()) -> TrainedRun:
    """The run in `workdir` at checkpoint `step` (None: the latest), its config with
    `overrides` (`--config.KEY=VALUE`, `CHANGEABLE` settings only) applied."""
    for override in overrides:
        key = run_config.OVERRIDE.sub("", override).split("=", 1)[0]
        if not key.startswith(CHANGEABLE):
            raise ValueError(f"{override.split('=', 1)[0]} would change the trained network; "
                             f"after training only {', '.join(k.rstrip('.') for k in CHANGEABLE)}"
                             " settings may change")
    run_dir.read_config_values(workdir)  # a folder without a run is named as such
    config = run_config.load_config(Path(workdir) / CONFIG_FILE, overrides)
    _, variables, step = restore_step(workdir, step)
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
