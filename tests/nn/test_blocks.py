"""Residual and SSK blocks: SK mixing weights, padding and sample independence."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from support.random_voxels import random_voxels as voxels
from voxelkp_jax import sparse
from voxelkp_jax.nn.blocks import ResidualBlock, SSKBlock
from voxelkp_jax.nn.norm import MaskedBatchNorm, MaskedLayerNorm
from voxelkp_jax.sparse import SparseVoxels


def apply_ssk(x, variables=None, train=True, squeeze_ratio=0.25, squeeze_norm=None):
    """(output, mutated state, variables) of an SSK block, jitted (eager dispatch is far slower)."""
    block = SSKBlock(squeeze_ratio, squeeze_norm=squeeze_norm)

    @jax.jit
    def run(variables, x):
        n3, n5 = sparse.neighbor_table(x, 3), sparse.neighbor_table(x, 5)
        if variables is None:
            variables = block.init(jax.random.key(0), x, n3, n5, train=False)
        return block.apply(variables, x, n3, n5, train=train,
                           mutable=["batch_stats", "intermediates"]), variables

    (y, state), variables = run(variables, x)
    return y, state, variables


def test_sk_branch_weights_sum_to_one_per_channel():
    x = voxels(0, 40, 100)
    _, state, variables = apply_ssk(x)
    (weights,) = state["intermediates"]["sk"]["branch_weights"]
    assert weights.shape == (2, 2, 8)
    np.testing.assert_allclose(np.asarray(weights).sum(axis=1), 1.0, rtol=1e-6)
    assert np.all(np.asarray(weights) > 0)
    squeeze = variables["params"]["sk"]["squeeze"]["kernel"]
    assert squeeze.shape == (8, 2)                    # Z = 25 % of C
    _, _, released = apply_ssk(x, squeeze_ratio=1 / 8)
    assert released["params"]["sk"]["squeeze"]["kernel"].shape == (8, 1)


def test_blocks_ignore_padding_rows_and_their_order():
    x = voxels(1, 30, 70)
    perm = np.random.default_rng(2).permutation(70)
    shuffled = SparseVoxels(x.features[perm], x.coords[perm], x.mask[perm], x.spatial_shape, 2)
    padded = SparseVoxels(jnp.concatenate([shuffled.features, jnp.ones((20, 8))]),
                          jnp.concatenate([shuffled.coords, jnp.ones((20, 4), jnp.int32)]),
                          jnp.concatenate([shuffled.mask, jnp.zeros(20, bool)]), x.spatial_shape, 2)
    y, _, variables = apply_ssk(x)
    y_padded, _, _ = apply_ssk(padded, variables)
    np.testing.assert_allclose(np.asarray(y_padded.features)[:70][np.argsort(perm)], y.features,
                               rtol=1e-4, atol=1e-5)
    assert np.all(np.asarray(y_padded.features)[~np.asarray(padded.mask)] == 0)

    block = ResidualBlock()
    res_vars = jax.jit(lambda x: block.init(jax.random.key(1), x, sparse.neighbor_table(x, 3),
                                            train=False))(x)
    run = jax.jit(lambda x: block.apply(res_vars, x, sparse.neighbor_table(x, 3), train=True,
                                        mutable=["batch_stats"])[0])
    r, r_padded = run(x), run(padded)
    np.testing.assert_allclose(np.asarray(r_padded.features)[:70][np.argsort(perm)], r.features,
                               rtol=1e-4, atol=1e-5)


def test_sk_in_eval_mode_keeps_samples_independent():
    x = voxels(3, 30, 60)
    other = x.replace(features=jnp.where((x.coords[:, :1] == 1) & x.mask[:, None],
                                         x.features * 3 + 1, x.features))
    y, _, variables = apply_ssk(x, train=False)
    y_other, _, _ = apply_ssk(other, variables, train=False)
    sample0 = np.asarray(x.mask & (x.coords[:, 0] == 0))
    np.testing.assert_allclose(np.asarray(y_other.features)[sample0],
                               np.asarray(y.features)[sample0], rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(y_other.features)[~sample0], np.asarray(y.features)[~sample0])


def one_sample_per_device(seeds, capacity=60):
    """A frame per seed, each as its own batch of one, and all of them as one batch."""
    singles = [voxels(seed, 30, capacity, batch_size=1) for seed in seeds]
    coords = np.concatenate([np.asarray(x.coords[:int(x.mask.sum())]) + [b, 0, 0, 0]
                             for b, x in enumerate(singles)])
    features = np.concatenate([np.asarray(x.features[:int(x.mask.sum())]) for x in singles])
    together = SparseVoxels.from_coords(coords, features, spatial_shape=singles[0].spatial_shape,
                                        batch_size=len(seeds), capacity=capacity * len(seeds))
    return singles, together


def test_sk_squeeze_with_one_sample_per_device_normalises_across_replicas():
    singles, together = one_sample_per_device((4, 5))
    _, state, variables = apply_ssk(together)
    (expected,) = state["intermediates"]["sk"]["branch_weights"]            # [2, 2, C]

    block = SSKBlock(0.25, norm=functools.partial(MaskedBatchNorm, axis_name="devices"))

    def replica(x):
        n3, n5 = sparse.neighbor_table(x, 3), sparse.neighbor_table(x, 5)
        _, state = block.apply(variables, x, n3, n5, train=True,
                               mutable=["batch_stats", "intermediates"])
        return state["intermediates"]["sk"]["branch_weights"][0]

    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *singles)
    weights = jax.pmap(replica, axis_name="devices", devices=jax.devices()[:2])(stacked)
    np.testing.assert_allclose(np.asarray(weights)[:, 0], expected, rtol=1e-4, atol=1e-6)
    assert not np.allclose(expected[0], expected[1], atol=1e-3)


def test_sk_squeeze_of_a_lone_sample_ignores_the_input():
    """Why training refuses one frame per batch-norm group: the squeeze normalises one value."""
    first, second = (voxels(seed, 30, 60, batch_size=1) for seed in (6, 7))
    _, state, variables = apply_ssk(first)
    _, other, _ = apply_ssk(second, variables)
    np.testing.assert_allclose(other["intermediates"]["sk"]["branch_weights"][0],
                               state["intermediates"]["sk"]["branch_weights"][0], atol=1e-6)


def test_layer_norm_normalises_each_valid_row_alone():
    rng = np.random.default_rng(4)
    features = rng.normal(2.0, 3.0, (5, 6)).astype(np.float32)
    mask = np.array([True, True, False, True, True])
    norm = MaskedLayerNorm(epsilon=1e-5)
    variables = norm.init(jax.random.key(0), features, mask)
    variables = {"params": {"scale": jnp.arange(1.0, 7.0), "bias": jnp.full(6, 0.5)}}
    out = np.asarray(norm.apply(variables, features, mask, train=True))
    mean, var = features.mean(-1, keepdims=True), features.var(-1, keepdims=True)
    expected = (features - mean) / np.sqrt(var + 1e-5) * np.arange(1.0, 7.0) + 0.5
    np.testing.assert_allclose(out[mask], expected[mask], rtol=1e-5, atol=1e-5)
    assert np.all(out[~mask] == 0)
    # a row's output is its own: changing another row changes nothing
    other = features.copy()
    other[0] *= 10
    np.testing.assert_allclose(np.asarray(norm.apply(variables, other, mask))[1:], out[1:],
                               rtol=1e-6)


def test_a_layer_norm_squeeze_weighs_the_branches_by_the_input_of_a_single_frame():
    # With one frame a batch-norm squeeze normalises to its bias: the branch weights are the
    # same whatever the input. A LayerNorm squeeze reads the frame.
    # 32 channels, so the squeeze has 8 (a LayerNorm of 2 channels only keeps their order)
    x = voxels(5, 40, 60, channels=32, batch_size=1)
    scaled = x.replace(features=x.features * jnp.linspace(0.1, 3.0, 32))
    weights = {}
    for name, norm in (("batch", None), ("layer", MaskedLayerNorm)):
        _, state, variables = apply_ssk(x, squeeze_norm=norm)
        _, scaled_state, _ = apply_ssk(scaled, variables, squeeze_norm=norm)
        weights[name] = [np.asarray(s["intermediates"]["sk"]["branch_weights"][0])
                         for s in (state, scaled_state)]
    np.testing.assert_allclose(*weights["batch"], atol=1e-6)
    assert np.max(np.abs(weights["layer"][0] - weights["layer"][1])) > 1e-3
