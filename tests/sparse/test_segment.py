"""per_sample_mean, segment_softmax and bev_collapse against NumPy."""

import collections

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax import sparse
from voxelkp_jax.sparse.testing import random_voxels


def test_per_sample_mean_ignores_padding_rows():
    x = random_voxels(0, spatial_shape=(4, 5, 6), batch_size=3, num_active=7, capacity=40,
                      channels=2)
    coords, mask, features = map(np.asarray, (x.coords, x.mask, x.features))
    want = [features[mask & (coords[:, 0] == b)].mean(0) for b in range(3)]
    np.testing.assert_allclose(sparse.per_sample_mean(x), want, rtol=1e-6)


def test_segment_softmax_normalises_each_segment_over_valid_rows():
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(30, 2)).astype(np.float32) * 5
    ids = rng.integers(0, 6, 30)
    mask = rng.uniform(size=30) < 0.7
    got = np.asarray(sparse.segment_softmax(jnp.asarray(logits), jnp.asarray(ids), 8,
                                            jnp.asarray(mask)))
    want = np.zeros_like(logits)
    for s in range(6):
        rows = mask & (ids == s)
        e = np.exp(logits[rows] - logits[rows].max(0))
        want[rows] = e / e.sum(0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    grad = jax.grad(lambda x: jnp.sum(sparse.segment_softmax(x, ids, 8, mask) * jnp.arange(2.0)))(
        jnp.asarray(logits))
    assert np.isfinite(np.asarray(grad)).all() and not np.asarray(grad)[~mask].any()


def _collapse_reference(xs, scales, offsets, weights, shape):
    sums = collections.defaultdict(float)
    dropped = 0
    for x, s, o, w in zip(xs, scales, offsets, weights, strict=True):
        coords, mask, features = map(np.asarray, (x.coords, x.mask, x.features))
        w = np.broadcast_to(np.asarray(w), mask.shape)
        for row in np.flatnonzero(mask):
            b, _, y, xx = coords[row]
            site = (b, y * s + o, xx * s + o)
            if 0 <= site[1] < shape[0] and 0 <= site[2] < shape[1]:
                sums[site] = sums[site] + features[row] * w[row]
            else:
                dropped += 1
    sites = sorted(sums)
    return np.array(sites), np.array([sums[s] for s in sites]), dropped


def test_bev_collapse_sums_rows_sharing_a_bev_site():
    fine = random_voxels(2, spatial_shape=(4, 10, 10), batch_size=2, num_active=60, capacity=150,
                         channels=3)
    coarse = random_voxels(3, spatial_shape=(2, 5, 5), batch_size=2, num_active=20, capacity=50,
                           channels=3)
    per_row = jnp.asarray(np.random.default_rng(4).uniform(size=50), jnp.float32)
    args = dict(scales=(1, 2), offsets=(0, 1), weights=(2.0, per_row))
    out, overflow = sparse.bev_collapse([fine, coarse], **args, spatial_shape=(10, 10),
                                        out_capacity=300)
    sites, sums, dropped = _collapse_reference([fine, coarse], *args.values(), (10, 10))
    n = len(sites)
    assert int(overflow) == dropped == 0 and out.spatial_shape == (10, 10)
    np.testing.assert_array_equal(out.mask, np.arange(300) < n)
    np.testing.assert_array_equal(out.coords[:n], sites)
    np.testing.assert_allclose(out.features[:n], sums, rtol=1e-5)


def test_bev_collapse_counts_rows_outside_the_grid_and_sites_over_capacity():
    x = random_voxels(5, spatial_shape=(2, 6, 6), batch_size=1, num_active=30, capacity=40,
                      channels=1)
    sites, _, dropped = _collapse_reference([x], (2,), (1,), (1.0,), (8, 8))
    assert dropped > 0
    out, overflow = sparse.bev_collapse([x], scales=(2,), offsets=(1,), spatial_shape=(8, 8),
                                        out_capacity=len(sites) - 2)
    assert int(overflow) == dropped + 2
    np.testing.assert_array_equal(out.coords, sites[:-2])
