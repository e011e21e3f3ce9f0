import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from support.objective_cases import (
    GRID,
    random_humans,
    random_predictions,
    with_garbage_objects,
    with_garbage_padding,
)
from voxelkp_jax.train.targets import assign_targets, gaussian_radius, heatmap_radius

assign = jax.jit(assign_targets, static_argnums=5, static_argnames=("gaussian_centre",))


def numpy_targets(boxes, box_mask, keypoints, visibility, coords, mask, grid, min_radius=2,
                  around_centre=True):
    """Brute force over objects and rows; radius from the hand-checked `gaussian_radius`.
    around_centre: each Gaussian drawn around the exact centre too, not only the positive."""
    origin, cell = np.asarray(grid.origin), np.asarray(grid.cell_size)
    b, m = box_mask.shape
    heatmap = np.zeros(len(mask))
    index = np.zeros((b, m), int)
    positive = np.zeros((b, m), bool)
    offsets = np.zeros((b, m, 15, 2))
    for s in range(b):
        rows = [i for i in range(len(mask)) if mask[i] and coords[i, 0] == s]
        for o in range(m):
            if not box_mask[s, o] or not rows:
                continue
            centre = (boxes[s, o, :2] - origin) / cell
            xy = {i: np.array([coords[i, -1], coords[i, -2]], float) for i in rows}
            d2 = {i: float(np.sum((xy[i] - centre) ** 2)) for i in rows}
            nearest = min(rows, key=lambda i: (d2[i], i))
            radius = max(math.floor(float(gaussian_radius(boxes[s, o, 3] / cell[0],
                                                          boxes[s, o, 4] / cell[1], 0.1))),
                         min_radius)
            if d2[nearest] > radius ** 2:
                continue
            index[s, o], positive[s, o] = nearest, True
            sigma = (2 * radius + 1) / 6
            for i in rows:
                g = np.exp(-np.sum((xy[i] - xy[nearest]) ** 2) / (2 * sigma ** 2))
                if around_centre:
                    g = max(g, np.exp(-d2[i] / (2 * sigma ** 2)))
                heatmap[i] = max(heatmap[i], g)
            points = np.concatenate([boxes[s, o, None, :2], keypoints[s, o, :, :2]])
            offsets[s, o] = (points - origin) / cell - xy[nearest]
    return heatmap, index, positive, offsets


def test_gaussian_radius_matches_hand_computed_centernet_values():
    # Square boxes of side s: the third case's root is -0.2 s + sqrt(0.4) s at overlap 0.1.
    np.testing.assert_allclose(gaussian_radius(jnp.float32(1), jnp.float32(1), 0.1),
                               math.sqrt(0.4) - 0.2, rtol=1e-6)
    np.testing.assert_allclose(gaussian_radius(jnp.float32(10), jnp.float32(10), 0.1),
                               2 * math.sqrt(10) - 2, rtol=1e-6)
    # 3 x 1 cells: the three roots are 3.2432, 6.2804 and -0.4 + sqrt(1.24) = 0.71355.
    np.testing.assert_allclose(gaussian_radius(jnp.float32(3), jnp.float32(1), 0.1),
                               math.sqrt(1.24) - 0.4, rtol=1e-6)
    # A human (0.8 x 0.6 m, about one cell) floors to 0 and takes the minimum 2; an 8 m square
    # box is 10 cells and floors to 4.
    boxes = jnp.array([[0, 0, 0, 0.8, 0.6, 1.7, 0], [0, 0, 0, 8.0, 8.0, 2.0, 0]])
    np.testing.assert_array_equal(heatmap_radius(boxes, GRID), [2, 4])


def test_gaussian_values_on_a_hand_made_grid():
    # One sample, rows at cells (x, y) = (5, 5), (7, 5), (5, 8); centre at x = 5.25 cells.
    coords = np.array([[0, 5, 5], [0, 5, 7], [0, 8, 5], [0, 0, 0]], np.int32)
    mask = np.array([True, True, True, False])
    predictions = dataclasses.replace(random_predictions(np.random.default_rng(0), batch=1),
                                      coords=coords, mask=mask)
    centre = np.array(GRID.origin) + np.array([5.25, 5.0]) * 0.8
    boxes = np.array([[[centre[0], centre[1], 0.85, 0.8, 0.6, 1.7, 0.3]]], np.float32)
    targets = assign(boxes, np.ones((1, 1), bool), np.zeros((1, 1, 14, 3)),
                             np.zeros((1, 1, 14), np.int8), predictions, GRID)
    two_sigma2 = 2 * (5 / 6) ** 2
    # (7, 5): exact centre 1.75 cells away beats the positive's 2; (5, 8): 3 cells from the
    # positive beats sqrt(0.25^2 + 9) from the centre.
    expected = [1.0, math.exp(-1.75 ** 2 / two_sigma2), math.exp(-9 / two_sigma2), 0.0]
    np.testing.assert_allclose(targets.heatmap, expected, rtol=1e-5)
    assert float(targets.heatmap[0]) == 1.0
    assert int(targets.positive_index[0, 0]) == 0 and bool(targets.positive[0, 0])
    np.testing.assert_allclose(targets.regression["loc_x"][0, 0, 0], 0.25, atol=1e-5)
    np.testing.assert_allclose(targets.regression["loc_y"][0, 0, 0], 0.0, atol=1e-5)
    np.testing.assert_allclose(targets.regression["loc_z"][0, 0, 0], 0.85, atol=1e-6)
    np.testing.assert_allclose(targets.regression["dim"][0, 0], np.log([0.8, 0.6, 1.7]),
                               rtol=1e-6)
    np.testing.assert_allclose(targets.regression["rot"][0, 0], [math.cos(0.3), math.sin(0.3)],
                               rtol=1e-6)


# (seed, valid rows, gaussian_centre): the positive-only case needs rows dense enough that some
# lie nearer an exact centre than its positive voxel, where the two kinds differ.
@pytest.mark.parametrize("seed, valid, gaussian_centre", [
    (0, 20, "centre_and_positive"), (1, 20, "centre_and_positive"), (2, 60, "positive")])
def test_random_case_matches_numpy_brute_force(seed, valid, gaussian_centre):
    rng = np.random.default_rng(seed)
    predictions = random_predictions(rng, valid=valid)
    boxes, box_mask, keypoints, visibility = random_humans(rng)
    # One object far outside the grid has no voxel within its radius.
    boxes[0, 1, :2] = (40.0, 40.0)
    targets = assign(boxes, box_mask, keypoints, visibility, predictions, GRID,
                     gaussian_centre=gaussian_centre)
    heatmap, index, positive, offsets = numpy_targets(
        boxes, box_mask, keypoints, visibility, predictions.coords, predictions.mask, GRID,
        around_centre=gaussian_centre == "centre_and_positive")
    np.testing.assert_array_equal(targets.positive, positive)
    np.testing.assert_array_equal(targets.positive_index, index)
    np.testing.assert_allclose(targets.heatmap, heatmap, rtol=1e-5, atol=1e-7)
    if gaussian_centre == "positive":
        both = assign(boxes, box_mask, keypoints, visibility, predictions, GRID).heatmap
        assert np.any(np.asarray(both) > np.asarray(targets.heatmap) + 0.01)
    assert np.all(np.asarray(targets.heatmap)[index[positive]] == 1.0)
    np.testing.assert_array_equal(targets.positive_rows,
                                  np.isin(np.arange(len(heatmap)), index[positive]))
    np.testing.assert_array_equal(targets.objects_without_positive,
                                  np.sum(box_mask & ~positive, axis=1))
    assert int(targets.objects_without_positive[0]) >= 1
    np.testing.assert_allclose(targets.regression["loc_x"], offsets[..., 0], atol=2e-5)
    np.testing.assert_allclose(targets.regression["loc_y"], offsets[..., 1], atol=2e-5)
    z = np.concatenate([boxes[..., 2:3], keypoints[..., 2]], axis=-1)
    np.testing.assert_allclose(targets.regression["loc_z"], np.where(positive[..., None], z, 0),
                               atol=1e-6)
    np.testing.assert_array_equal(targets.regression["vis"],
                                  np.where(positive[..., None], visibility, 0))
    for value in jax.tree.leaves(targets):
        assert np.all(np.isfinite(np.asarray(value, np.float64)))


def test_padding_rows_and_padded_objects_change_nothing():
    rng = np.random.default_rng(3)
    clean = random_predictions(rng, valid=30)
    noisy = with_garbage_padding(clean, rng)
    boxes, box_mask, keypoints, visibility = random_humans(rng)
    a = assign(boxes, box_mask, keypoints, visibility, clean, GRID)
    b = assign(with_garbage_objects(boxes, box_mask, rng), box_mask, keypoints, visibility, noisy,
               GRID)
    chex.assert_trees_all_equal(a, b)


def test_naive3d_coords_draw_every_level_of_a_column():
    rng = np.random.default_rng(5)
    bev = random_predictions(rng, valid=30)
    boxes, box_mask, keypoints, visibility = random_humans(rng)
    # Each BEV row appears twice, at z = 0 and z = 1, in a capacity twice as large.
    coords = np.concatenate([np.insert(bev.coords, 1, z, axis=1) for z in (0, 1)])
    naive = dataclasses.replace(bev, coords=coords, mask=np.concatenate([bev.mask, bev.mask]),
                                spatial_shape=(2, *bev.spatial_shape))
    a = assign(boxes, box_mask, keypoints, visibility, bev, GRID)
    b = assign(boxes, box_mask, keypoints, visibility, naive, GRID)
    np.testing.assert_array_equal(b.heatmap, np.concatenate([a.heatmap, a.heatmap]))
    chex.assert_trees_all_equal(a.positive_index, b.positive_index)  # the first level's row
    chex.assert_trees_all_close(a.regression, b.regression)


def test_compiles_once_and_rejects_bad_input():
    rng = np.random.default_rng(6)
    counted = jax.jit(chex.assert_max_traces(assign_targets, n=1), static_argnums=5)
    for seed in (7, 8):
        case = random_humans(np.random.default_rng(seed))
        counted(*case, random_predictions(np.random.default_rng(seed)), GRID)
    case = random_humans(rng)
    one_sample = random_predictions(rng, batch=1)
    with pytest.raises(ValueError, match="samples"):
        assign_targets(*case, one_sample, GRID)
    flat = dataclasses.replace(random_predictions(rng), coords=np.zeros((64, 2), np.int32))
    with pytest.raises(ValueError, match="coords"):
        assign_targets(*case, flat, GRID)
    with pytest.raises(ValueError, match="gaussian_centre must be one of"):
        assign_targets(*case, random_predictions(rng), GRID, gaussian_centre="exact")


@pytest.mark.parametrize("gaussian_centre", ["centre_and_positive", "positive"])
def test_dense_targets_match_a_brute_force_owner_per_row(gaussian_centre):
    rng = np.random.default_rng(7)
    predictions = random_predictions(rng, valid=40)
    boxes, box_mask, keypoints, visibility = random_humans(rng)
    targets = assign(boxes, box_mask, keypoints, visibility, predictions, GRID,
                     gaussian_centre=gaussian_centre)
    origin, cell = np.asarray(GRID.origin), np.asarray(GRID.cell_size)
    coords, mask = np.asarray(predictions.coords), np.asarray(predictions.mask)
    positive, index = np.asarray(targets.positive), np.asarray(targets.positive_index)
    b, m = box_mask.shape
    expected_owner = np.full(len(mask), -1)
    best = np.zeros(len(mask))
    for s, o in zip(*np.nonzero(positive), strict=True):
        centre = (boxes[s, o, :2] - origin) / cell
        radius = int(heatmap_radius(jnp.asarray(boxes[s, o]), GRID))
        sigma = (2 * radius + 1) / 6
        for i in np.nonzero(mask & (coords[:, 0] == s))[0]:
            xy = np.array([coords[i, 2], coords[i, 1]], float)
            near = np.sum((xy - coords[index[s, o], :0:-1]) ** 2)
            if gaussian_centre == "centre_and_positive":
                near = min(near, np.sum((xy - centre) ** 2))
            g = np.exp(-near / (2 * sigma ** 2))
            if g > best[i]:
                best[i] = g
                expected_owner[i] = s * m + o if near <= radius ** 2 else -1
    weight = np.asarray(targets.dense_weight)
    owned = expected_owner >= 0
    np.testing.assert_array_equal(weight > 0, owned)
    np.testing.assert_array_equal(np.asarray(targets.dense_boxes)[owned], expected_owner[owned])
    # each object's rows weigh 1 together, its positive the most
    for flat in np.unique(expected_owner[owned]):
        rows = expected_owner == flat
        np.testing.assert_allclose(weight[rows].sum(), 1.0, rtol=1e-5)
        s, o = divmod(flat, m)
        assert weight[index[s, o]] == weight[rows].max()
    # targets relative to each owned row
    for i in np.nonzero(owned)[0][:10]:
        s, o = divmod(expected_owner[i], m)
        xy = np.array([coords[i, 2], coords[i, 1]], float)
        np.testing.assert_allclose(targets.dense_regression["loc_x"][i, 0],
                                   (boxes[s, o, 0] - origin[0]) / cell[0] - xy[0], atol=2e-5)
        np.testing.assert_allclose(targets.dense_regression["loc_y"][i, 1:],
                                   (keypoints[s, o, :, 1] - origin[1]) / cell[1] - xy[1],
                                   atol=2e-5)
        np.testing.assert_allclose(targets.dense_regression["rot"][i],
                                   [np.cos(boxes[s, o, 6]), np.sin(boxes[s, o, 6])], atol=1e-6)
    assert not np.asarray(targets.dense_regression["dim"])[~owned].any()
