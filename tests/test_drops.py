"""Counting what fixed capacities drop (voxelkp_jax.train.drops)."""

import numpy as np

from voxelkp_jax.data.batch import BatchConfig, Batcher
from voxelkp_jax.data.frame import FrameRecord
from voxelkp_jax.train.drops import MIN_BATCHES, DropWatch, batch_drops


def test_batch_drops_counts_every_input_loss():
    config = BatchConfig(point_range=(0, 0, 0, 1.6, 1.6, 0.8), voxel_size=(0.1, 0.1, 0.1),
                         voxel_capacity=4, point_capacity=6, max_objects=1)
    one_voxel = np.tile(np.array([[0.05, 0.05, 0.05, 0, 0]], np.float32), (8, 1))
    five_voxels = np.array([[0.05 + 0.1 * i, 0.05, 0.05, 0, 0] for i in range(5)]
                           + [[5.0, 0, 0, 0, 0]], np.float32)
    boxes = np.array([[0.5, 0.5, 0.5, 1, 1, 1, 0]] * 3, np.float32)
    frames = [FrameRecord.create("a", one_voxel, boxes), FrameRecord.create("b", five_voxels)]
    drops = batch_drops(Batcher(config)(frames, np.random.default_rng(0)))
    assert drops == {"dropped_points_over_capacity": 2, "dropped_points_out_of_range": 1,
                     "dropped_points_nonfinite": 0, "dropped_points_in_dropped_voxels": 1,
                     "dropped_voxels": 1, "dropped_objects": 2}


def test_watch_warns_once_when_most_batches_overflow():
    watch = DropWatch({"overflow/conv2": 1000})
    messages = [watch.update({"overflow/conv2": 50 if i % 3 else 0, "dropped_voxels": 0,
                              "loss": 3.0}) for i in range(3 * MIN_BATCHES)]
    warned = [m for m in messages if m]
    assert len(warned) == 1
    assert messages.index(warned[0]) == MIN_BATCHES - 1
    assert "overflow on 6 of 10 batches" in warned[0]
    assert "overflow/conv2 on 6 (50 rows per overflowing batch, capacity 1,000 per frame)" in \
        warned[0]


def test_watch_stays_quiet_when_overflow_is_rare():
    watch = DropWatch()
    assert not any(watch.update({"dropped_objects": int(i % 4 == 0)}) for i in range(40))
    assert watch.overflowing == {"dropped_objects": 10} and watch.lost == {"dropped_objects": 10}
