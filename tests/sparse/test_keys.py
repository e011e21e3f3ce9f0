"""Two-level voxel keys: sorting (packed fast path and pair fallback) and binary search."""

import jax.numpy as jnp
import numpy as np
import pytest

from voxelkp_jax.sparse import keys


def _random_keys(seed, n, shape, batch_size):
    rng = np.random.default_rng(seed)
    coords = np.column_stack([rng.integers(0, s, n) for s in (batch_size, *shape)]).astype(np.int32)
    valid = rng.uniform(size=n) < 0.8
    hi, lo = keys.pack_keys(jnp.asarray(coords[:, 0]), jnp.asarray(coords[:, 1:]),
                            jnp.asarray(valid), shape, batch_size)
    return coords, valid, hi, lo


@pytest.mark.parametrize("shape,batch_size", [((5, 6, 7), 3), ((61, 1504, 1504), 20)])
def test_sort_keys_orders_rows_by_batch_then_axes(shape, batch_size):
    # the second case does not fit one packed int32 and takes the pair sort
    coords, valid, hi, lo = _random_keys(0, 500, shape, batch_size)
    sorted_hi, sorted_lo = keys.sort_keys(hi, lo, shape, batch_size)
    want = coords[valid][np.lexsort(coords[valid].T[::-1])]
    n = len(want)
    np.testing.assert_array_equal(keys.unpack_hi(sorted_hi[:n], shape), want[:, :-1])
    np.testing.assert_array_equal(sorted_lo[:n], want[:, -1])
    assert (np.asarray(sorted_hi[n:]) == keys.INVALID_KEY).all()
    by_order = keys.sort_by_keys(hi, lo)
    np.testing.assert_array_equal(by_order[0], sorted_hi)
    np.testing.assert_array_equal(by_order[1], sorted_lo)


def _rows_in_order(seed, n, shape, batch_size, swap):
    """Random keys with their valid rows in sorted order (padding rows left where they are, as
    between a batch's frames), or with two valid rows swapped."""
    coords, valid, _, _ = _random_keys(seed, n, shape, batch_size)
    rows = np.flatnonzero(valid)
    coords[rows] = coords[rows][np.lexsort(coords[rows].T[::-1])]
    if swap:
        first, second = rows[10], rows[-10]
        coords[[first, second]] = coords[[second, first]]
    hi, lo = keys.pack_keys(jnp.asarray(coords[:, 0]), jnp.asarray(coords[:, 1:]),
                            jnp.asarray(valid), shape, batch_size)
    return coords, valid, hi, lo


@pytest.mark.parametrize("order", ["random", "in order", "in order but two rows"])
@pytest.mark.parametrize("shape,batch_size", [((5, 6, 7), 3), ((61, 1504, 1504), 20)])
def test_sort_rows_matches_sort_by_keys_and_its_order_points_at_the_source_rows(shape,
                                                                                batch_size, order):
    # rows already in order skip the sort; one pair out of place must not
    coords, valid, hi, lo = (_random_keys(3, 500, shape, batch_size) if order == "random" else
                             _rows_in_order(3, 500, shape, batch_size, order != "in order"))
    assert bool(keys._in_order(hi, lo)) == (order == "in order")
    sorted_hi, sorted_lo, order = keys.sort_rows(hi, lo, shape, batch_size)
    want_hi, want_lo, _ = keys.sort_by_keys(hi, lo)
    np.testing.assert_array_equal(sorted_hi, want_hi)
    np.testing.assert_array_equal(sorted_lo, want_lo)
    n = int(valid.sum())
    np.testing.assert_array_equal(np.asarray(hi)[order[:n]], sorted_hi[:n])
    np.testing.assert_array_equal(np.asarray(lo)[order[:n]], sorted_lo[:n])
    assert sorted(np.asarray(order).tolist()) == list(range(len(order)))


def test_lower_bound_finds_the_first_key_not_below_the_query_within_its_row():
    shape, batch_size = (4, 5, 6), 2
    stored, valid, _, _ = _random_keys(1, 300, shape, batch_size)
    stored = jnp.asarray(np.unique(stored[valid], axis=0))      # voxel keys are unique
    hi, lo = keys.pack_keys(stored[:, 0], stored[:, 1:], jnp.ones(len(stored), bool), shape,
                            batch_size)
    sorted_hi, sorted_lo, _ = keys.sort_by_keys(hi, lo)
    coords, valid, query_hi, query_lo = _random_keys(2, 200, shape, batch_size)
    row_start = keys.row_starts(sorted_hi, batch_size * 4 * 5)
    got = keys.lower_bound(sorted_lo, row_start, jnp.where(valid, query_hi, 0),
                           jnp.asarray(coords[:, -1]), max_row_length=6)
    pairs = list(zip(np.asarray(sorted_hi).tolist(), np.asarray(sorted_lo).tolist(), strict=True))
    want = [sum(p < (hi, lo) for p in pairs) for hi, lo in zip(np.asarray(query_hi).tolist(),
                                                           coords[:, -1].tolist(), strict=True)]
    np.testing.assert_array_equal(np.asarray(got)[valid], np.asarray(want)[valid])


def test_grids_too_large_for_int32_keys_are_rejected():
    with pytest.raises(ValueError, match="too large"):
        keys.pack_hi(jnp.zeros(1, jnp.int32), jnp.zeros((1, 2), jnp.int32), jnp.ones(1, bool),
                     (3000, 3000, 10), 300)
