"""voxelize / voxelize_batch against a straightforward NumPy reference."""

import jax
import numpy as np
import pytest

from voxelkp_jax import sparse

RANGE, VOXEL = (-1.6, -1.6, -0.8, 1.6, 1.6, 0.8), (0.4, 0.4, 0.4)   # an 8 x 8 x 4 grid
LIMIT = 3


def _points(seed, n=400):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-2.0, 2.0, size=(12, 3)) * [1, 1, 0.5]
    xyz = centres[rng.integers(0, 12, n)] + rng.normal(scale=0.3, size=(n, 3))
    points = np.column_stack([xyz, rng.uniform(-3, 3, n), rng.uniform(0, 1, n)]).astype(np.float32)
    mask = rng.uniform(size=n) < 0.9
    return points, mask


def _reference(points, mask, ranks, capacity):
    lo, size = np.float32(RANGE[:3]), np.float32(VOXEL)
    voxels, counts = {}, dict(nonfinite=0, out_of_range=0, over_limit=0)
    for i in np.argsort(ranks):
        if not mask[i]:
            continue
        if not np.isfinite(points[i]).all():
            counts["nonfinite"] += 1
            continue
        x, y, z = np.floor((points[i, :3] - lo) / size).astype(int)
        if not (0 <= x < 8 and 0 <= y < 8 and 0 <= z < 4):
            counts["out_of_range"] += 1
            continue
        members = voxels.setdefault((z, y, x), [])
        if len(members) == LIMIT:
            counts["over_limit"] += 1
        else:
            members.append(i)
    by_priority = sorted(voxels, key=lambda v: ranks[voxels[v][0]])   # lowest point rank first
    kept = sorted(by_priority[:capacity])
    channels = np.column_stack([points[:, :3], np.tanh(points[:, 3]), points[:, 4]])
    features = np.array([channels[voxels[v]].mean(0) for v in kept]).reshape(-1, 5)
    dropped_points = sum(len(voxels[v]) for v in by_priority[capacity:])
    return np.array(kept).reshape(-1, 3), features, counts, dropped_points, len(voxels) - len(kept)


def _check(voxels, stats, points, mask, ranks, capacity, frame=0):
    zyx, features, counts, dropped_points, dropped_voxels = _reference(points, mask, ranks,
                                                                        capacity)
    n = len(zyx)
    rows = slice(frame * capacity, frame * capacity + n)
    np.testing.assert_array_equal(voxels.mask[frame * capacity:(frame + 1) * capacity],
                                  np.arange(capacity) < n)
    np.testing.assert_array_equal(voxels.coords[rows], np.column_stack([np.full(n, frame), zyx]))
    np.testing.assert_allclose(voxels.features[rows], features, rtol=1e-5, atol=1e-6)
    pick = (lambda v: v[frame]) if np.ndim(stats.voxels_kept) else (lambda v: v)
    assert pick(stats.voxels_kept) == n and pick(stats.voxels_dropped) == dropped_voxels
    assert pick(stats.points_nonfinite) == counts["nonfinite"]
    assert pick(stats.points_out_of_range) == counts["out_of_range"]
    assert pick(stats.points_over_voxel_limit) == counts["over_limit"]
    assert pick(stats.points_in_dropped_voxels) == dropped_points
    total = sum(int(pick(v)) for k, v in vars(stats).items() if k.startswith("points_"))
    assert total == mask.sum()


def _ranks(key, n):
    return np.asarray(jax.random.permutation(key, n))


@pytest.mark.parametrize("capacity", [200, 30])
def test_voxelize_matches_the_numpy_reference(capacity):
    points, mask = _points(0)
    voxelize = jax.jit(lambda p, m: sparse.voxelize(p, m, point_range=RANGE, voxel_size=VOXEL,
                                                    max_points_per_voxel=LIMIT, capacity=capacity,
                                                    seed=5))
    voxels, stats = voxelize(points, mask)
    assert voxels.spatial_shape == (5, 8, 8) and voxels.batch_size == 1
    _check(voxels, stats, points, mask, _ranks(jax.random.key(5), len(points)), capacity)
    if capacity == 30:
        assert int(stats.voxels_dropped) > 0 and int(stats.points_over_voxel_limit) > 0


def test_non_finite_points_are_rejected_outside_jit_and_counted_inside():
    points, mask = _points(1)
    points[[3, 7], 2] = [np.nan, np.inf]
    mask[[3, 7]] = True
    kwargs = dict(point_range=RANGE, voxel_size=VOXEL, max_points_per_voxel=LIMIT, capacity=200)
    with pytest.raises(ValueError, match="2 points have NaN or infinite"):
        sparse.voxelize(points, mask, **kwargs)
    voxels, stats = jax.jit(lambda p, m: sparse.voxelize(p, m, **kwargs))(points, mask)
    assert int(stats.points_nonfinite) == 2
    assert np.isfinite(np.asarray(voxels.features)).all()
    _check(voxels, stats, points, mask, _ranks(jax.random.key(0), len(points)), 200)
    mask[[3, 7]] = False
    sparse.voxelize(points, mask, **kwargs)          # masked-out bad points are fine


def test_voxelize_is_deterministic_per_seed():
    points, mask = _points(2)
    run = lambda seed: sparse.voxelize(points, mask, point_range=RANGE, voxel_size=VOXEL,
                                       max_points_per_voxel=LIMIT, capacity=30, seed=seed)[0]
    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a.features, b.features)
    assert not np.array_equal(a.coords, c.coords)


def test_voxelize_batch_is_frame_major_with_per_frame_seeds():
    frames = [_points(s) for s in (3, 4)]
    points, mask = np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames])
    voxels, stats = sparse.voxelize_batch(points, mask, point_range=RANGE, voxel_size=VOXEL,
                                          max_points_per_voxel=LIMIT, capacity=40, seed=9)
    assert voxels.capacity == 80 and voxels.batch_size == 2 and stats.voxels_kept.shape == (2,)
    for b in range(2):
        ranks = _ranks(jax.random.fold_in(jax.random.key(9), b), points.shape[1])
        _check(voxels, stats, points[b], mask[b], ranks, 40, frame=b)


def test_bad_shapes_and_empty_input_are_rejected():
    kwargs = dict(point_range=RANGE, voxel_size=VOXEL, max_points_per_voxel=LIMIT, capacity=10)
    with pytest.raises(ValueError, match=r"\[\.\.\., N, 5\]"):
        sparse.voxelize(np.zeros((4, 4)), np.ones(4, bool), **kwargs)
    with pytest.raises(ValueError, match="no points"):
        sparse.voxelize(np.zeros((0, 5)), np.ones(0, bool), **kwargs)


def test_voxel_offsets_replace_x_and_y_by_the_mean_offset_from_the_voxel_centre():
    point_range, voxel_size = (-1.0, -1.0, 0.0, 1.0, 1.0, 1.0), (0.5, 0.25, 0.5)
    # two points in voxel (x 3, y 6, z 0) whose centre is (0.75, 0.625); one in (x 0, y 0, z 1)
    points = np.array([[0.6, 0.55, 0.1, 1.0, 0.3], [0.7, 0.6, 0.2, 1.0, 0.3],
                       [-0.9, -0.95, 0.9, 0.0, 0.0]], np.float32)
    kwargs = dict(point_range=point_range, voxel_size=voxel_size, max_points_per_voxel=5,
                  capacity=4)
    absolute, _ = sparse.voxelize(points, np.ones(3, bool), **kwargs)
    offsets, _ = sparse.voxelize(points, np.ones(3, bool), point_features="voxel_offsets",
                                 **kwargs)
    np.testing.assert_array_equal(offsets.coords, absolute.coords)
    rows = {tuple(c[1:]): i for i, c in enumerate(np.asarray(absolute.coords)[:2])}
    first, second = rows[(0, 6, 3)], rows[(1, 0, 0)]
    np.testing.assert_allclose(offsets.features[first, :2], [(0.65 - 0.75) / 0.5,
                                                             (0.575 - 0.625) / 0.25], atol=1e-5)
    np.testing.assert_allclose(offsets.features[second, :2], [(-0.9 + 0.75) / 0.5,
                                                              (-0.95 + 0.875) / 0.25], atol=1e-5)
    np.testing.assert_array_equal(offsets.features[:, 2:], absolute.features[:, 2:])
    assert not np.asarray(offsets.features)[2:].any()          # padding rows stay zero
    with pytest.raises(ValueError, match="point_features"):
        sparse.voxelize(points, np.ones(3, bool), point_features="relative", **kwargs)
