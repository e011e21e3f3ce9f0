"""train.remat and train.compute_dtype (docs/performance.md, Training memory): rematerialising
blocks or stages changes neither the parameters nor the gradients, and bfloat16 training stays
finite and near float32."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from support.train_cases import batch_of_scenes, tiny_config
from voxelkp_jax import build
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.nn.remat import REMAT_KINDS
from voxelkp_jax.train.state import create_train_state
from voxelkp_jax.train.step import train_loss

# Relative to the largest gradient entry: recomputed activations are the same float32 ops, but XLA
# may fuse and order them differently inside a rematerialised part.
REMAT_GRAD_TOLERANCE = 1e-5


def every_block_config():
    """tiny_config with every block kind and part that remat wraps: SSK, residual and box
    attention blocks, the hybrid branch."""
    config = tiny_config()
    config.model.update(dict(block_layout="ssk;res;res,attn;res,attn", attention="box",
                             hybrid=True))
    return config


@pytest.mark.slow  # three compiles of a tiny model's gradient
def test_remat_keeps_parameters_and_gradients():
    config = every_block_config()
    batch = batch_of_scenes([0, 1])
    driver = build.train_driver(config)
    state = driver.init_state(batch, jax.random.key(0))
    grads = {}
    for remat in REMAT_KINDS:
        model = build_model(config.model, batch_size=2, remat=remat)
        # The parameters' paths and shapes, traced without compiling a second init.
        fresh = jax.eval_shape(functools.partial(create_train_state, model, driver.optimizer),
                               batch, jax.random.key(0))
        assert jax.tree.map(lambda x: (x.shape, x.dtype), fresh.params) == jax.tree.map(
            lambda x: (x.shape, x.dtype), state.params), remat
        loss = functools.partial(train_loss, batch_stats=state.batch_stats, batch=batch,
                                 model=model, grid=build.head_grid(config),
                                 loss_config=config.loss)
        grads[remat] = jax.jit(jax.grad(lambda p, loss=loss: loss(p)[0]))(state.params)
    scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(grads["none"]))
    assert scale > 0
    for remat in REMAT_KINDS[1:]:
        worst = max(float(jnp.max(jnp.abs(a - b))) for a, b in
                    zip(jax.tree.leaves(grads[remat]), jax.tree.leaves(grads["none"]), strict=True))
        assert worst <= REMAT_GRAD_TOLERANCE * scale, (remat, worst, scale)


# bfloat16 keeps 8 bits of mantissa: a relative rounding of 2^-9 per op, so the first step's
# loss (the same parameters) moves by about a percent from float32's (measured 1.2 %); each step
# at the tiny config's rate on one batch then amplifies the difference (measured 3 % at the
# second step, 12 % at the third), so later steps are held to a looser bound.
BFLOAT16_FIRST_LOSS_TOLERANCE = 0.03
BFLOAT16_LOSS_TOLERANCE = 0.25
BFLOAT16_STEPS = 3


@pytest.mark.slow  # two compiles of the tiny model's train step
def test_bfloat16_losses_finite_and_near_float32():
    config = tiny_config()
    batch = batch_of_scenes([0, 1])
    losses, initial = {}, None
    for dtype in ("float32", "bfloat16"):
        config.train.compute_dtype = dtype
        driver = build.train_driver(config, devices=jax.devices()[:1])
        # Both start from float32's initial state (parameters are float32 under either dtype):
        # one init compile, and the first losses differ by the arithmetic alone. A host copy,
        # since each step donates the state it is given.
        if initial is None:
            initial = jax.device_get(driver.init_state(batch, jax.random.key(0)))
        state = driver.place_state(initial)
        placed = driver.place_batch(batch)
        losses[dtype] = []
        for _ in range(BFLOAT16_STEPS):
            state, metrics = driver.step(state, placed)
            losses[dtype].append(float(metrics["loss"]))
        assert int(metrics["skipped_steps"]) == 0, dtype
        # parameters, optimizer state and batch statistics stay float32
        assert {leaf.dtype for leaf in jax.tree.leaves(
            (state.params, state.opt_state, state.batch_stats)) if jnp.issubdtype(
                leaf.dtype, jnp.floating)} == {jnp.dtype(jnp.float32)}, dtype
    assert np.all(np.isfinite(losses["bfloat16"]))
    np.testing.assert_allclose(losses["bfloat16"][0], losses["float32"][0],
                               rtol=BFLOAT16_FIRST_LOSS_TOLERANCE)
    np.testing.assert_allclose(losses["bfloat16"], losses["float32"],
                               rtol=BFLOAT16_LOSS_TOLERANCE)
