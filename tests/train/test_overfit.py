"""A tiny VoxelKP fits one batch: targets, losses and model compose into a loss that falls."""

import jax
import numpy as np
import optax
import pytest

from experiments.configs import synthetic_demo
from support.tiny_scenes import make_scene
from voxelkp_jax import build
from voxelkp_jax.data.batch import BatchConfig, Batcher
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.train.losses import total_loss
from voxelkp_jax.train.targets import targets_for_batch

# The loss falls 5 x by step 25, 14 x by step 100 and 21 x by step 200 (measured 2026-12-24):
# 100 steps and a 10 x fall keep a margin at half the steps.
STEPS = 100
FALL = 10


def tiny_config():
    """The demo config over a 19.2 m square with a few channels and capacities per scene of three
    humans (about 120 points each)."""
    config = synthetic_demo.get_config()
    config.data.point_range = (-9.6, -9.6, -2.0, 9.6, 9.6, 4.0)
    config.data.max_voxels = 256
    config.model.update(dict(
        stem_channels=4, conv2_channels=8, stem_blocks=1, stage_channels=(8, 16, 16, 16),
        block_layout="ssk;ssk;ssk;ssk", ssk=False, attention="none", hybrid=False,
        compensated_channels=16, neck_channels=16, head_channels=16,
        capacities=dict(conv2=800, conv3=550, conv4=200, conv5=90, conv6=32, bev=200,
                        neck=250)))
    return config


@pytest.mark.slow
def test_tiny_model_overfits_one_batch():
    config = tiny_config()
    data = config.data
    batcher = Batcher(BatchConfig(point_range=data.point_range, voxel_size=data.voxel_size,
                                  max_voxels=data.max_voxels, point_capacity=512,
                                  max_objects=4))
    frames = [make_scene(seed, with_vehicle=False, num_background=0) for seed in (0, 1)]
    batch = batcher(frames, np.random.default_rng(0))
    grid = build.head_grid(config)
    model = build_model(config.model, batch_size=len(frames))
    variables = jax.jit(model.init)(jax.random.key(0), batch.sparse_voxels())
    optimizer = optax.adam(3e-3)

    def loss_fn(params, batch_stats, batch):
        predictions, updates = model.apply({"params": params, "batch_stats": batch_stats},
                                           batch.sparse_voxels(), train=True,
                                           mutable=["batch_stats"])
        targets = targets_for_batch(batch, predictions, grid)
        total, _ = total_loss(predictions, targets, grid, config.loss)
        return total, (updates["batch_stats"], targets.objects_without_positive)

    @jax.jit
    def step(params, batch_stats, opt_state, batch):
        (loss, (batch_stats, unassigned)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, batch_stats, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), batch_stats, opt_state, loss, unassigned

    params, batch_stats = variables["params"], variables["batch_stats"]
    opt_state = optimizer.init(params)
    losses = []
    for _ in range(STEPS):
        params, batch_stats, opt_state, loss, unassigned = step(params, batch_stats, opt_state,
                                                              batch)
        losses.append(float(loss))
    assert int(np.sum(unassigned)) == 0, "every human should have a positive voxel"
    assert np.all(np.isfinite(losses))
    assert losses[-1] * FALL <= losses[0], (f"loss fell only from {losses[0]:.3f} to "
                                            f"{losses[-1]:.3f}")
