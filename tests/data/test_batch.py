import operator

import chex
import jax
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from support.tiny_scenes import make_scene
from voxelkp_jax import sparse
from voxelkp_jax.data.batch import BatchConfig, Batcher
from voxelkp_jax.data.frame import FrameRecord

CONFIG = BatchConfig(point_range=(-10.0, -10.0, -1.0, 10.0, 10.0, 3.0), voxel_size=(0.5, 0.5, 0.5),
                     max_points_per_voxel=1000, max_voxels=256, point_capacity=400,
                     max_objects=3)


def _frames(n):
    return [make_scene(seed, num_humans=2 + seed % 3, points_per_human=60) for seed in range(n)]


def _dense_reference(frame_points, config):
    """Mean of each in-range voxel's points (intensity through tanh) on the zero-filled grid."""
    lo, size = np.array(config.point_range[:3]), np.array(config.voxel_size)
    shape = sparse.sparse_shape(config.point_range, config.voxel_size)
    total = np.zeros((*shape, 5))
    count = np.zeros(shape)
    for p in frame_points:
        ix, iy, iz = np.floor((p[:3] - lo) / size).astype(int)
        if 0 <= ix < shape[2] and 0 <= iy < shape[1] and 0 <= iz < shape[0] - 1:
            total[iz, iy, ix] += [p[0], p[1], p[2], np.tanh(p[3]), p[4]]
            count[iz, iy, ix] += 1
    return total / np.maximum(count, 1)[..., None]


@pytest.fixture(scope="module")
def batcher():
    return Batcher(CONFIG)


def test_batch_matches_numpy_voxelization_and_pads_labels(batcher):
    frames = _frames(2)
    batch = batcher(frames, np.random.default_rng(0), frame_index=[7, 3])
    assert batch.voxel_features.shape == (2, 256, 5) and batch.voxel_coords.shape == (2, 256, 3)
    assert batch.keypoints.shape == (2, 3, 14, 3) and batch.visibility.dtype == np.int8
    dense = np.asarray(jax.jit(lambda b: sparse.to_dense(b.sparse_voxels()))(batch))
    for i, frame in enumerate(frames):
        np.testing.assert_allclose(dense[i], _dense_reference(frame.points, CONFIG), atol=1e-5)
        out_of_range = np.any((frame.points[:, :3] < CONFIG.point_range[:3])
                              | (frame.points[:, :3] >= CONFIG.point_range[3:]), axis=1).sum()
        assert batch.points_out_of_range[i] == out_of_range > 0
        assert batch.voxelize_stats.points_out_of_range[i] == 0
        m = min(frame.num_boxes, 3)
        np.testing.assert_array_equal(batch.boxes[i, :m], frame.boxes[:m])
        np.testing.assert_array_equal(batch.keypoints[i, :m], frame.keypoints[:m])
        np.testing.assert_array_equal(batch.box_mask[i], np.arange(3) < m)
        assert batch.objects_over_capacity[i] == frame.num_boxes - m
    assert list(batch.objects_over_capacity) == [0, 1]
    np.testing.assert_array_equal(batch.frame_index, [7, 3])
    np.testing.assert_array_equal(batch.points_over_capacity, 0)


def test_points_over_capacity_are_counted_and_batcher_compiles_once(batcher):
    big = make_scene(5, num_humans=4, points_per_human=100)  # 560 points > 400
    small = make_scene(6)
    traces = batcher.traces
    a = batcher([big, small], np.random.default_rng(1))
    b = batcher([small, big], np.random.default_rng(1))
    assert batcher.traces - traces <= 1
    in_range = np.array([big.num_points, small.num_points]) - a.points_out_of_range
    assert list(a.points_over_capacity) == [in_range[0] - 400, 0]
    stats = a.voxelize_stats
    accounted = (stats.points_kept + stats.points_out_of_range + stats.points_over_voxel_limit
                 + stats.points_in_dropped_voxels + stats.points_nonfinite)
    np.testing.assert_array_equal(accounted, [400, in_range[1]])
    np.testing.assert_allclose(a.voxel_features[0], b.voxel_features[1], atol=1e-5)
    again = batcher([big, small], np.random.default_rng(1))
    np.testing.assert_array_equal(again.voxel_features, a.voxel_features)


@pytest.mark.parametrize("in_range", [300, 500])
def test_out_of_range_points_are_cropped_before_the_capacity_subset(batcher, in_range):
    rng = np.random.default_rng(in_range)
    inside = rng.uniform([-9.9, -9.9, -0.9], [9.9, 9.9, 2.9], (in_range, 3))
    outside = rng.uniform([10.1, -30, -1], [30, 30, 3], (1500, 3))  # x beyond the range
    xyz = rng.permutation(np.concatenate([inside, outside]))
    frame = FrameRecord.create("far", np.concatenate([xyz, np.zeros((len(xyz), 2))], axis=1))
    batch = batcher([frame], np.random.default_rng(0))
    kept = min(in_range, CONFIG.point_capacity)
    assert batch.points_out_of_range[0] == 1500
    assert batch.points_over_capacity[0] == in_range - kept
    stats = batch.voxelize_stats
    assert stats.points_out_of_range[0] == 0
    assert (stats.points_kept + stats.points_over_voxel_limit + stats.points_in_dropped_voxels)[0] \
        == kept


def test_host_crop_and_voxelizer_share_one_range_rule():
    rng = np.random.default_rng(0)
    edges = np.array([-10.0, -10.0, -1.0, 10.0, 10.0, 3.0]).reshape(2, 3)
    xyz = np.concatenate([rng.uniform(-11, 11, (500, 3)),
                          np.repeat(edges, 3, axis=0) + rng.choice([-1e-6, 0, 1e-6], (6, 3))])
    xyz = xyz.astype(np.float32)
    index, inside = sparse.voxel_index(xyz, CONFIG.point_range, CONFIG.voxel_size)
    jax_index, jax_inside = jax.jit(lambda p: sparse.voxel_index(p, CONFIG.point_range,
                                                                  CONFIG.voxel_size))(xyz)
    np.testing.assert_array_equal(index, jax_index)
    np.testing.assert_array_equal(inside, jax_inside)
    expected = np.all((xyz >= edges[0]) & (xyz < edges[1]), axis=1)
    np.testing.assert_array_equal(inside, expected)


def test_sparse_voxels_layout_is_frame_major(batcher):
    batch = batcher(_frames(3), np.random.default_rng(2))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def valid_voxels(b):
        return b.sparse_voxels().mask.sum()

    other = batcher(_frames(6)[3:], np.random.default_rng(2))
    assert int(valid_voxels(batch)) == batch.voxel_mask.sum()
    assert int(valid_voxels(other)) == other.voxel_mask.sum()
    voxels = batch.sparse_voxels()
    assert voxels.batch_size == 3 and voxels.capacity == 3 * 256
    rows = np.asarray(voxels.coords)[np.asarray(voxels.mask)]
    frames_of_rows = np.repeat(np.arange(3), 256)[np.asarray(voxels.mask)]
    np.testing.assert_array_equal(rows[:, 0], frames_of_rows)
    np.testing.assert_array_equal(rows[:, 1:], batch.voxel_coords[batch.voxel_mask])


def test_device_slices_build_valid_batches(batcher):
    devices = jax.devices()[:2]
    assert len(devices) == 2
    batch = batcher(_frames(4), np.random.default_rng(3))
    whole = np.asarray(sparse.to_dense(batch.sparse_voxels()))
    split = batch.split_for_devices(2)
    assert split.voxel_features.shape == (2, 2, 256, 5)
    for d in range(2):
        part = jax.tree.map(operator.itemgetter(d), split)
        np.testing.assert_array_equal(np.asarray(sparse.to_dense(part.sparse_voxels())),
                                      whole[2 * d:2 * d + 2])
    mesh = Mesh(np.array(devices), ("data",))
    sharded = jax.device_put(batch, NamedSharding(mesh, P("data")))
    per_device = jax.jit(jax.shard_map(lambda b: sparse.to_dense(b.sparse_voxels()), mesh=mesh,
                                       in_specs=P("data"), out_specs=P("data")))
    np.testing.assert_array_equal(np.asarray(per_device(sharded)), whole)
    with pytest.raises(ValueError, match="multiple of the device count"):
        batcher(_frames(3), np.random.default_rng(3)).split_for_devices(2)


def test_bad_input():
    with pytest.raises(ValueError, match="max_objects"):
        BatchConfig(max_objects=0)
    with pytest.raises(ValueError, match="at least one frame"):
        Batcher(CONFIG)([], np.random.default_rng(0))
