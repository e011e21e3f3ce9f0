"""Masked batch norm: statistics from valid rows only, padding rows stay zero, exact across
replicas holding different numbers of valid rows."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P

from voxelkp_jax.nn.norm import MaskedBatchNorm

EPS = 1e-3


def normalised(valid):
    return (valid - valid.mean(0)) / np.sqrt(valid.var(0) + EPS)


def test_statistics_come_from_valid_rows_only():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(10, 3)).astype(np.float32) * 3 + 1
    mask = np.array([1, 1, 0, 1, 0, 1, 1, 0, 1, 1], bool)
    features[~mask] = 1e3  # padding must not move the statistics
    bn = MaskedBatchNorm()
    variables = bn.init(jax.random.key(0), features, mask, train=False)
    out, updates = bn.apply(variables, features, mask, train=True, mutable=["batch_stats"])

    valid = features[mask]
    np.testing.assert_allclose(np.asarray(out)[mask], normalised(valid), rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(out)[~mask] == 0)
    stats = updates["batch_stats"]["BatchNorm_0"]
    np.testing.assert_allclose(stats["mean"], 0.01 * valid.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["var"], 0.99 + 0.01 * valid.var(0), rtol=1e-5)

    # Eval mode normalises with the running statistics.
    evaluated = bn.apply({**variables, **updates}, features, mask, train=False)
    expected = (valid - stats["mean"]) / np.sqrt(stats["var"] + EPS)
    np.testing.assert_allclose(np.asarray(evaluated)[mask], expected, rtol=1e-4, atol=1e-4)


def test_all_padding_leaves_running_statistics_unchanged():
    bn = MaskedBatchNorm()
    features, mask = jnp.full((4, 2), 5.0), jnp.zeros(4, bool)
    variables = bn.init(jax.random.key(0), features, mask, train=False)
    variables = {**variables, "batch_stats": {"BatchNorm_0": {
        "mean": jnp.array([0.5, -1.0]), "var": jnp.array([2.0, 3.0])}}}
    out, updates = bn.apply(variables, features, mask, train=True, mutable=["batch_stats"])
    assert np.all(np.asarray(out) == 0)
    np.testing.assert_array_equal(updates["batch_stats"]["BatchNorm_0"]["mean"], [0.5, -1.0])
    np.testing.assert_array_equal(updates["batch_stats"]["BatchNorm_0"]["var"], [2.0, 3.0])


def unequal_replicas():
    """Two replicas of 8 rows, 7 and 2 of them valid, with different means (equal weights would
    put the mean halfway between them; the exact mean sits near the first replica's)."""
    rng = np.random.default_rng(1)
    features = rng.normal(size=(2, 8, 3)).astype(np.float32) + np.array([[[0.0]], [[4.0]]])
    mask = np.zeros((2, 8), bool)
    mask[0, :7] = True
    mask[1, [2, 5]] = True
    features[~mask] = -50.0
    return features, mask


def check_against_concatenation(features, mask, out, stats):
    valid = features[mask]
    np.testing.assert_allclose(np.asarray(out)[mask], normalised(valid), rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(out)[~mask] == 0)
    for replica in range(2):
        np.testing.assert_allclose(stats["mean"][replica], 0.01 * valid.mean(0), rtol=1e-5)
        np.testing.assert_allclose(stats["var"][replica], 0.99 + 0.01 * valid.var(0), rtol=1e-5)


def test_pmap_statistics_are_those_of_the_concatenated_valid_rows():
    assert jax.device_count() >= 2
    features, mask = unequal_replicas()
    bn = MaskedBatchNorm(axis_name="devices")
    variables = bn.init(jax.random.key(0), features[0], mask[0], train=False)
    step = jax.pmap(lambda f, m: bn.apply(variables, f, m, train=True, mutable=["batch_stats"]),
                    axis_name="devices", devices=jax.devices()[:2])
    out, updates = step(features, mask)
    check_against_concatenation(features, mask, out, updates["batch_stats"]["BatchNorm_0"])


def test_shard_map_statistics_are_those_of_the_concatenated_valid_rows():
    features, mask = unequal_replicas()
    bn = MaskedBatchNorm(axis_name="devices")
    variables = bn.init(jax.random.key(0), features[0], mask[0], train=False)
    mesh = Mesh(np.array(jax.devices()[:2]), ("devices",))

    @jax.jit
    @functools.partial(jax.shard_map, mesh=mesh, in_specs=(P("devices"), P("devices")),
                       out_specs=(P("devices"), P("devices")))
    def step(f, m):
        out, updates = bn.apply(variables, f[0], m[0], train=True, mutable=["batch_stats"])
        return out[None], jax.tree.map(lambda s: s[None], updates)

    out, updates = step(features, mask)
    check_against_concatenation(features, mask, out, updates["batch_stats"]["BatchNorm_0"])


def test_gradients_across_replicas_equal_those_of_the_concatenation():
    features, mask = unequal_replicas()
    probe = np.random.default_rng(2).normal(size=features.shape).astype(np.float32)
    bn_local, bn_mapped = MaskedBatchNorm(), MaskedBatchNorm(axis_name="devices")
    variables = bn_local.init(jax.random.key(0), features[0], mask[0], train=False)
    params = jax.tree.map(lambda p: p + 0.5, variables["params"])

    def loss(bn, params, f, m, w):
        out, _ = bn.apply({**variables, "params": params}, f, m, train=True,
                          mutable=["batch_stats"])
        return jnp.sum(out * w)

    expected = jax.grad(functools.partial(loss, bn_local), argnums=(0, 1))(
        params, features.reshape(16, 3), mask.reshape(16), probe.reshape(16, 3))

    def replica_grads(f, m, w):
        grads = jax.grad(functools.partial(loss, bn_mapped), argnums=(0, 1))(params, f, m, w)
        return jax.lax.psum(grads[0], "devices"), grads[1]

    param_grads, feature_grads = jax.pmap(replica_grads, axis_name="devices",
                                          devices=jax.devices()[:2])(features, mask, probe)
    close = functools.partial(np.testing.assert_allclose, rtol=1e-4, atol=1e-5)
    for replica in range(2):
        jax.tree.map(close, jax.tree.map(lambda g, r=replica: g[r], param_grads), expected[0])
    close(np.asarray(feature_grads).reshape(16, 3), expected[1])
