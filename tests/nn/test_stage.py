"""A stage's SK conv with its large branch as a 3^3 kernel at dilation 2
(`model.ssk_large_kernel` / `ssk_large_dilation`): the same as the 5^3 branch whose weights are
zero but at the even offsets."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from support.random_voxels import random_voxels
from voxelkp_jax.nn.stage import Stage

CHANNELS = 8


def test_dilated_large_branch_is_the_5_kernel_with_zeros_between_its_taps():
    x = random_voxels(0, 80, 176, CHANNELS, shape=(8, 10, 10))
    dilated = Stage(CHANNELS, ("ssk",), ssk_large_kernel=3, ssk_large_dilation=2)
    full = Stage(CHANNELS, ("ssk",))

    @functools.partial(jax.jit, static_argnums=2)
    def run(variables, x, use_full):
        stage = full if use_full else dilated
        (y, _), _ = stage.apply(variables, x, train=True, mutable=["batch_stats", "intermediates"])
        return y.features

    variables = jax.jit(lambda x: dilated.init(jax.random.key(0), x, train=False))(x)
    branch = variables["params"]["blocks"]["block0_ssk"]["sk"]["branch5"]["conv"]
    assert branch["kernel"].shape == (1, 3, 3, 3, CHANNELS, CHANNELS)   # scan axis first
    # random weights: an init's BN and mixing would hide a tap that reads the wrong row
    kernel = jax.random.normal(jax.random.key(1), branch["kernel"].shape)
    embedded = jnp.zeros((1, 5, 5, 5, CHANNELS, CHANNELS)).at[:, ::2, ::2, ::2].set(kernel)

    def with_kernel(k):
        return jax.tree_util.tree_map_with_path(
            lambda path, leaf: k if "branch5" in jax.tree_util.keystr(path)
            and path[-1].key == "kernel" else leaf, variables)

    got = np.asarray(run(with_kernel(kernel), x, False))
    want = np.asarray(run(with_kernel(embedded), x, True))
    assert np.abs(want).max() > 0.1
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # and not a plain 3^3 branch: the same kernel at the centre offsets differs
    centred = jnp.zeros_like(embedded).at[:, 1:4, 1:4, 1:4].set(kernel)
    assert np.abs(np.asarray(run(with_kernel(centred), x, True)) - want).max() > 1e-2
