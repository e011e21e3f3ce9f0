"""Masked batch norm: statistics from valid rows only, padding rows stay zero."""

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.nn.norm import MaskedBatchNorm


def test_statistics_come_from_valid_rows_only():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(10, 3)).astype(np.float32) * 3 + 1
    mask = np.array([1, 1, 0, 1, 0, 1, 1, 0, 1, 1], bool)
    features[~mask] = 1e3  # padding must not move the statistics
    bn = MaskedBatchNorm()
    variables = bn.init(jax.random.key(0), features, mask, train=False)
    out, updates = bn.apply(variables, features, mask, train=True, mutable=["batch_stats"])

    valid = features[mask]
    expected = (valid - valid.mean(0)) / np.sqrt(valid.var(0) + 1e-3)
    np.testing.assert_allclose(np.asarray(out)[mask], expected, rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(out)[~mask] == 0)
    stats = updates["batch_stats"]["BatchNorm_0"]
    np.testing.assert_allclose(stats["mean"], 0.01 * valid.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["var"], 0.99 + 0.01 * valid.var(0), rtol=1e-5)


def test_empty_input_keeps_statistics_finite():
    bn = MaskedBatchNorm()
    features, mask = jnp.zeros((4, 2)), jnp.zeros(4, bool)
    variables = bn.init(jax.random.key(0), features, mask, train=False)
    out, updates = bn.apply(variables, features, mask, train=True, mutable=["batch_stats"])
    assert np.all(np.asarray(out) == 0)
    assert all(np.all(np.isfinite(v)) for v in jax.tree.leaves(updates))


def test_axis_name_averages_statistics_across_devices():
    assert jax.device_count() >= 2
    rng = np.random.default_rng(1)
    features = rng.normal(size=(2, 8, 3)).astype(np.float32) + np.array([[[0.0]], [[4.0]]])
    mask = np.ones((2, 8), bool)
    bn = MaskedBatchNorm(axis_name="devices")
    variables = bn.init(jax.random.key(0), features[0], mask[0], train=False)
    step = jax.pmap(lambda f, m: bn.apply(variables, f, m, train=True, mutable=["batch_stats"]),
                    axis_name="devices", devices=jax.devices()[:2])
    out, updates = step(features, mask)
    flat = features.reshape(16, 3)
    expected = (flat - flat.mean(0)) / np.sqrt(flat.var(0) + 1e-3)
    np.testing.assert_allclose(np.asarray(out).reshape(16, 3), expected, rtol=1e-4, atol=1e-4)
    means = np.asarray(updates["batch_stats"]["BatchNorm_0"]["mean"])
    np.testing.assert_allclose(means[0], means[1])
