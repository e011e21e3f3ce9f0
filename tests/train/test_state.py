"""The train state: initialised in one jitted call, the optimizer's state of its parameters."""

import chex
import jax
import numpy as np
import pytest

from support.train_cases import batch_of_scenes, tiny_config
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.train.optim import make_optimizer
from voxelkp_jax.train.state import create_train_state


@pytest.mark.slow  # one compile of the model's init (~40 s of CPU without the compile cache)
def test_create_train_state():
    config = tiny_config()
    model = build_model(config.model, batch_size=1)
    optimizer = make_optimizer(config.train)
    batch = batch_of_scenes([0])
    rng = jax.random.key(3)
    state = create_train_state(model, optimizer, batch, rng)

    shapes = jax.eval_shape(model.init, jax.random.key(0), batch.sparse_voxels())
    chex.assert_trees_all_equal_shapes_and_dtypes(state.params, shapes["params"])
    chex.assert_trees_all_equal_shapes_and_dtypes(state.batch_stats, shapes["batch_stats"])
    chex.assert_trees_all_close(state.opt_state, jax.jit(optimizer.init)(state.params))
    assert int(state.step) == 0 and int(state.skipped_steps) == 0
    # The state keeps the second half of the split key; the first initialised the parameters.
    np.testing.assert_array_equal(state.rng, jax.random.key_data(jax.random.split(rng)[1]))
    # Batch-norm scales start at 1, shifts and running means at 0, running variances at 1.
    for path, leaf in jax.tree_util.tree_leaves_with_path(state.batch_stats):
        assert np.all(np.asarray(leaf) == ("var" in jax.tree_util.keystr(path)))
    assert all(np.all(np.isfinite(np.asarray(p))) for p in jax.tree.leaves(state.params))
