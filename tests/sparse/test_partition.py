"""Box and stratified partitions against brute-force NumPy grouping."""

import numpy as np
import pytest

from voxelkp_jax.sparse import partition


def random_voxels(rng, n, spatial_shape, batch_size, capacity):
    """Unique random (b, z, y, x) rows padded to capacity with zero rows, in random order."""
    cells = batch_size * np.prod(spatial_shape)
    flat = rng.choice(cells, size=n, replace=False)
    coords = np.stack(np.unravel_index(flat, (batch_size, *spatial_shape)), axis=1).astype(np.int32)
    coords = np.concatenate([coords, np.zeros((capacity - n, coords.shape[1]), np.int32)])
    mask = np.arange(capacity) < n
    order = rng.permutation(capacity)
    return coords[order], mask[order]


def test_box_partition_groups_exactly_the_rows_of_each_box():
    rng = np.random.default_rng(0)
    shape, box = (5, 13, 11), (2, 4, 3)
    coords, mask = random_voxels(rng, 150, shape, 2, 200)
    part = partition.box_partition(coords, mask, spatial_shape=shape, batch_size=2, box_size=box)
    box_ids, table = np.asarray(part.box_ids), np.asarray(part.table)

    assert table.shape == (96, 24)  # min(capacity, 2 * 3*4*4 boxes) x box volume
    keys = [tuple(c[:1]) + tuple(c[1:] // np.array(box)) for c in coords[mask]]
    expected_ids = {k: i for i, k in enumerate(sorted(set(keys)))}
    np.testing.assert_array_equal(box_ids[mask], [expected_ids[k] for k in keys])
    assert np.all(box_ids[~mask] == part.num_boxes)
    for box_id, members in enumerate(table[:len(expected_ids)]):
        rows = members[members < 200]
        assert set(rows) == set(np.flatnonzero(mask & (box_ids == box_id)))
    assert np.all(table[len(expected_ids):] == 200)
    valid = np.flatnonzero(mask)
    np.testing.assert_array_equal(table[box_ids[valid], np.asarray(part.cells)[valid]], valid)


def test_box_partition_clips_boxes_to_the_grid_and_separates_samples():
    coords = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 5, 5], [0, 1, 6, 0]], np.int32)
    mask = np.ones(4, bool)
    part = partition.box_partition(coords, mask, spatial_shape=(2, 12, 12), batch_size=2,
                                   box_size=(6, 6, 6))
    assert part.box_shape == (2, 6, 6)
    np.testing.assert_array_equal(part.box_ids, [0, 2, 0, 1])


def test_box_partition_does_not_depend_on_row_order_or_padding():
    rng = np.random.default_rng(1)
    shape = (4, 20, 20)
    coords, mask = random_voxels(rng, 80, shape, 2, 100)
    base = partition.box_partition(coords, mask, spatial_shape=shape, batch_size=2,
                                   box_size=(6,) * 3)
    perm = rng.permutation(100)
    padded_coords = np.concatenate([coords[perm], np.zeros((30, 4), np.int32)])
    padded_mask = np.concatenate([mask[perm], np.zeros(30, bool)])
    other = partition.box_partition(padded_coords, padded_mask, spatial_shape=shape, batch_size=2,
                                    box_size=(6,) * 3)
    np.testing.assert_array_equal(np.asarray(other.box_ids)[:100], np.asarray(base.box_ids)[perm])
    # new row -> old row, and new sentinel (130) -> old sentinel (100)
    old_row_of_new = np.concatenate([perm, np.full(31, 100)])
    np.testing.assert_array_equal(old_row_of_new[np.asarray(other.table)], base.table)


def test_stratified_partition_pools_cells_and_nests_boxes_in_windows():
    rng = np.random.default_rng(2)
    shape = (4, 24, 24)
    coords, mask = random_voxels(rng, 120, shape, 2, 128)
    part = partition.stratified_partition(coords, mask, spatial_shape=shape, batch_size=2,
                                          box_size=(2, 4, 4), window_size=(4, 8, 8), pool_stride=2)
    pooled_ids = np.asarray(part.pooled_ids)
    cell_keys = [tuple(c[:1]) + tuple(c[1:] // 2) for c in coords[mask]]
    expected = {k: i for i, k in enumerate(sorted(set(cell_keys)))}
    np.testing.assert_array_equal(pooled_ids[mask], [expected[k] for k in cell_keys])

    cell_of_id = sorted(expected)
    window_of_box = np.asarray(part.window_of_box)
    window_table = np.asarray(part.pooled_windows.table)
    box_ids = np.asarray(part.boxes.box_ids)
    for row in np.flatnonzero(mask):
        c = coords[row]
        members = window_table[window_of_box[box_ids[row]]]
        window_cells = {cell_of_id[m] for m in members if m < part.num_pooled}
        same_window = {k for k in expected if k[0] == c[0]
                       and all(k[1 + a] // (2, 4, 4)[a] == c[1 + a] // (4, 8, 8)[a]
                               for a in range(3))}
        assert window_cells == same_window


def test_stratified_partition_rejects_windows_that_do_not_nest():
    coords, mask = np.zeros((4, 4), np.int32), np.zeros(4, bool)
    with pytest.raises(ValueError, match="multiple of box_size"):
        partition.stratified_partition(coords, mask, spatial_shape=(4, 8, 8), batch_size=1,
                                       box_size=(2, 4, 4), window_size=(4, 6, 8), pool_stride=2)
