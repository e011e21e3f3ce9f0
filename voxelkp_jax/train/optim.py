"""The optimizer of the training recipe (docs/design.md, Training): AdamW with decoupled weight
decay, the one-cycle schedule of the learning rate and of Adam's beta1, global-norm clipping.

The one-cycle schedule is the one OpenPCDet's released configs train with (fastai's OneCycle):
over the first `pct_start` of `num_steps` the learning rate rises from peak / div_factor to the
peak along half a cosine, then falls along half a cosine to peak / div_factor / final_div_factor
(0.003 / 10 / 1e4 = 3e-8 with the recipe's numbers: OneCycle's `low_lr / 1e4` end point). Beta1
moves the opposite way in phase with it: beta1_max -> beta1_min at the peak -> beta1_max.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import ml_collections
import optax

Schedule = Callable[[jax.Array | int], jax.Array]


def peak_step(train_config: ml_collections.ConfigDict) -> int:
    """The step at which the learning rate peaks (OneCycle rounds the rising phase down)."""
    return int(train_config.pct_start * train_config.num_steps)


def cosine_cycle(start: float, peak: float, end: float, peak_at: int, num_steps: int) -> Schedule:
    """start -> peak over steps [0, peak_at], then peak -> end over [peak_at, num_steps], each half
    a cosine; constant beyond num_steps. step: int or int32 scalar -> float32 scalar."""
    rise, fall = max(peak_at, 1), max(num_steps - peak_at, 1)

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        rising = step < peak_at
        fraction = jnp.clip(jnp.where(rising, step / rise, (step - peak_at) / fall), 0.0, 1.0)
        first = jnp.where(rising, start, peak)
        last = jnp.where(rising, peak, end)
        return last + (first - last) * 0.5 * (1.0 + jnp.cos(jnp.pi * fraction))

    return schedule


def learning_rate_schedule(train_config: ml_collections.ConfigDict) -> Schedule:
    """The one-cycle learning rate of `config.train`."""
    c = train_config
    initial = c.peak_learning_rate / c.div_factor
    return cosine_cycle(initial, c.peak_learning_rate, initial / c.final_div_factor,
                        peak_step(c), c.num_steps)


def beta1_schedule(train_config: ml_collections.ConfigDict) -> Schedule:
    """Adam's beta1, cycled against the learning rate: high while it is low, low at its peak."""
    c = train_config
    return cosine_cycle(c.beta1_max, c.beta1_min, c.beta1_max, peak_step(c), c.num_steps)


def make_optimizer(train_config: ml_collections.ConfigDict) -> optax.GradientTransformation:
    """Clip by global norm, then AdamW, with the learning rate and beta1 following their
    schedules.

    Both are injected hyperparameters (`current_hyperparams` reads the values the last update
    used). The schedules advance with the optimizer's own update count, so a skipped (non-finite)
    step does not move them.
    """
    c = train_config
    if c.num_steps < 1:
        raise ValueError(f"train.num_steps must be at least 1, got {c.num_steps}")

    def clipped_adamw(learning_rate, b1):
        return optax.chain(
            optax.clip_by_global_norm(c.grad_clip_norm),
            optax.adamw(learning_rate, b1=b1, b2=c.beta2, eps=c.adam_epsilon,
                        weight_decay=c.weight_decay))

    return optax.inject_hyperparams(clipped_adamw)(
        learning_rate=learning_rate_schedule(c), b1=beta1_schedule(c))


def current_hyperparams(opt_state: optax.OptState) -> dict[str, jax.Array]:
    """{"learning_rate", "b1"} float32 scalars of the last update of a `make_optimizer` state."""
    return dict(opt_state.hyperparams)
