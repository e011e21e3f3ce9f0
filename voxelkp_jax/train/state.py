"""`TrainState`, everything a training step reads and writes, and its jitted initialisation."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from voxelkp_jax.data.batch import Batch


@flax.struct.dataclass
class TrainState:
    """The state of a run (a pytree; checkpoints hold all of it).

    Attributes:
      step: int32 scalar, steps taken, skipped ones included.
      params: the model's parameters.
      batch_stats: the batch norms' running statistics.
      opt_state: the optimizer's state (`voxelkp_jax.train.optim.make_optimizer`).
      rng: uint32 raw key data (`jax.random.wrap_key_data` makes it a key), saved with the
        checkpoints. The model draws no random numbers today (no dropout), so no step reads it;
        a stochastic layer should fold the step number into it so a resumed run draws the same
        keys.
      skipped_steps: int32 scalar, steps whose loss or gradient was not finite and which therefore
        changed nothing but `step` and this count.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: optax.OptState
    rng: jax.Array
    skipped_steps: jax.Array


def create_train_state(model: nn.Module, optimizer: optax.GradientTransformation,
                       example_batch: Batch, rng: jax.Array) -> TrainState:
    """Initialises the model on `example_batch` and the optimizer on its parameters, under
    `jax.jit`: initialising op by op outside jit takes minutes on a full-size model (every sparse
    operator dispatched eagerly), one compiled init takes as long as one compiled forward.

    example_batch: any batch the model accepts (its shapes, not its values, fix the parameters;
    one frame is enough). rng: a key from `jax.random.key`.
    """
    init_rng, state_rng = jax.random.split(rng)

    @jax.jit
    def init(init_rng, state_rng, batch):
        variables = model.init(init_rng, batch.sparse_voxels())
        params = variables["params"]
        return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                          batch_stats=variables.get("batch_stats", {}),
                          opt_state=optimizer.init(params), rng=jax.random.key_data(state_rng),
                          skipped_steps=jnp.zeros((), jnp.int32))

    return init(init_rng, state_rng, example_batch)
