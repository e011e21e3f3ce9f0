"""The one-cycle schedule and the optimizer against hand-computed values."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments.configs import default
from voxelkp_jax.train.optim import (
    beta1_schedule,
    current_hyperparams,
    learning_rate_schedule,
    make_optimizer,
)

NUM_STEPS = 1000  # peak at step 400


def train_config(**overrides):
    config = default.get_config().train
    config.num_steps = NUM_STEPS
    config.update(overrides)
    return config


@pytest.mark.parametrize("step, lr, beta1", [
    (0, 0.003 / 10, 0.95),                     # start: max / div_factor
    (200, (0.0003 + 0.003) / 2, 0.90),         # halfway up the cosine
    (400, 0.003, 0.85),                        # the peak at 40 % of training
    (700, (0.003 + 3e-8) / 2, 0.90),           # halfway down
    (1000, 0.003 / 10 / 1e4, 0.95),            # end: max / div_factor / final_div_factor
    (1500, 0.003 / 10 / 1e4, 0.95),            # constant past the end
])
def test_schedule_values(step, lr, beta1):
    config = train_config()
    np.testing.assert_allclose(learning_rate_schedule(config)(step), lr, rtol=1e-5)
    np.testing.assert_allclose(beta1_schedule(config)(step), beta1, rtol=1e-6)


def test_schedule_follows_the_cosine_formula_between_the_points():
    config = train_config()
    steps = np.arange(0, NUM_STEPS + 1)
    fraction = np.where(steps < 400, steps / 400, (steps - 400) / 600)
    cosine = 0.5 * (1 + np.cos(np.pi * fraction))
    lr = np.where(steps < 400, 0.003 + (0.0003 - 0.003) * cosine, 3e-8 + (0.003 - 3e-8) * cosine)
    np.testing.assert_allclose(jax.vmap(learning_rate_schedule(config))(steps), lr, rtol=1e-4,
                               atol=1e-10)
    assert np.all(np.diff(lr[:401]) > 0) and np.all(np.diff(lr[400:]) < 0)


def test_adamw_update_uses_the_scheduled_learning_rate_and_decoupled_decay():
    config = train_config()
    optimizer = make_optimizer(config)
    params = {"w": jnp.array([1.0, -2.0, 3.0])}
    grads = {"w": jnp.array([0.5, 0.25, -4.0])}
    state = optimizer.init(params)
    updates, state = optimizer.update(grads, state, params)
    # Adam's first bias-corrected step is g / |g| whatever beta1 and beta2 are.
    lr, wd = 0.0003, 0.01
    expected = -lr * (np.sign(grads["w"]) + wd * params["w"])
    np.testing.assert_allclose(updates["w"], expected, rtol=1e-4)
    hyperparams = current_hyperparams(state)
    np.testing.assert_allclose(hyperparams["learning_rate"], lr, rtol=1e-6)
    np.testing.assert_allclose(hyperparams["b1"], 0.95, rtol=1e-6)


def test_gradients_are_clipped_to_the_global_norm():
    optimizer = make_optimizer(train_config(grad_clip_norm=1.0))
    params = {"a": jnp.zeros(2), "b": jnp.zeros(1)}
    grads = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([4.0])}   # global norm 5
    state = optimizer.init(params)
    _, state = optimizer.update(grads, state, params)
    # Adam's first moment after one step is (1 - beta1) times the clipped gradient.
    mu = optax.tree_utils.tree_get(state, "mu")
    np.testing.assert_allclose(mu["a"], 0.05 * np.array([0.6, 0.0]), rtol=1e-5)
    np.testing.assert_allclose(mu["b"], 0.05 * np.array([0.8]), rtol=1e-5)


def test_zero_steps_are_refused():
    with pytest.raises(ValueError, match="num_steps"):
        make_optimizer(train_config(num_steps=0))
