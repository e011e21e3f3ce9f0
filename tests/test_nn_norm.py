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
