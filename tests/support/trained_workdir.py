"""A tiny run folder as the trainer leaves it (config.json and one checkpoint), made without
training: the train state is initialised (`create_train_state`, one jitted init) and saved
through the trainer's `Checkpoints`. The config is tests/configs/tiny_train.py with the decoder's
score threshold at 0 and the visibility head's bias at 2 (visible), so even the untrained heads
yield humans with visible keypoints for the metrics, and one residual block per stage, which
halves the compile."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax import build, inputs
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.train import run_dir
from voxelkp_jax.train.checkpoint import Checkpoints
from voxelkp_jax.train.optim import make_optimizer
from voxelkp_jax.train.state import create_train_state

TINY_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "tiny_train.py"
STEP = 2


def tiny_config(data_dir: Path):
    spec = importlib.util.spec_from_file_location("tiny_train", TINY_CONFIG)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config()
    config.input.data_dir = str(data_dir)
    config.input.train_frames = 2
    config.decode.score_threshold = 0.0
    config.model.block_layout = "res;res;res;res"
    return config


def make_run(workdir: Path, data_dir: Path) -> Path:
    """Writes the run folder and its data splits (2 training, 2 validation frames)."""
    config = tiny_config(data_dir)
    root = run_dir.prepare(workdir, config)
    splits = inputs.open_splits(config.input)
    batcher = build.batcher(config)
    example = batcher([splits["train"][0]], np.random.default_rng(0))
    state = create_train_state(build_model(config.model, batch_size=1),
                               make_optimizer(config.train), example, jax.random.key(0))
    params = jax.tree.map(lambda x: x, state.params)  # a copy to change
    params["heads"]["vis"]["bias"] = jnp.full_like(params["heads"]["vis"]["bias"], 2.0)
    state = state.replace(params=params)
    with Checkpoints(root, asynchronous=False) as checkpoints:
        checkpoints.save(STEP, state, {"epoch": 0, "index": 0})
    return root
